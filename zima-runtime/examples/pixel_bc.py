"""The PyTorch half of the `pixel_bc` example: a plain CNN behaviour-cloning policy on the
tabletop's rendered views (see pixel_bc.rs for the record format and the evaluation).

    python pixel_bc.py train <records> <model.pt> [--minutes 5] [--steps 0] [--size 32] [--state] [--shift 0]
                             [--bottleneck 0] [--flow]
    python pixel_bc.py serve <model.pt>          # started by `pixel_bc eval`

Model: the three views stacked as channels → 4 convolutions (32 5×5/2, 64 3×3/2, 64 3×3/2,
128 3×3/2, ReLU) flattened, a learned 32-D task embedding (and with --state the normalised
joints) → MLP 256-256 → the 16 × 8 chunk, normalised per dimension; MSE, Adam 3e-4, batch 64.
--shift k: random translations of up to k pixels (replicate padding) while training.
--bottleneck n: a linear map of the flattened conv features onto n values before the MLP (zima's
conv stem projects its map onto the head's width, 32 for `mini-px`).
--flow: flow matching as zima's head trains (the noised chunk and σ join the MLP's input, σ drawn on
zima's grid shifted by 5, target ε − y), served by 8 Euler steps from noise.
"""

import argparse
import struct
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

AHEAD, WIDTH, VIEW = 16, 8, 64
REQ = np.dtype([("task", "u1"), ("state", "<f4", 8), ("img", "u1", (3, VIEW, VIEW, 3))])
REC = np.dtype([("task", "u1"), ("state", "<f4", 8), ("y", "<f4", AHEAD * WIDTH), ("img", "u1", (3, VIEW, VIEW, 3))])


def to_input(img, size):
    """uint8 ``[n, 3 views, 64, 64, 3]`` → float ``[n, 9, size, size]`` in [0, 1] (area resize)."""
    x = torch.from_numpy(np.array(img)).permute(0, 1, 4, 2, 3).reshape(img.shape[0], 9, VIEW, VIEW)
    x = x.float() / 255.0
    return x if size == VIEW else F.adaptive_avg_pool2d(x, size)


class Net(nn.Module):
    def __init__(self, size, n_tasks, state, bottleneck=0, flow=False):
        super().__init__()
        self.flow = flow
        self.conv = nn.Sequential(nn.Conv2d(9, 32, 5, 2, 2), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
                                  nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(), nn.Conv2d(64, 128, 3, 2, 1), nn.ReLU())
        with torch.no_grad():
            nf = self.conv(torch.zeros(1, 9, size, size)).numel()
        self.squeeze = nn.Linear(nf, bottleneck) if bottleneck > 0 else None
        nf = bottleneck if bottleneck > 0 else nf
        self.task = nn.Embedding(n_tasks, 32)
        self.state = state
        extra = (8 if state else 0) + (AHEAD * WIDTH + 1 if flow else 0)
        self.mlp = nn.Sequential(nn.Linear(nf + 32 + extra, 256), nn.ReLU(), nn.Linear(256, 256),
                                 nn.ReLU(), nn.Linear(256, AHEAD * WIDTH))

    def forward(self, x, st, t, noisy=None, sigma=None):
        """The chunk (regression) or, with ``flow``, the velocity ``ε − y`` at the noised chunk."""
        f = self.conv(x).flatten(1)
        f = [f if self.squeeze is None else self.squeeze(f), self.task(t)]
        if self.state:
            f.append(st)
        if self.flow:
            f += [noisy, sigma[:, None]]
        return self.mlp(torch.cat(f, 1))

    def act(self, x, st, t, steps=8, shift=5.0):
        """The normalised chunk: the regression output, or Euler steps from noise along the flow
        (σ on zima's shifted grid, ``σ(u) = s·u / (1 + (s − 1)·u)``)."""
        if not self.flow:
            return self(x, st, t)
        y = torch.randn(x.shape[0], AHEAD * WIDTH)
        for i in range(steps):
            s0, s1 = (shifted(1.0 - k / steps, shift) for k in (i, i + 1))
            y = y + (s1 - s0) * self(x, st, t, y, torch.full((x.shape[0],), s0))
        return y


def shifted(u, shift):
    return shift * u / (1.0 + (shift - 1.0) * u)


def shift(x, k):
    if k <= 0:
        return x
    n, c, h, w = x.shape
    p = F.pad(x, (k, k, k, k), mode="replicate")
    dx = torch.randint(0, 2 * k + 1, (n,))
    dy = torch.randint(0, 2 * k + 1, (n,))
    idx_y = (torch.arange(h)[None, :] + dy[:, None])  # [n, h]
    idx_x = (torch.arange(w)[None, :] + dx[:, None])
    p = p[torch.arange(n)[:, None, None, None], torch.arange(c)[None, :, None, None], idx_y[:, None, :, None],
          idx_x[:, None, None, :]]
    return p


def train(a):
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    with open(a.records, "rb") as fh:
        magic, n_tasks, view, ahead, width = struct.unpack("<5I", fh.read(20))
        assert magic == int.from_bytes(b"ZPBC", "little") and (view, ahead, width) == (VIEW, AHEAD, WIDTH)
        rec = np.fromfile(fh, dtype=REC)
    n = len(rec)
    # float views, resized once (in slices: a float copy of every 64×64 view at once is large)
    x_all = torch.cat([to_input(rec["img"][k:k + 4096], a.size) for k in range(0, n, 4096)])
    st = torch.from_numpy(rec["state"].copy())
    y = torch.from_numpy(rec["y"].copy())
    t = torch.from_numpy(rec["task"].astype(np.int64))
    sm, ss = st.mean(0), st.std(0).clamp_min(1e-3)
    ym, ys = y.mean(0), y.std(0).clamp_min(1e-3)
    net = Net(a.size, n_tasks, a.state, a.bottleneck, a.flow)
    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    t0, step = time.time(), 0
    while time.time() - t0 < a.minutes * 60 and (a.steps <= 0 or step < a.steps):
        i = torch.randint(0, n, (a.batch,))
        xb = shift(x_all[i], a.shift)
        yb, sb = (y[i] - ym) / ys, (st[i] - sm) / ss
        if a.flow:
            # flow matching as zima's head trains: σ on the shifted grid, target ε − y
            sg = shifted(torch.rand(a.batch), 5.0)
            e = torch.randn_like(yb)
            loss = F.mse_loss(net(xb, sb, t[i], (1 - sg[:, None]) * yb + sg[:, None] * e, sg), e - yb)
        else:
            loss = F.mse_loss(net(xb, sb, t[i]), yb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 2000 == 0:
            print(f"step {step} loss {loss.item():.4f} ({time.time() - t0:.0f} s)", file=sys.stderr)
    print(f"trained {step} steps at batch {a.batch} on {n} records in {time.time() - t0:.0f} s, loss {loss.item():.4f}",
          file=sys.stderr)
    torch.save({"net": net.state_dict(), "norm": (sm, ss, ym, ys), "size": a.size, "n_tasks": n_tasks,
                "state": a.state, "bottleneck": a.bottleneck, "flow": a.flow, "steps": step}, a.model)


def serve(a):
    torch.set_num_threads(1)
    ck = torch.load(a.model, weights_only=False)
    torch.manual_seed(0)
    net = Net(ck["size"], ck["n_tasks"], ck["state"], ck.get("bottleneck", 0), ck.get("flow", False))
    net.load_state_dict(ck["net"])
    net.eval()
    sm, ss, ym, ys = ck["norm"]
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        buf = inp.read(REQ.itemsize)
        if len(buf) < REQ.itemsize:
            return
        r = np.frombuffer(buf, dtype=REQ)
        with torch.no_grad():
            x = to_input(r["img"], ck["size"])
            st = (torch.from_numpy(r["state"].copy()) - sm) / ss
            yb = net.act(x, st, torch.from_numpy(r["task"].astype(np.int64)))[0] * ys + ym
        out.write(yb.numpy().astype("<f4").tobytes())
        out.flush()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("records")
    t.add_argument("model")
    t.add_argument("--minutes", type=float, default=5.0)
    t.add_argument("--size", type=int, default=32)
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--state", action="store_true")
    t.add_argument("--shift", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: the minutes decide)")
    t.add_argument("--flow", action="store_true",
                   help="flow matching (zima's objective) instead of regression; served with 8 Euler steps")
    t.add_argument("--bottleneck", type=int, default=0,
                   help="project the conv features onto this many values before the MLP (0: none)")
    s = sub.add_parser("serve")
    s.add_argument("model")
    a = p.parse_args()
    train(a) if a.cmd == "train" else serve(a)


if __name__ == "__main__":
    main()
