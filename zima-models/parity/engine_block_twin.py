"""PyTorch twin of the zima engine's Wan-style DiT block stack (`engine::blocks::DitStack`).

Two modes:
  python engine_block_twin.py fixture OUT.safetensors   write the parity fixture (tiny config)
  python engine_block_twin.py bench [--threads 2]       time the benchmark reference config and
                                                        print one JSON line (used by the Rust bench)

The fixture holds inputs, initial weights (`w.*`), the output, the masked-MSE loss, every
parameter gradient (`grad.*`) and the parameters after 3 AdamW steps with global-norm clipping
(`step3.*`). Metadata `version` must match FIXTURE_VERSION in
`zima-models/tests/engine_parity.rs`; bump both when the architecture or recipe changes.

Semantics follow Wan2.2's WanAttentionBlock (written independently here): per-token adaLN with a
learned [1,6,D] modulation, qk-RMSNorm over the full width, 3-axis RoPE, cross-attention with an
affine LayerNorm and no gate, GELU(tanh) FFN, modulated head.
"""
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

FIXTURE_VERSION = "1"


def sinusoidal(dim, t):
    half = dim // 2
    t = t.to(torch.float64)
    freqs = torch.outer(t, torch.pow(10000.0, -torch.arange(half, dtype=torch.float64) / half))
    return torch.cat([torch.cos(freqs), torch.sin(freqs)], dim=1).float()


def rope_tables(pos, head_dim, theta=10000.0):
    """pos: [T,3] float -> cos, sin [T, Dh/2] (time/height/width split of the pairs)."""
    c = head_dim // 2
    split = [c - 2 * (c // 3), c // 3, c // 3]
    angs = []
    for a, ca in enumerate(split):
        j = torch.arange(ca, dtype=torch.float64)
        freq = theta ** (-j / ca)
        angs.append(pos[:, a:a + 1].to(torch.float64) * freq[None, :])
    ang = torch.cat(angs, dim=1)
    return torch.cos(ang).float(), torch.sin(ang).float()


def rope_apply(x, heads, cos, sin):
    b, t, w = x.shape
    dh = w // heads
    xr = x.view(b, t, heads, dh // 2, 2)
    a, bb = xr[..., 0], xr[..., 1]
    co, si = cos[None, :, None, :], sin[None, :, None, :]
    out = torch.stack([a * co - bb * si, a * si + bb * co], dim=-1)
    return out.view(b, t, w)


class RMSNorm(nn.Module):
    def __init__(self, d, eps):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(d))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(dim=-1, keepdim=True) + self.eps) * self.weight


def attention(q, k, v, heads, mask):
    b, tq, w = q.shape
    tk = k.shape[1]
    dh = w // heads
    q = q.view(b, tq, heads, dh).transpose(1, 2)
    k = k.view(b, tk, heads, dh).transpose(1, 2)
    v = v.view(b, tk, heads, dh).transpose(1, 2)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return o.transpose(1, 2).reshape(b, tq, w)


class Attn(nn.Module):
    def __init__(self, d, ctx_d, eps):
        super().__init__()
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(ctx_d, d)
        self.v = nn.Linear(ctx_d, d)
        self.o = nn.Linear(d, d)
        self.norm_q = RMSNorm(d, eps)
        self.norm_k = RMSNorm(d, eps)


class Block(nn.Module):
    def __init__(self, d, heads, ffn, ctx_d, eps):
        super().__init__()
        self.heads, self.eps = heads, eps
        self.self_attn = Attn(d, d, eps)
        self.norm3 = nn.LayerNorm(d, eps=eps, elementwise_affine=True)
        self.cross_attn = Attn(d, ctx_d, eps)
        self.ffn = nn.Sequential(nn.Linear(d, ffn), nn.GELU(approximate="tanh"), nn.Linear(ffn, d))
        self.modulation = nn.Parameter(torch.randn(1, 6, d) / d ** 0.5)

    def forward(self, x, e, ctx, cos, sin, smask):
        d = x.shape[-1]
        e = (self.modulation.unsqueeze(0) + e).chunk(6, dim=2)
        e = [c.squeeze(2) for c in e]
        h = F.layer_norm(x, (d,), eps=self.eps) * (1 + e[1]) + e[0]
        sa = self.self_attn
        q = rope_apply(sa.norm_q(sa.q(h)), self.heads, cos, sin)
        k = rope_apply(sa.norm_k(sa.k(h)), self.heads, cos, sin)
        v = sa.v(h)
        x = x + sa.o(attention(q, k, v, self.heads, smask)) * e[2]
        ca = self.cross_attn
        c = self.norm3(x)
        q = ca.norm_q(ca.q(c))
        k = ca.norm_k(ca.k(ctx))
        v = ca.v(ctx)
        x = x + ca.o(attention(q, k, v, self.heads, None))
        h = F.layer_norm(x, (d,), eps=self.eps) * (1 + e[4]) + e[3]
        return x + self.ffn(h) * e[5]


class Head(nn.Module):
    def __init__(self, d, out):
        super().__init__()
        self.modulation = nn.Parameter(torch.randn(1, 2, d) / d ** 0.5)
        self.head = nn.Linear(d, out)


class Stack(nn.Module):
    def __init__(self, cin, d, heads, ffn, ctx_d, layers, freq_dim, eps=1e-6):
        super().__init__()
        self.d, self.freq_dim, self.eps = d, freq_dim, eps
        self.patch_embedding = nn.Linear(cin, d)
        self.time_embedding = nn.Sequential(nn.Linear(freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList([Block(d, heads, ffn, ctx_d, eps) for _ in range(layers)])
        self.head = Head(d, cin)

    def forward(self, x, t, ctx, cos, sin, smask):
        b, tt, _ = x.shape
        e = self.time_embedding(sinusoidal(self.freq_dim, t.reshape(-1)).view(b, tt, self.freq_dim))
        e6 = self.time_projection(e).view(b, tt, 6, self.d)
        h = self.patch_embedding(x)
        for blk in self.blocks:
            h = blk(h, e6, ctx, cos, sin, smask)
        m = (self.head.modulation.unsqueeze(0) + e.unsqueeze(2)).chunk(2, dim=2)
        n = F.layer_norm(h, (self.d,), eps=self.eps) * (1 + m[1].squeeze(2)) + m[0].squeeze(2)
        return self.head.head(n)


def masked_mse(pred, target, mask):
    m = mask.expand_as(pred)
    return (m * (pred - target) ** 2).sum() / m.sum()


def block_causal(block):
    return block[:, None] >= block[None, :]


def make_optimizer(model, lr, wd):
    decay = [p for n, p in model.named_parameters() if "norm" not in n]
    no_decay = [p for n, p in model.named_parameters() if "norm" in n]
    return torch.optim.AdamW([{"params": decay, "weight_decay": wd}, {"params": no_decay, "weight_decay": 0.0}],
                             lr=lr, betas=(0.9, 0.999), eps=1e-8)


def fixture(path):
    from safetensors.torch import save_file
    torch.manual_seed(0)
    cin, d, heads, ffn, layers, freq = 8, 24, 2, 48, 2, 16
    B, (f, hh, ww), n_act, tc = 2, (3, 2, 2), 4, 5
    model = Stack(cin, d, heads, ffn, d, layers, freq)
    with torch.no_grad():  # non-trivial norm weights / biases so their gradients are exercised
        for n, p in model.named_parameters():
            if "norm" in n:
                p.add_(0.1 * torch.randn_like(p))
            elif n.endswith("bias"):
                p.copy_(0.02 * torch.randn_like(p))
    tv = f * hh * ww
    T = tv + n_act
    pos = [[a, b, c] for a in range(f) for b in range(hh) for c in range(ww)] + [[f, 0, i] for i in range(n_act)]
    pos = torch.tensor(pos, dtype=torch.float32)
    block = torch.tensor([i // (hh * ww) for i in range(tv)] + [f - 1] * n_act)
    smask = block_causal(block)
    x = torch.randn(B, T, cin)
    t = torch.rand(B, T) * 1000.0
    ctx = torch.randn(B, tc, d)
    target = torch.randn(B, T, cin)
    mask = (torch.rand(B, T, 1) > 0.2).float()
    cos, sin = rope_tables(pos, d // heads)
    out = {}
    for n, p in model.named_parameters():
        out["w." + n] = p.detach().clone()
    y = model(x, t, ctx, cos, sin, smask)
    loss = masked_mse(y, target, mask)
    loss.backward()
    for n, p in model.named_parameters():
        out["grad." + n] = p.grad.detach().clone()
    out.update({"in.x": x, "in.t": t, "in.context": ctx, "in.target": target, "in.mask": mask, "in.positions": pos,
                "in.block": block.float(), "out.y": y.detach(), "out.loss": loss.detach().reshape(1)})
    lr, wd, clip = 1e-3, 0.01, 1.0
    opt = make_optimizer(model, lr, wd)
    for _ in range(3):
        opt.zero_grad()
        l = masked_mse(model(x, t, ctx, cos, sin, smask), target, mask)
        l.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        opt.step()
    for n, p in model.named_parameters():
        out["step3." + n] = p.detach().clone()
    meta = {"version": FIXTURE_VERSION, "torch": torch.__version__,
            "config": json.dumps({"in_dim": cin, "dim": d, "heads": heads, "ffn_dim": ffn, "layers": layers,
                                  "freq_dim": freq, "batch": B, "grid": [f, hh, ww], "action_tokens": n_act,
                                  "context_tokens": tc, "lr": lr, "weight_decay": wd, "clip": clip, "steps": 3})}
    save_file({k: v.contiguous().float() for k, v in out.items()}, path, metadata=meta)
    print(f"wrote {path}: {len(out)} tensors, loss {loss.item():.6f}")


def bench(threads, reps):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cin, d, heads, ffn, layers, freq = 48, 384, 6, 1536, 8, 256
    B, tv, n_act, tc = 8, 512, 24, 16
    T = tv + n_act
    model = Stack(cin, d, heads, ffn, d, layers, freq)
    # 4 temporal blocks of 128 video tokens (8x16 grid per frame); actions belong to the last block
    pos = [[a, b, c] for a in range(4) for b in range(8) for c in range(16)] + [[3, 0, i] for i in range(n_act)]
    pos = torch.tensor(pos, dtype=torch.float32)
    block = torch.tensor([i // 128 for i in range(tv)] + [3] * n_act)
    smask = block_causal(block)
    x, t, ctx = torch.randn(B, T, cin), torch.rand(B, T) * 1000, torch.randn(B, tc, d)
    target, mask = torch.randn(B, T, cin), torch.ones(B, T, 1)
    cos, sin = rope_tables(pos, d // heads)
    opt = make_optimizer(model, 1e-4, 0.01)
    # best of `reps` runs after a warm-up (the Rust bench reports the same statistic)
    with torch.no_grad():
        model(x, t, ctx, cos, sin, smask)
        fwd = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            model(x, t, ctx, cos, sin, smask)
            fwd = min(fwd, time.perf_counter() - t0)

    def step():
        opt.zero_grad()
        l = masked_mse(model(x, t, ctx, cos, sin, smask), target, mask)
        l.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    step()
    train = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        train = min(train, time.perf_counter() - t0)
    print(json.dumps({"torch_fwd_ms": fwd * 1e3, "torch_train_step_ms": train * 1e3, "torch": torch.__version__, "threads": threads}))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "fixture":
        fixture(sys.argv[2])
    elif len(sys.argv) >= 2 and sys.argv[1] == "bench":
        th = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 2
        reps = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 3
        bench(th, reps)
    else:
        print(__doc__)
        sys.exit(2)
