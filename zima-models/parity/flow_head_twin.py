"""PyTorch twin of the zima guidance-free flow head (`zima_models::models::flow_head::FlowHead`).

  python flow_head_twin.py fixture OUT.safetensors   write the parity fixture read by
                                                     `zima-models/tests/flow_head.rs`

Written from the module docs of `models/flow_head.rs` (and the block rules shared with
`models_twin.py`), not from Rust numbers:

* context = [obs_embedding(view tokens of the valid views) ; state_embedding(s) ;
  text_embedding(text)], a view token being the mean of the view's patch tokens of the latest
  frame followed by the one-hot of its canvas row; invalid views are absent from the context;
* the H action tokens (`values·mask ‖ mask`, action_embedding) are the only self-attention
  tokens, non-causal, padded actions (index ≥ action_valid) neither keys nor queries (a query
  with no key outputs 0); RoPE at (k + 1, −1, −1); cross-attention to the context without a mask;
* per-action timesteps σ·1000 (0 on the clean prefix) through time_embedding/time_projection,
  Wan blocks, the modulated action head → [B, H, 100].

The twin computes in float64 from float32 weights/inputs, so the fixture is the f64 reference of
the f32 Rust computation. Fixture keys: `w.*` weights, `in.*` inputs, `out.velocity`, `out.loss`
(masked MSE against `in.target` under `in.loss_mask`), `grad.*` every parameter gradient.
Metadata: `version` (must match FIXTURE_VERSION in `tests/flow_head.rs`), `config` (the
FlowHeadConfig JSON), `case` (prefix, action_valid, view_valid).
"""
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from engine_block_twin import rope_tables, sinusoidal  # noqa: E402
from models_twin import (A, attention, block, linear, masked_mse, mlp, mod_head,  # noqa: E402,F401
                         random_weights, vector_tokens)

FIXTURE_VERSION = "1"

# FlowHeadConfig of the fixture: small sizes, geometry of Config::tiny() with 32×32 views
# (canvas latent 12×4, patch 2×2 → 3 views × 2 rows × 2 cols = 12 tokens, 4 per view).
CFG = {"dim": 16, "heads": 2, "layers": 2, "ffn_dim": 32, "text_dim": 16, "freq_dim": 16,
       "eps": 1e-6, "rope_theta": 10000.0, "horizon": 8, "views": 3, "latent_channels": 4,
       "latent_height": 12, "latent_width": 4, "patch": [2, 2]}


def shapes(c):
    d, td = c["dim"], c["latent_channels"] * c["patch"][0] * c["patch"][1]
    s = {}

    def lin(n, din, dout):
        s[n + ".weight"] = [dout, din]
        s[n + ".bias"] = [dout]
    lin("obs_embedding", td + c["views"], d)
    for n, din in (("state_embedding", 2 * A), ("text_embedding", c["text_dim"]), ("action_embedding", 2 * A)):
        lin(n + ".0", din, d)
        lin(n + ".2", d, d)
    lin("time_embedding.0", c["freq_dim"], d)
    lin("time_embedding.2", d, d)
    lin("time_projection.1", d, 6 * d)
    for l in range(c["layers"]):
        p = f"blocks.{l}"
        s[p + ".modulation"] = [1, 6, d]
        for att in ("self_attn", "cross_attn"):
            for n in "qkvo":
                lin(f"{p}.{att}.{n}", d, d)
            s[f"{p}.{att}.norm_q.weight"] = [d]
            s[f"{p}.{att}.norm_k.weight"] = [d]
        s[p + ".norm3.weight"] = [d]
        s[p + ".norm3.bias"] = [d]
        lin(p + ".ffn.0", d, c["ffn_dim"])
        lin(p + ".ffn.2", c["ffn_dim"], d)
    s["action_head.modulation"] = [1, 2, d]
    lin("action_head.head", d, A)
    return s


def view_tokens(obs, c, view_valid):
    """obs [B, To, Cz·P] -> [B, V', Cz·P + V]: mean of each valid view's tokens ‖ one-hot."""
    b = obs.shape[0]
    per_view = obs.shape[1] // c["views"]  # the canvas rows of a view are contiguous tokens
    out = []
    for v in range(c["views"]):
        if not view_valid[v]:
            continue
        m = obs[:, v * per_view:(v + 1) * per_view].mean(1)
        onehot = torch.zeros(b, c["views"], dtype=obs.dtype)
        onehot[:, v] = 1.0
        out.append(torch.cat([m, onehot], -1))
    return torch.stack(out, 1)


def forward(w, c, obs, view_valid, state, action, t, action_valid, text):
    d, heads, eps, h = c["dim"], c["heads"], c["eps"], c["horizon"]
    b = action.shape[0]
    ctx = torch.cat([linear(view_tokens(obs, c, view_valid), w, "obs_embedding"),
                     mlp(state, w, "state_embedding"), mlp(text, w, "text_embedding")], 1)
    x = mlp(action, w, "action_embedding")
    sin_t = sinusoidal(c["freq_dim"], t.reshape(-1)).double().view(b, h, c["freq_dim"])
    e = linear(F.silu(linear(sin_t, w, "time_embedding.0")), w, "time_embedding.2")
    e6 = linear(F.silu(e), w, "time_projection.1").view(b, h, 6, d)
    pos = torch.tensor([[k + 1, -1, -1] for k in range(h)], dtype=torch.float32)
    cos, sin = rope_tables(pos, d // heads, c["rope_theta"])
    cos, sin = cos.double(), sin.double()
    valid = torch.arange(h) < action_valid
    allowed = valid[:, None] & valid[None, :]
    for l in range(c["layers"]):
        x, _, _ = block(x, e6, ctx, w, f"blocks.{l}", heads, eps, cos, sin, allowed)
    return mod_head(x, e, w, "action_head", eps)


def fixture(path):
    from safetensors.torch import save_file
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(4321)
    c = CFG
    B, L, h = 2, 5, c["horizon"]
    p, action_valid, view_valid = 2, 6, [True, False, True]
    to = (c["latent_height"] // c["patch"][0]) * (c["latent_width"] // c["patch"][1])
    td = c["latent_channels"] * c["patch"][0] * c["patch"][1]
    f32 = lambda t: t.detach().float().contiguous()  # noqa: E731
    w32 = random_weights(shapes(c), gen)
    obs = torch.randn(B, to, td, generator=gen)  # the padded view holds values too: they must not matter
    slot = torch.zeros(B, A)
    slot[0, :17] = 1.0
    slot[1, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 20, 21, 22, 23, 24, 25, 26]] = 1.0
    state = vector_tokens(torch.randn(B, 1, A, generator=gen), slot[:, None])
    a0 = torch.randn(B, h, A, generator=gen)
    noise = torch.randn(B, h, A, generator=gen)
    sigma = torch.rand(B, generator=gen) * 0.9 + 0.05
    s_tok = sigma.view(B, 1, 1).expand(B, h, 1).clone()
    s_tok[:, :p] = 0.0  # clean committed prefix
    a_t = (1 - s_tok) * a0 + s_tok * noise
    action = vector_tokens(a_t, slot[:, None])
    target = noise - a0
    loss_mask = slot[:, None].expand(B, h, A).clone()
    loss_mask[:, :p] = 0.0  # the prefix is not supervised
    loss_mask[:, action_valid:] = 0.0  # RTC padding
    t = (torch.tensor(1000.0) * s_tok[..., 0]).float()  # [B, H] σ·1000 in float32
    text = torch.randn(B, L, c["text_dim"], generator=gen)
    wd = {n: v.double().requires_grad_(True) for n, v in w32.items()}
    vel = forward(wd, c, obs.double(), view_valid, state.double(), action.double(), t, action_valid,
                  text.double())
    loss = masked_mse(vel, target.double(), loss_mask.double())
    loss.backward()
    out = {}
    for n, v in w32.items():
        out["w." + n] = v
        assert wd[n].grad is not None, n
        out["grad." + n] = f32(wd[n].grad)
    out.update({"in.obs": f32(obs), "in.state": f32(state), "in.action": f32(action), "in.timesteps": f32(t),
                "in.text": f32(text), "in.target": f32(target), "in.loss_mask": f32(loss_mask),
                "out.velocity": f32(vel), "out.loss": f32(loss.reshape(1))})
    meta = {"version": FIXTURE_VERSION, "torch": torch.__version__, "config": json.dumps(c),
            "case": json.dumps({"prefix": p, "action_valid": action_valid, "view_valid": view_valid})}
    save_file({k: v.contiguous().float() for k, v in out.items()}, path, metadata=meta)
    nbytes = os.path.getsize(path)
    print(f"wrote {path}: {len(out)} tensors ({nbytes / 1024:.0f} KiB), loss {loss.item():.6f}")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "fixture":
        fixture(sys.argv[2])
    else:
        print(__doc__)
        sys.exit(2)
