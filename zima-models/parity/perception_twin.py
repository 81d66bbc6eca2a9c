"""PyTorch twin of the Fast head's perception encoders: the conv stem
(`zima_models::models::conv_stem::ConvStem`) and the keypoint encoder
(`zima_models::models::keypoints::KeypointEncoder`).

  python perception_twin.py fixture OUT.safetensors   write the parity fixture read by
                                                      `zima-models/tests/perception_parity.rs`

Written from the module docs of `models/conv.rs`, `models/conv_stem.rs` and
`models/keypoints.rs`, with PyTorch's own convolution (`F.conv2d`, zero padding 1) and
softmax, not the gathers of the Rust code:

* the observation tokens `[B, To, Cz·ph·pw]` (tokens row-major over the canvas, values
  (channel, dy, dx)) are un-patchified to the canvas `[B, Cz, V·h, w]`, split into the `V` views
  `[B·V, Cz, h, w]`, and the last `Cr` channels kept;
* a Rust convolution weight `[C', 9·C]` has its columns ordered (tap, channel), taps row-major
  over the 3×3 window: as a PyTorch weight it is `w.view(C', 3, 3, C).permute(0, 3, 1, 2)`;
* conv stem: GELU(tanh) after every convolution, stride 1 then 2; the last maps flattened in
  (view, y, x, channel) order per sample, then `obs_conv.proj`; with `tokens`, the first map
  on the DiT token grid (`rows/ph × cols/pw`), one row per (view, y, x), through
  `obs_conv.tokens`;
* keypoints: conv1 → GELU(tanh) → conv2 (both stride 1); per channel a softmax over the `h·w`
  positions and the expected cell centre `((2x + 1)/w − 1, (2y + 1)/h − 1)`; flattened in
  (view, keypoint, (x, y)) order, then `obs_keypoints.proj`.

The twin computes in float64 from float32 weights and inputs. Fixture keys: `w.*` weights,
`in.tokens`, `in.target_conv`, `in.target_kp`, `in.target_tok`, `out.conv`, `out.kp` (`[B, 1, D]`
features), `out.tok` (`[B, To, D]` per-token features), `out.loss_conv`, `out.loss_kp`,
`out.loss_tok` (mean squared error against the targets) and `grad.*` every parameter gradient
of the three losses. Metadata: `version` (FIXTURE_VERSION in
`tests/perception_parity.rs`), `case` (the geometry and both configs, JSON).
"""
import json
import os
import sys

import torch
import torch.nn.functional as F

FIXTURE_VERSION = "2"

# views of 4×6 latent cells, 6 channels, 2×2 DiT patches; the encoders read the last 3
CASE = {"batch": 2, "views": 3, "rows": 4, "cols": 6, "channels": 6, "patch": [2, 2], "dim": 5,
        "conv": {"widths": [4, 6, 3], "channels": 3, "tokens": True},
        "keypoints": {"hidden": 4, "keypoints": 3, "channels": 3}}


def canvas_views(tokens, c):
    """[B, To, Cz·ph·pw] tokens → [B·V, Cr, h, w] latest-frame views (the last Cr channels)."""
    b, v, h, w, cz = c["batch"], c["views"], c["rows"], c["cols"], c["channels"]
    ph, pw = c["patch"]
    x = tokens.view(b, v * h // ph, w // pw, cz, ph, pw).permute(0, 3, 1, 4, 2, 5).reshape(b, cz, v * h, w)
    x = x.view(b, cz, v, h, w).permute(0, 2, 1, 3, 4).reshape(b * v, cz, h, w)
    return x


def conv(x, wt, bias, stride):
    cout, cols = wt.shape
    cin = cols // 9
    return F.conv2d(x, wt.view(cout, 3, 3, cin).permute(0, 3, 1, 2), bias, stride=stride, padding=1)


def gelu(x):
    return F.gelu(x, approximate="tanh")


def token_grid(c):
    return c["rows"] // c["patch"][0], c["cols"] // c["patch"][1]


def conv_stem(w, tokens, c):
    """(feature [B, 1, D], per-token features [B, V·h_t·w_t, D] of the first layer on the token grid)."""
    cfg = c["conv"]
    x = canvas_views(tokens, c)[:, -cfg["channels"]:]
    per_token = None
    for i in range(len(cfg["widths"])):
        x = gelu(conv(x, w[f"obs_conv.{i}.weight"], w[f"obs_conv.{i}.bias"], 1 if i == 0 else 2))
        if cfg.get("tokens") and per_token is None and tuple(x.shape[2:]) == token_grid(c):
            cells = x.permute(0, 2, 3, 1).reshape(c["batch"], -1, x.shape[1])  # (view, y, x) per sample
            per_token = cells @ w["obs_conv.tokens.weight"].T + w["obs_conv.tokens.bias"]
    flat = x.permute(0, 2, 3, 1).reshape(c["batch"], 1, -1)
    return flat @ w["obs_conv.proj.weight"].T + w["obs_conv.proj.bias"], per_token


def keypoints(w, tokens, c):
    cfg = c["keypoints"]
    h, wd = c["rows"], c["cols"]
    x = canvas_views(tokens, c)[:, -cfg["channels"]:]
    f1 = gelu(conv(x, w["obs_keypoints.conv1.weight"], w["obs_keypoints.conv1.bias"], 1))
    f2 = conv(f1, w["obs_keypoints.conv2.weight"], w["obs_keypoints.conv2.bias"], 1)
    p = torch.softmax(f2.flatten(2), dim=-1)  # [B·V, K, h·w]
    ys, xs = torch.meshgrid(torch.arange(h, dtype=p.dtype), torch.arange(wd, dtype=p.dtype), indexing="ij")
    cx = ((2 * xs + 1) / wd - 1).flatten()
    cy = ((2 * ys + 1) / h - 1).flatten()
    kp = torch.stack([p @ cx, p @ cy], dim=-1)  # [B·V, K, 2]
    flat = kp.reshape(c["batch"], 1, -1)
    return flat @ w["obs_keypoints.proj.weight"].T + w["obs_keypoints.proj.bias"]


def shapes(c):
    s = {}
    cin = c["conv"]["channels"]
    h, w = c["rows"], c["cols"]
    for i, cout in enumerate(c["conv"]["widths"]):
        s[f"obs_conv.{i}.weight"], s[f"obs_conv.{i}.bias"] = [cout, 9 * cin], [cout]
        if i > 0:
            h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
        if c["conv"].get("tokens") and (h, w) == token_grid(c) and "obs_conv.tokens.weight" not in s:
            s["obs_conv.tokens.weight"], s["obs_conv.tokens.bias"] = [c["dim"], cout], [c["dim"]]
        cin = cout
    s["obs_conv.proj.weight"], s["obs_conv.proj.bias"] = [c["dim"], c["views"] * h * w * cin], [c["dim"]]
    k = c["keypoints"]
    for n, out, inp in (("conv1", k["hidden"], 9 * k["channels"]), ("conv2", k["keypoints"], 9 * k["hidden"]),
                        ("proj", c["dim"], c["views"] * 2 * k["keypoints"])):
        s[f"obs_keypoints.{n}.weight"], s[f"obs_keypoints.{n}.bias"] = [out, inp], [out]
    return s


def f32(t):
    return t.detach().float().contiguous()


def fixture(path):
    from safetensors.torch import save_file

    c = CASE
    gen = torch.Generator().manual_seed(11)
    w32 = {}
    for n, shp in shapes(c).items():
        r = torch.randn(*shp, generator=gen)
        w32[n] = (0.3 * r if n.endswith("bias") else r / shp[1] ** 0.5).float()
    to = (c["views"] * c["rows"] // c["patch"][0]) * (c["cols"] // c["patch"][1])
    tokens = torch.randn(c["batch"], to, c["channels"] * c["patch"][0] * c["patch"][1], generator=gen)
    t_conv = torch.randn(c["batch"], 1, c["dim"], generator=gen)
    t_kp = torch.randn(c["batch"], 1, c["dim"], generator=gen)
    t_tok = torch.randn(c["batch"], to, c["dim"], generator=gen)
    wd = {n: v.double().requires_grad_(True) for n, v in w32.items()}
    y_conv, y_tok = conv_stem(wd, tokens.double(), c)
    y_kp = keypoints(wd, tokens.double(), c)
    l_conv = ((y_conv - t_conv.double()) ** 2).mean()
    l_kp = ((y_kp - t_kp.double()) ** 2).mean()
    l_tok = ((y_tok - t_tok.double()) ** 2).mean()
    (l_conv + l_kp + l_tok).backward()
    out = {}
    for n, v in w32.items():
        assert wd[n].grad is not None, n
        out["w." + n] = v
        out["grad." + n] = f32(wd[n].grad)
    out.update({"in.tokens": f32(tokens), "in.target_conv": f32(t_conv), "in.target_kp": f32(t_kp),
                "in.target_tok": f32(t_tok), "out.conv": f32(y_conv), "out.kp": f32(y_kp), "out.tok": f32(y_tok),
                "out.loss_conv": f32(l_conv.reshape(1)), "out.loss_kp": f32(l_kp.reshape(1)),
                "out.loss_tok": f32(l_tok.reshape(1))})
    meta = {"version": FIXTURE_VERSION, "torch": torch.__version__, "case": json.dumps(c)}
    save_file(out, path, metadata=meta)
    print(f"wrote {path}: {len(out)} tensors ({os.path.getsize(path) / 1024:.0f} KiB), "
          f"losses {l_conv.item():.6f} {l_kp.item():.6f}")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "fixture":
        fixture(sys.argv[2])
    else:
        print(__doc__)
        sys.exit(2)
