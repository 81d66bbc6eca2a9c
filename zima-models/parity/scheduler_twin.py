"""Twin of `zima_models::schedulers`: runs diffusers' flow-matching schedulers on a fixed fake model.

    python zima-models/parity/scheduler_twin.py zima-models/tests/fixtures/schedulers_v1.safetensors

Needs `torch`, `diffusers` and `safetensors` (written against diffusers 0.43.0). The fixture holds,
for every case `{euler,unipc}/{name}`:

  `.sigmas`   [N+1] f32  the scheduler's σ grid (diffusers `scheduler.sigmas`)
  `.timesteps`[N]        diffusers `scheduler.timesteps` (f32 for Euler, i64 for UniPC)
  `.x`        [N+1, ...] f64  the sample before each step, then the final sample
  `.v`        [N, ...]   f64  the fake model's output at each step

plus schedule-only cases `sched/{euler,unipc}/n{N}/s{shift}.{sigmas,timesteps}`.

The fake "model" is a fixed smooth function of the sample, the σ it is evaluated at and the flat
element index `i` (so multi-dimensional samples exercise the layout):

    v_i = -0.7 x_i + 0.3 σ + 0.5 sin(3 x_i) + 0.1 cos(0.37 i)

The Rust test (`zima-models/tests/schedulers_parity.rs`) evaluates the same function and compares
every per-step sample. Metadata `version` must equal FIXTURE_VERSION there; bump both when the
cases or the fake model change.

Samples and model outputs are float64 here; diffusers keeps its σ grid in float32 (and the
Euler step upcasts the sample to float32 first), which is what the Rust side mirrors.
"""
import sys

import diffusers
import numpy as np
import torch
from diffusers import FlowMatchEulerDiscreteScheduler, UniPCMultistepScheduler
from safetensors.torch import save_file

FIXTURE_VERSION = "1"


def fake_model(x, sigma):
    flat_index = torch.arange(x.numel(), dtype=torch.float64).reshape(x.shape)
    return -0.7 * x + 0.3 * float(sigma) + 0.5 * torch.sin(3.0 * x) + 0.1 * torch.cos(0.37 * flat_index)


def make(kind, shift):
    if kind == "euler":
        return FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=shift)
    return UniPCMultistepScheduler(
        num_train_timesteps=1000,
        solver_order=2,
        solver_type="bh2",
        predict_x0=True,
        lower_order_final=True,
        use_flow_sigmas=True,
        prediction_type="flow_prediction",
        flow_shift=shift,
    )


def run(kind, steps, shift, x0):
    sched = make(kind, shift)
    sched.set_timesteps(steps)
    x = x0.clone()
    xs, vs = [x.clone()], []
    assert len(set(sched.timesteps.tolist())) == steps, "duplicate timesteps would change diffusers' indexing"
    for t in sched.timesteps:
        # the σ the model is conditioned on is the scheduler's current σ (= t / 1000)
        sigma = sched.sigmas[len(vs)].item()
        v = fake_model(x, sigma)
        x = sched.step(v, t, x, return_dict=False)[0].to(torch.float64)
        xs.append(x.clone())
        vs.append(v)
    return sched.sigmas.clone(), sched.timesteps.clone(), torch.stack(xs), torch.stack(vs)


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "zima-models/tests/fixtures/schedulers_v1.safetensors"
    gen = torch.Generator().manual_seed(0)
    # diffusers' UniPC einsum wants a [batch, channel, ...] sample: at least two dimensions
    flat = torch.randn(2, 8, generator=gen, dtype=torch.float64)
    cube = torch.randn(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    tensors = {}
    cases = []
    for kind in ("euler", "unipc"):
        for steps in (2, 8):
            for shift in (1.0, 5.0):
                cases.append((kind, f"n{steps}_s{shift:g}", steps, shift, flat))
        cases.append((kind, "n8_s5_cube", 8, 5.0, cube))
        cases.append((kind, "n1_s5", 1, 5.0, flat))
        cases.append((kind, "n3_s3", 3, 3.0, flat))
    for kind, name, steps, shift, x0 in cases:
        sigmas, timesteps, xs, vs = run(kind, steps, shift, x0)
        key = f"{kind}/{name}"
        tensors[f"{key}.sigmas"] = sigmas.to(torch.float32).contiguous()
        tensors[f"{key}.timesteps"] = timesteps.contiguous()
        tensors[f"{key}.x"] = xs.contiguous()
        tensors[f"{key}.v"] = vs.contiguous()
    for kind in ("euler", "unipc"):
        for steps in (1, 2, 4, 8, 50):
            for shift in (1.0, 3.0, 5.0, 12.0):
                sched = make(kind, shift)
                sched.set_timesteps(steps)
                key = f"sched/{kind}/n{steps}/s{shift:g}"
                tensors[f"{key}.sigmas"] = sched.sigmas.to(torch.float32).contiguous()
                tensors[f"{key}.timesteps"] = sched.timesteps.contiguous()
    meta = {
        "version": FIXTURE_VERSION,
        "diffusers": diffusers.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "model": "v_i = -0.7 x_i + 0.3 sigma + 0.5 sin(3 x_i) + 0.1 cos(0.37 i)",
    }
    save_file(tensors, out, metadata=meta)
    print(f"wrote {len(tensors)} tensors to {out} (diffusers {diffusers.__version__})")


if __name__ == "__main__":
    main()
