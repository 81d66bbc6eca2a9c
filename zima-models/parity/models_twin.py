"""PyTorch twin of the zima Slow and Fast DiTs (`zima_models::models::{SlowDit, FastDit}`) at
the `tiny` preset (`Config::tiny()`).

  python models_twin.py fixture OUT.safetensors   write the parity fixture read by
                                                  `zima-models/tests/models_parity.rs`

Written from the documented rules (module docs of `models/tokens.rs`, `models/tower.rs`,
`models/slow.rs`, `models/fast.rs`, `models/interp.rs`, `sequence.rs`), not from Rust numbers:

* video token = the `(c, dh, dw)` patch flattened channel-major; `patch_embedding.weight`
  `[D, Cz, 1, ph, pw]` reshaped to `[D, Cz·P]` is the linear of a stride = kernel Conv3d (checked
  here against `F.conv3d`); tokens in `(frame, row, col)` order over the canvas;
* state / action token = `values·mask ‖ mask` (2·100); embeddings Linear → GELU(tanh) → Linear;
* per-token time embedding at `t = σ·1000` (σ = 0 on clean tokens);
* Slow order `c_0..c_{K−1}, (z_i, s_i, a_i)_i`, the block-causal rule of `sequence.rs`;
  Fast order `c, s, a_0..a_{H−1}`, the Fast rule plus guidance keys (action queries only);
* RoPE positions: video `(frame, row, col)`, vector tokens at `h = w = −1`, state at the anchor
  frame `f0`, action `k` of `n` at `f0 + (k+1)·span/n` (Slow: `f0` = frame before the target
  block, `span` = its frames; Fast: `f0` = last observation frame, `span = K·fpb`);
* Fast guidance: per-head adapters `[H, Dh_f, Dh_s]` on the Slow pre-RoPE keys / values, keys
  rotated with the Slow tokens' positions at Fast head width, appended after the block's keys
  (one joint softmax);
* `FastDit::from_slow`: `align_corners=True` linear interpolation (`F.interpolate`) of every
  differing axis per head segment of `Dh_s` channels (the FFN hidden axis as one segment);
  adapters = the per-head interpolation operator.

The twin computes in float64 from float32 weights/inputs (tables rounded to f32 as the engine
rounds them), so the fixture is the f64 reference of the f32 Rust computation. Query rows with no
allowed key output 0 (as the engine's flash kernel does).

Fixture keys: `slow.w.*` weights, `slow.in.*` inputs (canvas latents and their tokens, per-block
σ, per-token timesteps, state/action tokens, text, targets and loss masks), `slow.layout.*`
positions and dense mask, `slow.out.*` (target-token video velocity `[B, Tz, Cz·P]`, action
velocity `[B, Na, 100]`, per-layer video K/V `[B, Tv, D]`, loss), `slow.grad.*`; `slow.clean.*`
the same pass with the video head predicting the clean targets (`video_prediction = "clean"`:
velocity `(x_σ − x̂) / max(σ, 0.05)`; video velocity, loss, gradients); `slow.pad.*` the same pass
with view 1 padded (forward and loss only); `fast.init.*` the from-Slow weights,
`fast.in.*` (prefix p = 2 clean, RTC δ = 1), `fast.layout.*`, `fast.guidance.*` (positions and
validity of the Slow K/V `slow.out.{k,v}.l` it reads), `fast.out.*`, `fast.grad.*`.

Metadata `version` must match FIXTURE_VERSION in `zima-models/tests/models_parity.rs`.
"""
import json
import math
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from engine_block_twin import rope_apply, rope_tables, sinusoidal  # noqa: E402

FIXTURE_VERSION = "1"
A = 100  # unified slot width

# Config::tiny()
CFG = {
    "slow": {"dim": 32, "heads": 2, "layers": 2, "ffn_dim": 64, "text_dim": 16, "freq_dim": 32,
             "eps": 1e-6, "rope_theta": 10000.0},
    "fast": {"dim": 16, "heads": 2, "layers": 1, "ffn_dim": 32, "text_dim": 16, "freq_dim": 32,
             "eps": 1e-6, "rope_theta": 10000.0},
    "video": {"views": 3, "view_height": 16, "view_width": 16, "latent_channels": 4,
              "stride": [4, 8, 8], "patch": [1, 2, 2], "chunks": 2, "frames_per_chunk": 8},
    "action": {"dim": A, "horizon": 8},
    "guidance_layers": 1,
}


# ----------------------------------------------------------------------------- geometry

class Geo:
    def __init__(self, c):
        v = c["video"]
        self.cz = v["latent_channels"]
        self.ph, self.pw = v["patch"][1], v["patch"][2]
        self.hc = v["views"] * v["view_height"] // v["stride"][1]  # canvas latent height
        self.w = v["view_width"] // v["stride"][2]
        self.views = v["views"]
        self.view_rows = v["view_height"] // (v["stride"][1] * self.ph)
        self.rows = self.hc // self.ph
        self.cols = self.w // self.pw
        self.tpf = self.rows * self.cols
        self.token_dim = self.cz * self.ph * self.pw
        self.fpb = v["frames_per_chunk"] // v["stride"][0]
        self.k = v["chunks"]
        self.horizon = c["action"]["horizon"]


def patchify(lat, geo):
    """lat [B, Cz, F, Hc, W] -> tokens [B, F·rows·cols, Cz·ph·pw], channel-major patches."""
    b, cz, f, hc, w = lat.shape
    x = lat.reshape(b, cz, f, geo.rows, geo.ph, geo.cols, geo.pw)
    x = x.permute(0, 2, 3, 5, 1, 4, 6)  # b, f, row, col, c, dh, dw
    return x.reshape(b, f * geo.rows * geo.cols, cz * geo.ph * geo.pw)


def vector_tokens(values, mask):
    """values [..., A], mask [..., A] (0/1) -> [..., 2A]."""
    mask = mask.expand_as(values)
    return torch.cat([values * mask, mask], dim=-1)


# ----------------------------------------------------------------------------- layouts

def slow_segments(geo):
    """(stream, block, kind) with kind ('video', first_frame, frames) or ('vector', len, valid)."""
    na = geo.horizon // geo.k
    start = lambda b: 0 if b == 0 else 1 + (b - 1) * geo.fpb  # noqa: E731
    frames = lambda b: 1 if b == 0 else geo.fpb  # noqa: E731
    segs = [("c", i, ("video", start(i), frames(i))) for i in range(geo.k)]
    for i in range(geo.k):
        segs.append(("z", i, ("video", start(i + 1), frames(i + 1))))
        segs.append(("s", i, ("vector", 1, 1)))
        segs.append(("a", i, ("vector", na, na)))
    return segs


def fast_segments(geo, action_valid):
    return [("c", 0, ("video", 0, 1)), ("s", 0, ("vector", 1, 1)),
            ("a", 0, ("vector", geo.horizon, action_valid))]


def tokens_of(segs, geo, view_valid):
    """Per token: dict(stream, block, valid, index, frame, row, col)."""
    out = []
    for stream, block, kind in segs:
        if kind[0] == "video":
            _, f0, nf = kind
            for local in range(nf * geo.tpf):
                r = local % geo.tpf
                row, col = r // geo.cols, r % geo.cols
                view = row // geo.view_rows
                out.append(dict(stream=stream, block=block, valid=view_valid[view], index=local,
                                frame=f0 + local // geo.tpf, row=row, col=col))
        else:
            _, n, valid = kind
            for local in range(n):
                out.append(dict(stream=stream, block=block, valid=local < valid, index=local,
                                frame=None, row=None, col=None))
    return out


def slow_rule(q, k):
    (qs, qi), (ks, ki) = q, k
    if qs == "c":
        return ks == "c" and ki <= qi
    if qs in ("z", "a"):
        return (ks == "c" and ki <= qi) or (ks in ("z", "s", "a") and ki == qi)
    if qs == "s":  # StateAttention::CleanHistory (default)
        return (ks == "c" and ki <= qi) or (ks == "s" and ki == qi)
    return False


def fast_rule(q, k):
    qs, ks = q[0], k[0]
    if qs == "a":
        return ks in ("c", "s", "a")
    if qs == "c":
        return ks == "c"
    if qs == "s":
        return ks == "s"
    return False


def dense_mask(toks, rule, guidance_valid=None):
    t = len(toks)
    tg = 0 if guidance_valid is None else len(guidance_valid)
    m = torch.zeros(t, t + tg, dtype=torch.bool)
    for i, q in enumerate(toks):
        for j, k in enumerate(toks):
            m[i, j] = q["valid"] and k["valid"] and rule((q["stream"], q["block"]), (k["stream"], k["block"]))
        for j in range(tg):
            m[i, t + j] = q["valid"] and q["stream"] == "a" and guidance_valid[j]
    return m


def positions(segs, toks, fast_span=None):
    """[T, 3] RoPE positions (tokens.rs module docs)."""
    anchor = {}
    last_obs = 0
    for stream, block, kind in segs:
        if kind[0] == "video":
            if stream == "z":
                anchor[block] = (kind[1] - 1, kind[2])  # frame before the target block, its frames
            elif stream == "c":
                last_obs = max(last_obs, kind[1] + kind[2] - 1)
    n_act = {block: kind[1] for stream, block, kind in segs if stream == "a"}
    pos = []
    for tk in toks:
        if tk["frame"] is not None:
            pos.append([tk["frame"], tk["row"], tk["col"]])
            continue
        f0, span = anchor.get(tk["block"], (last_obs, fast_span))
        if tk["stream"] == "a":
            pos.append([f0 + (tk["index"] + 1) * span / n_act[tk["block"]], -1, -1])
        else:
            pos.append([f0, -1, -1])
    return torch.tensor(pos, dtype=torch.float32)


# ----------------------------------------------------------------------------- parameters

def tower_shapes(d, geo, text_dim, freq_dim, ffn, layers):
    s = {"patch_embedding.weight": [d, geo.cz, 1, geo.ph, geo.pw], "patch_embedding.bias": [d]}

    def lin(n, din, dout):
        s[n + ".weight"] = [dout, din]
        s[n + ".bias"] = [dout]
    lin("text_embedding.0", text_dim, d)
    lin("text_embedding.2", d, d)
    lin("time_embedding.0", freq_dim, d)
    lin("time_embedding.2", d, d)
    lin("time_projection.1", d, 6 * d)
    for l in range(layers):
        p = f"blocks.{l}"
        s[p + ".modulation"] = [1, 6, d]
        for att in ("self_attn", "cross_attn"):
            for n in "qkvo":
                lin(f"{p}.{att}.{n}", d, d)
            s[f"{p}.{att}.norm_q.weight"] = [d]
            s[f"{p}.{att}.norm_k.weight"] = [d]
        s[p + ".norm3.weight"] = [d]
        s[p + ".norm3.bias"] = [d]
        lin(p + ".ffn.0", d, ffn)
        lin(p + ".ffn.2", ffn, d)
    lin("state_embedding.0", 2 * A, d)
    lin("state_embedding.2", d, d)
    lin("action_embedding.0", 2 * A, d)
    lin("action_embedding.2", d, d)
    s["action_head.modulation"] = [1, 2, d]
    lin("action_head.head", d, A)
    return s


def slow_shapes(c, geo):
    sc = c["slow"]
    s = tower_shapes(sc["dim"], geo, sc["text_dim"], sc["freq_dim"], sc["ffn_dim"], sc["layers"])
    s["head.modulation"] = [1, 2, sc["dim"]]
    s["head.head.weight"] = [geo.token_dim, sc["dim"]]
    s["head.head.bias"] = [geo.token_dim]
    return s


def fast_shapes(c, geo):
    fc, sc = c["fast"], c["slow"]
    s = tower_shapes(fc["dim"], geo, fc["text_dim"], fc["freq_dim"], fc["ffn_dim"], fc["layers"])
    h, dhf, dhs = fc["heads"], fc["dim"] // fc["heads"], sc["dim"] // sc["heads"]
    for l in range(fc["layers"]):
        for n in "kv":
            s[f"blocks.{l}.guidance.{n}.weight"] = [h, dhf, dhs]
    return s


def random_weights(shapes, gen):
    """Non-trivial values: norm weights 1 + 0.1·N, norm biases 0.1·N, biases 0.02·N,
    modulations N/√D, matrices N/√fan_in (float32)."""
    w = {}
    for n, shp in shapes.items():
        r = torch.randn(*shp, generator=gen)
        if "norm" in n and n.endswith("weight"):
            v = 1.0 + 0.1 * r
        elif "norm" in n:
            v = 0.1 * r
        elif n.endswith("bias"):
            v = 0.02 * r
        elif n.endswith("modulation"):
            v = r / math.sqrt(shp[-1])
        else:
            fan_in = math.prod(shp[1:]) if len(shp) > 1 else 1
            v = r / math.sqrt(fan_in)
        w[n] = v.float()
    return w


# ----------------------------------------------------------------------------- interpolation

def interp_axis(t, axis, n_f, segments):
    """Resample `t` along `axis` to `n_f` channels: `segments` independent blocks, each by
    linear interpolation with aligned corners."""
    n_s = t.shape[axis]
    bs, bf = n_s // segments, n_f // segments
    assert bs * segments == n_s and bf * segments == n_f
    x = t.movedim(axis, -1)
    lead = x.shape[:-1]
    x = x.reshape(-1, segments, bs)  # [N, segments, bs]: each segment is an independent "signal"
    if bs == 1:
        y = x.expand(-1, -1, bf)
    else:
        y = F.interpolate(x, size=bf, mode="linear", align_corners=True)
    y = y.reshape(*lead, n_f)
    return y.movedim(-1, axis)


def from_slow(slow_w, c, geo):
    """FastDit::from_slow: every Fast parameter from the Slow one of the same name."""
    fc, sc = c["fast"], c["slow"]
    dhs, dhf, h = sc["dim"] // sc["heads"], fc["dim"] // fc["heads"], fc["heads"]
    # per-head operator M [Dh_f, Dh_s]: interpolate the rows of the identity
    eye = torch.eye(dhs, dtype=torch.float64)
    m = interp_axis(eye, 1, dhf, 1).T.contiguous()  # m[i, j] = weight of Slow channel j in Fast i
    out = {}
    for n, shp in fast_shapes(c, geo).items():
        if ".guidance." in n:
            out[n] = m[None].expand(h, dhf, dhs).float().contiguous()
            continue
        t = slow_w[n].double()
        for axis, (ns, nf) in enumerate(zip(t.shape, shp)):
            if ns == nf:
                continue
            plain = (n.endswith("ffn.0.weight") or n.endswith("ffn.0.bias")) and axis == 0 or \
                    n.endswith("ffn.2.weight") and axis == 1
            if plain:
                seg = 1
            else:
                assert ns % dhs == 0 and nf == ns // dhs * dhf, (n, axis, ns, nf)
                seg = ns // dhs
            t = interp_axis(t, axis, nf, seg)
        assert list(t.shape) == shp, (n, t.shape, shp)
        out[n] = t.float().contiguous()
    return out, m


# ----------------------------------------------------------------------------- network

def linear(x, w, n, bias=True):
    return F.linear(x, w[n + ".weight"], w[n + ".bias"] if bias else None)


def mlp(x, w, n):
    return linear(F.gelu(linear(x, w, n + ".0"), approximate="tanh"), w, n + ".2")


def rms(x, wt, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * wt


def attention(q, k, v, heads, allowed=None):
    """softmax(q·kᵀ/√Dh) v per head; `allowed [Tq, Tk]`; a row with no allowed key outputs 0."""
    b, tq, wd = q.shape
    tk = k.shape[1]
    dh = wd // heads
    q = q.view(b, tq, heads, dh).transpose(1, 2)
    k = k.view(b, tk, heads, dh).transpose(1, 2)
    v = v.view(b, tk, heads, dh).transpose(1, 2)
    s = q @ k.transpose(-1, -2) / math.sqrt(dh)
    if allowed is not None:
        any_row = allowed.any(-1, keepdim=True)
        s = s.masked_fill(~allowed, float("-inf"))
        s = torch.where(any_row, s, torch.zeros_like(s))
        p = torch.softmax(s, -1) * any_row
    else:
        p = torch.softmax(s, -1)
    return (p @ v).transpose(1, 2).reshape(b, tq, wd)


def block(x, e6, ctx, w, p, heads, eps, cos, sin, allowed, extra=None):
    d = x.shape[-1]
    e = w[p + ".modulation"].unsqueeze(0) + e6  # [B, T, 6, D]
    ch = [e[:, :, i] for i in range(6)]
    h = F.layer_norm(x, (d,), eps=eps) * (1 + ch[1]) + ch[0]
    q = rms(linear(h, w, p + ".self_attn.q"), w[p + ".self_attn.norm_q.weight"], eps)
    k = rms(linear(h, w, p + ".self_attn.k"), w[p + ".self_attn.norm_k.weight"], eps)
    v = linear(h, w, p + ".self_attn.v")
    k_pre, v_own = k, v
    q, k = rope_apply(q, heads, cos, sin), rope_apply(k, heads, cos, sin)
    if extra is not None:
        k = torch.cat([k, extra[0]], 1)
        v = torch.cat([v, extra[1]], 1)
    x = x + linear(attention(q, k, v, heads, allowed), w, p + ".self_attn.o") * ch[2]
    c = F.layer_norm(x, (d,), w[p + ".norm3.weight"], w[p + ".norm3.bias"], eps)
    q = rms(linear(c, w, p + ".cross_attn.q"), w[p + ".cross_attn.norm_q.weight"], eps)
    k = rms(linear(ctx, w, p + ".cross_attn.k"), w[p + ".cross_attn.norm_k.weight"], eps)
    v = linear(ctx, w, p + ".cross_attn.v")
    x = x + linear(attention(q, k, v, heads), w, p + ".cross_attn.o")
    h = F.layer_norm(x, (d,), eps=eps) * (1 + ch[4]) + ch[3]
    f = linear(F.gelu(linear(h, w, p + ".ffn.0"), approximate="tanh"), w, p + ".ffn.2")
    return x + f * ch[5], k_pre, v_own


def mod_head(h, e, w, p, eps):
    d = h.shape[-1]
    m = w[p + ".modulation"].unsqueeze(0) + e.unsqueeze(2)  # [B, T, 2, D]
    n = F.layer_norm(h, (d,), eps=eps) * (1 + m[:, :, 1]) + m[:, :, 0]
    return linear(n, w, p + ".head")


def tower(w, dc, segs, geo, video, state, action, t, text, pos, allowed, extra=None, export=0):
    """The shared tower: returns h [B, T, D], e [B, T, D], [(K, V)] of the video tokens."""
    d, heads, eps = dc["dim"], dc["heads"], dc["eps"]
    b = text.shape[0]
    streams = {}
    if video is not None:
        pw = w["patch_embedding.weight"].reshape(d, -1)
        streams["v"] = F.linear(video, pw, w["patch_embedding.bias"])
    if state is not None:
        streams["s"] = mlp(state, w, "state_embedding")
    if action is not None:
        streams["a"] = mlp(action, w, "action_embedding")
    parts, cur, idx = [], {"v": 0, "s": 0, "a": 0}, {"v": [], "a": [], "z": []}
    tpos = 0
    for stream, blk, kind in segs:
        n = kind[2] * geo.tpf if kind[0] == "video" else kind[1]
        key = "v" if stream in ("c", "z") else stream
        parts.append(streams[key][:, cur[key]:cur[key] + n])
        cur[key] += n
        if key in idx:
            idx[key].extend(range(tpos, tpos + n))
        if stream == "z":
            idx["z"].extend(range(tpos, tpos + n))
        tpos += n
    x = torch.cat(parts, 1)
    tt = x.shape[1]
    ctx = mlp(text, w, "text_embedding")
    sin_t = sinusoidal(dc["freq_dim"], t.reshape(-1)).double().view(b, tt, dc["freq_dim"])
    e = linear(F.silu(linear(sin_t, w, "time_embedding.0")), w, "time_embedding.2")
    e6 = linear(F.silu(e), w, "time_projection.1").view(b, tt, 6, d)
    cos, sin = rope_tables(pos, d // heads, dc["rope_theta"])
    cos, sin = cos.double(), sin.double()
    kv = []
    vid = torch.tensor(idx["v"], dtype=torch.long)
    for l in range(dc["layers"]):
        x, k, v = block(x, e6, ctx, w, f"blocks.{l}", heads, eps, cos, sin, allowed,
                        None if extra is None else extra[l])
        if l < export:
            kv.append((k[:, vid], v[:, vid]))
    return x, e, kv, torch.tensor(idx["z"], dtype=torch.long), torch.tensor(idx["a"], dtype=torch.long)


CLEAN_SIGMA_MIN = 0.05


def slow_forward(w, c, segs, geo, video, state, action, t, text, pos, allowed, export, prediction="velocity"):
    sc = c["slow"]
    h, e, kv, zid, aid = tower(w, sc, segs, geo, video, state, action, t, text, pos, allowed, export=export)
    vel_v = mod_head(h[:, zid], e[:, zid], w, "head", sc["eps"])  # the noised target tokens
    if prediction == "clean":
        # the head predicted the clean targets x̂: velocity (x_σ − x̂) / max(σ, σ_min)
        kinds = [s for s, _, kind in segs for _ in range(kind[2] * geo.tpf if kind[0] == "video" else kind[1])]
        vz = torch.tensor([i for i, s in enumerate(s for s in kinds if s in ("c", "z")) if s == "z"], dtype=torch.long)
        x_sigma = video[:, vz]
        sig = (t[:, zid] / 1000.0).clamp(min=CLEAN_SIGMA_MIN)[..., None]
        vel_v = (x_sigma - vel_v) / sig
    vel_a = mod_head(h[:, aid], e[:, aid], w, "action_head", sc["eps"])
    return vel_v, vel_a, kv


def fast_forward(w, c, segs, geo, obs, state, action, t, text, pos, allowed, guidance, gpos):
    fc, sc = c["fast"], c["slow"]
    heads, dhf, dhs = fc["heads"], fc["dim"] // fc["heads"], sc["dim"] // sc["heads"]
    gcos, gsin = rope_tables(gpos, dhf, fc["rope_theta"])
    gcos, gsin = gcos.double(), gsin.double()
    extra = []
    for l, (ks, vs) in enumerate(guidance):
        def adapt(x, wt):
            b, tg, _ = x.shape
            xh = x.view(b, tg, heads, dhs)
            return torch.einsum("bthj,hij->bthi", xh, wt).reshape(b, tg, heads * dhf)
        ka = rope_apply(adapt(ks, w[f"blocks.{l}.guidance.k.weight"]), heads, gcos, gsin)
        va = adapt(vs, w[f"blocks.{l}.guidance.v.weight"])
        extra.append((ka, va))
    h, e, _, _, aid = tower(w, fc, segs, geo, obs, state, action, t, text, pos, allowed, extra=extra)
    return mod_head(h[:, aid], e[:, aid], w, "action_head", fc["eps"])


def masked_mse(pred, target, mask):
    m = mask.expand_as(pred)
    return (m * (pred - target) ** 2).sum() / m.sum()


def timesteps_of(segs, geo, sigma_of):
    """[T] per-token σ·1000 in float32 (as the Rust layout_timesteps)."""
    out = []
    for stream, blk, kind in segs:
        n = kind[2] * geo.tpf if kind[0] == "video" else kind[1]
        s = torch.tensor(sigma_of(stream, blk), dtype=torch.float32)
        out.extend([(torch.tensor(1000.0, dtype=torch.float32) * s).item()] * n)
    return torch.tensor(out, dtype=torch.float32)


# ----------------------------------------------------------------------------- fixture

def fixture(path):
    from safetensors.torch import save_file
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)
    c = CFG
    geo = Geo(c)
    sc, fc = c["slow"], c["fast"]
    B, L = 2, 5
    out = {}
    f32 = lambda t: t.detach().float().contiguous()  # noqa: E731

    # --------------------------------------------------------------- Slow
    slow_w = random_weights(slow_shapes(c, geo), gen)
    for n, v in slow_w.items():
        out["slow.w." + n] = v
    segs = slow_segments(geo)
    view_valid = [True] * geo.views
    toks = tokens_of(segs, geo, view_valid)
    T = len(toks)
    pos = positions(segs, toks)
    allowed = dense_mask(toks, slow_rule)
    # latents of the clip [B, Cz, 1 + K·fpb, Hc, W], coupled noise per transition
    nf = 1 + geo.k * geo.fpb
    x0 = torch.randn(B, geo.cz, nf, geo.hc, geo.w, generator=gen)
    noise = torch.randn(B, geo.cz, nf, geo.hc, geo.w, generator=gen)
    sigma = torch.rand(B, geo.k, generator=gen) * 0.9 + 0.05
    # the layout's video frames in order: c_0..c_{K−1} clean, z_i noised copy of block i+1
    frames = []
    for stream, blk, kind in segs:
        if kind[0] != "video":
            continue
        f0, n = kind[1], kind[2]
        if stream == "c":
            frames.append(x0[:, :, f0:f0 + n])
        else:
            s = sigma[:, blk].view(B, 1, 1, 1, 1)
            frames.append((1 - s) * x0[:, :, f0:f0 + n] + s * noise[:, :, f0:f0 + n])
    canvas = torch.cat(frames, 2)  # [B, Cz, Fv, Hc, W]
    video = patchify(canvas, geo)  # [B, Tv, Cz·P]
    # target velocity noise − x0 of the z tokens (layout order); loss mask = valid z tokens
    vel_frames = [noise[:, :, kind[1]:kind[1] + kind[2]] - x0[:, :, kind[1]:kind[1] + kind[2]]
                  for stream, blk, kind in segs if stream == "z"]
    video_target = patchify(torch.cat(vel_frames, 2), geo)
    tz = video_target.shape[1]
    vtoks = [tk for tk in toks if tk["stream"] in ("c", "z")]
    video_loss_mask = torch.tensor([[float(tk["valid"])] for tk in toks if tk["stream"] == "z"])
    video_loss_mask = video_loss_mask[None].expand(B, tz, 1).contiguous()
    # state / actions with a per-sample slot mask
    slot = torch.zeros(B, A)
    slot[0, :14] = 1.0
    slot[1, [0, 1, 2, 3, 4, 5, 6, 50, 51, 52, 53, 97, 98, 99]] = 1.0
    na = geo.horizon // geo.k
    n_act = geo.k * na
    state_vals = torch.randn(B, geo.k, A, generator=gen)
    a0 = torch.randn(B, n_act, A, generator=gen)
    a_noise = torch.randn(B, n_act, A, generator=gen)
    sig_a = sigma.repeat_interleave(na, dim=1)[..., None]  # a_i shares σ_i with z_i
    a_t = (1 - sig_a) * a0 + sig_a * a_noise
    state = vector_tokens(state_vals, slot[:, None])
    action = vector_tokens(a_t, slot[:, None])
    action_target = a_noise - a0
    action_loss_mask = slot[:, None].expand(B, n_act, A).contiguous()
    text = torch.randn(B, L, sc["text_dim"], generator=gen)
    t = torch.stack([timesteps_of(segs, geo, lambda s, i, b=b: float(sigma[b, i]) if s in ("z", "a") else 0.0)
                     for b in range(B)])  # [B, T]
    # conv3d check of the patch-embedding rule
    wd = {n: v.double().requires_grad_(True) for n, v in slow_w.items()}
    conv = F.conv3d(canvas.double(), wd["patch_embedding.weight"], wd["patch_embedding.bias"],
                    stride=(1, geo.ph, geo.pw))  # [B, D, Fv, rows, cols]
    conv = conv.flatten(2).transpose(1, 2)
    lin = F.linear(video.double(), wd["patch_embedding.weight"].reshape(sc["dim"], -1), wd["patch_embedding.bias"])
    assert torch.allclose(conv, lin, atol=1e-10), "patch embedding is not the stride = kernel Conv3d"

    export = sc["layers"]
    vel_v, vel_a, kv = slow_forward(wd, c, segs, geo, video.double(), state.double(), action.double(), t,
                                    text.double(), pos, allowed, export)
    loss = masked_mse(vel_v, video_target.double(), video_loss_mask.double()) + \
        masked_mse(vel_a, action_target.double(), action_loss_mask.double())
    loss.backward()
    for n, p in wd.items():
        assert p.grad is not None, n
        out["slow.grad." + n] = f32(p.grad)
    out.update({
        "slow.in.latents": f32(canvas), "slow.in.video": f32(video), "slow.in.sigma": f32(sigma),
        "slow.in.timesteps": f32(t), "slow.in.state": f32(state), "slow.in.action": f32(action),
        "slow.in.text": f32(text), "slow.in.video_target": f32(video_target),
        "slow.in.video_loss_mask": f32(video_loss_mask), "slow.in.action_target": f32(action_target),
        "slow.in.action_loss_mask": f32(action_loss_mask),
        "slow.layout.positions": f32(pos), "slow.layout.mask": f32(allowed.float()),
        "slow.out.video": f32(vel_v), "slow.out.action": f32(vel_a), "slow.out.loss": f32(loss.reshape(1)),
    })
    for l, (k, v) in enumerate(kv):
        out[f"slow.out.k.{l}"] = f32(k)
        out[f"slow.out.v.{l}"] = f32(v)

    # Slow, the same pass with the video head predicting the clean targets (`video_prediction =
    # "clean"`): forward, loss and gradients
    wc = {n: v.double().requires_grad_(True) for n, v in slow_w.items()}
    vc, ac, _ = slow_forward(wc, c, segs, geo, video.double(), state.double(), action.double(), t,
                             text.double(), pos, allowed, 0, prediction="clean")
    lossc = masked_mse(vc, video_target.double(), video_loss_mask.double()) + \
        masked_mse(ac, action_target.double(), action_loss_mask.double())
    lossc.backward()
    out.update({"slow.clean.out.video": f32(vc), "slow.clean.out.loss": f32(lossc.reshape(1))})
    for n, p in wc.items():
        out["slow.clean.grad." + n] = f32(p.grad)

    # Slow, second case: view 1 padded (forward and loss only; same inputs)
    vv2 = [True, False, True]
    toks2 = tokens_of(segs, geo, vv2)
    allowed2 = dense_mask(toks2, slow_rule)
    vlm2 = torch.tensor([[float(tk["valid"])] for tk in toks2 if tk["stream"] == "z"])[None].expand(B, tz, 1)
    with torch.no_grad():
        v2, a2, kv2 = slow_forward(wd, c, segs, geo, video.double(), state.double(), action.double(), t,
                                   text.double(), pos, allowed2, export)
        loss2 = masked_mse(v2, video_target.double(), vlm2.double()) + \
            masked_mse(a2, action_target.double(), action_loss_mask.double())
    out.update({"slow.pad.layout.mask": f32(allowed2.float()), "slow.pad.in.video_loss_mask": f32(vlm2),
                "slow.pad.out.video": f32(v2), "slow.pad.out.action": f32(a2),
                "slow.pad.out.loss": f32(loss2.reshape(1)), "slow.pad.out.k.0": f32(kv2[0][0])})

    # --------------------------------------------------------------- Fast
    fast_w, m = from_slow(slow_w, c, geo)
    for n, v in fast_w.items():
        out["fast.init." + n] = v
    p, delta = 2, 1
    h = geo.horizon
    fsegs = fast_segments(geo, h - delta)
    ftoks = tokens_of(fsegs, geo, [True] * geo.views)
    fspan = geo.k * geo.fpb
    fpos = positions(fsegs, ftoks, fspan)
    gvalid = [tk["valid"] for tk in vtoks]
    gpos = pos[torch.tensor([i for i, tk in enumerate(toks) if tk["stream"] in ("c", "z")])]
    fallowed = dense_mask(ftoks, fast_rule, gvalid)
    # observation = the last clean context frame of the clip
    last_ctx = max(kind[1] + kind[2] - 1 for s, _, kind in segs if s == "c")
    obs = patchify(x0[:, :, last_ctx:last_ctx + 1], geo)
    fstate = vector_tokens(torch.randn(B, 1, A, generator=gen), slot[:, None])
    fa0 = torch.randn(B, h, A, generator=gen)
    fnoise = torch.randn(B, h, A, generator=gen)
    fsig = torch.rand(B, generator=gen) * 0.9 + 0.05
    s_tok = fsig.view(B, 1, 1).expand(B, h, 1).clone()
    s_tok[:, :p] = 0.0  # clean committed prefix
    fa_t = (1 - s_tok) * fa0 + s_tok * fnoise
    faction = vector_tokens(fa_t, slot[:, None])
    ftarget = fnoise - fa0
    fmask = slot[:, None].expand(B, h, A).clone()
    fmask[:, :p] = 0.0  # prefix not supervised
    fmask[:, h - delta:] = 0.0  # RTC padding
    ft = torch.stack([timesteps_of(fsegs, geo, lambda s, i, b=b: float(fsig[b]) if s == "a" else 0.0)
                      for b in range(B)])
    a_start = geo.tpf + 1
    ft[:, a_start:a_start + p] = 0.0
    ftext = torch.randn(B, L, fc["text_dim"], generator=gen)
    guidance = [(out[f"slow.out.k.{l}"].double(), out[f"slow.out.v.{l}"].double())
                for l in range(c["guidance_layers"])]
    fwd = {n: v.double().requires_grad_(True) for n, v in fast_w.items()}
    fvel = fast_forward(fwd, c, fsegs, geo, obs.double(), fstate.double(), faction.double(), ft,
                        ftext.double(), fpos, fallowed, guidance, gpos)
    floss = masked_mse(fvel, ftarget.double(), fmask.double())
    floss.backward()
    for n, pp in fwd.items():
        assert pp.grad is not None, n
        out["fast.grad." + n] = f32(pp.grad)
    out.update({
        "fast.in.obs": f32(obs), "fast.in.state": f32(fstate), "fast.in.action": f32(faction),
        "fast.in.sigma": f32(fsig), "fast.in.timesteps": f32(ft), "fast.in.text": f32(ftext),
        "fast.in.target": f32(ftarget), "fast.in.loss_mask": f32(fmask),
        "fast.layout.positions": f32(fpos), "fast.layout.mask": f32(fallowed.float()),
        "fast.guidance.positions": f32(gpos), "fast.guidance.valid": torch.tensor(gvalid, dtype=torch.float32),
        "fast.interp.per_head": f32(m),
        "fast.out.action": f32(fvel), "fast.out.loss": f32(floss.reshape(1)),
    })
    meta = {"version": FIXTURE_VERSION, "torch": torch.__version__, "config": json.dumps(c),
            "fast": json.dumps({"prefix": p, "rtc_delta": delta, "action_span": fspan}),
            "batch": str(B), "text_tokens": str(L)}
    save_file({k: v.contiguous().float() for k, v in out.items()}, path, metadata=meta)
    nbytes = sum(v.numel() * 4 for v in out.values())
    print(f"wrote {path}: {len(out)} tensors ({nbytes / 1024:.0f} KiB), slow loss {loss.item():.6f}, "
          f"pad loss {loss2.item():.6f}, fast loss {floss.item():.6f}")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "fixture":
        fixture(sys.argv[2])
    else:
        print(__doc__)
        sys.exit(2)
