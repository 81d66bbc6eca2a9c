"""A reference policy outside zima: a plain CNN behaviour-cloning policy in PyTorch, trained on
the same recordings and evaluated by the same loop, so zima's heads have a yardstick that
shares nothing with them but the data.

    python -m zima_metaworld.bc --data runs/metaworld/data --minutes 5 [--target chunk --relative]

Needs ``torch`` beside the harness requirements (``pip install torch``; not installed by CI).

* **Data**: every ``<task>.mcap`` of ``--data`` (``python -m zima_metaworld gen``); one sample
  per recorded frame (40 Hz): the ``--cams`` views resized to ``--size`` (zima's
  bilinear sampling), the state ``obs[0:4]``, the task's index.
* **Model**: per sample the views stacked as channels → 4 convolutions (32 5×5/2, 64 3×3/2,
  64 3×3/2, 128 3×3/2, ReLU) flattened, with the normalised state and a learned 32-D task
  embedding → MLP 256-256 → the output, normalised per dimension.
* **Outputs** (``--target``): ``delta`` — Meta-World's delta action at the frame, held for 2
  control steps; ``chunk`` — zima's action representation: ``--horizon`` absolute hand targets +
  gripper commands over ``--span`` control steps (``--relative``: hand targets relative to the
  current hand position, zima's chunk-relative encoding), run for ``--replan`` steps and
  interpolated as ``zima_metaworld eval`` runs a served chunk.
* **Loss**: MSE regression, or ``--flow``: conditional flow matching (noise → action, linear
  path, ``t ~ U(0, 1)``), sampled with 8 Euler steps from Gaussian noise, zima's objective.
* Adam 3e-4, batch 64, for ``--minutes`` of wall time on ``torch.get_num_threads()`` threads.

The last stdout line is the evaluation's JSON object (the keys of ``zima_metaworld eval``) with
``bc`` (the settings and the training steps) added.
"""

import argparse
import io
import json
import os
import sys
import time

import numpy as np

from . import env as mwenv
from .evaluate import run, summarise
from .tasks import resolve

CAMS = ["exterior_1", "exterior_2", "wrist"]


def load(data_dir, tasks):
    """``{task: [episode dicts]}`` of state, env action and per-camera uint8 frames."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from PIL import Image

    out = {}
    for task in tasks:
        path = os.path.join(data_dir, f"{task}.mcap")
        if not os.path.exists(path):
            raise SystemExit(f"zima_metaworld.bc: no recording {path} (run `python -m zima_metaworld gen` first)")
        eps, cur = [], None
        with open(path, "rb") as fh:
            for _, ch, msg, dec in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                t = ch.topic
                if t == "/episode":
                    if json.loads(dec.data)["event"] == "begin":
                        cur = {"state": [], "act": [], "img": {}}
                    elif cur is not None:
                        eps.append(cur)
                        cur = None
                elif cur is None:
                    continue
                elif t == "/joint_states":
                    cur["state"].append(dec.position)
                elif t == "/metaworld/env_action":
                    cur["act"].append(dec.data)
                elif t.endswith("/image_raw/compressed"):
                    img = np.asarray(Image.open(io.BytesIO(bytes(dec.data))).convert("RGB"))
                    cur["img"].setdefault(t.split("/")[1], []).append(img)
        out[task] = [{"state": np.array(e["state"]), "act": np.array(e["act"]),
                      **{k: np.stack(v) for k, v in e["img"].items()}} for e in eps]
    return out


def resize(img, size):
    return img if img.shape[0] == size else mwenv.resize_bilinear(img, size, size)


def to_input(imgs, size):
    """uint8 views ``[H, W, 3]`` → float ``[3·n, size, size]`` in ``[0, 1]``."""
    return np.concatenate([resize(i, size).transpose(2, 0, 1) for i in imgs], 0).astype(np.float32) / 255.0


def chunk_targets(state, act, s, horizon, span, relative):
    """Native targets (hand + 0.01·delta, gripper (a + 1)/2) interpolated at ``horizon`` times
    over ``span`` steps from step ``s``; past the episode's end the last one holds."""
    a = np.clip(act, -1.0, 1.0)
    tgt = np.concatenate([state[:, :3] + a[:, :3] * mwenv.ACTION_SCALE, (a[:, 3:] + 1.0) / 2.0], 1)
    u = s + np.arange(horizon) * span / max(horizon - 1, 1)
    y = np.stack([np.interp(u, np.arange(len(tgt)), tgt[:, j]) for j in range(4)], 1)
    if relative:
        y[:, :3] -= state[s, :3]
    return y.reshape(-1)


def samples(data, tasks, a):
    cams = CAMS[:a.cams]
    X, S, T, Y = [], [], [], []
    for ti, task in enumerate(tasks):
        for e in data[task]:
            n = min(len(e["state"]), len(e["act"]))
            st, ac = e["state"][:n], e["act"][:n]
            for k in range(e[cams[0]].shape[0]):
                s = 2 * k  # frames every 2 control steps (gen's default --frame-every)
                if s >= n:
                    break
                X.append(to_input([e[c][k] for c in cams], a.size))
                S.append(st[s])
                T.append(ti)
                Y.append(np.clip(ac[s], -1, 1) if a.target == "delta" else
                         chunk_targets(st, ac, s, a.horizon, a.span, a.relative))
    return (np.stack(X), np.array(S, np.float32), np.array(T), np.array(Y, np.float32))


def build(torch, nn, a, n_in, n_out, n_tasks):
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            c = 3 * a.cams
            self.conv = nn.Sequential(nn.Conv2d(c, 32, 5, 2, 2), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU(),
                                      nn.Conv2d(64, 64, 3, 2, 1), nn.ReLU(), nn.Conv2d(64, 128, 3, 2, 1), nn.ReLU())
            with torch.no_grad():
                nf = self.conv(torch.zeros(1, c, a.size, a.size)).numel()
            self.task = nn.Embedding(n_tasks, 32)
            extra = n_out + 1 if a.flow else 0
            self.mlp = nn.Sequential(nn.Linear(nf + n_in + 32 + extra, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                                     nn.Linear(256, n_out))

        def features(self, x, st, t):
            return torch.cat([self.conv(x).flatten(1), st, self.task(t)], 1)

        def forward(self, f, y_t=None, tau=None):
            return self.mlp(f if y_t is None else torch.cat([f, y_t, tau], 1))

        def predict(self, x, st, t):
            f = self.features(x, st, t)
            if not a.flow:
                return self(f)
            z = torch.randn(x.shape[0], n_out)
            for i in range(8):
                z = z + self(f, z, torch.full((x.shape[0], 1), i / 8)) / 8
            return z
    return Net()


class BCPolicy:
    name = "bc"

    def __init__(self, torch, net, norm, tasks, a):
        self.torch, self.net, self.norm, self.tasks, self.a = torch, net, norm, tasks, a

    def reset(self, te, obs):
        self._plan, self._since, self._act = None, 0, None

    def _predict(self, te, obs):
        torch, (sm, ss, ym, ys) = self.torch, self.norm
        ims = te.render(64, [mwenv.ROLE_TO_CAMERA[c] for c in CAMS[:self.a.cams]])
        x = torch.from_numpy(to_input([ims[mwenv.ROLE_TO_CAMERA[c]] for c in CAMS[:self.a.cams]], self.a.size))[None]
        st = (torch.tensor(obs[None, :4], dtype=torch.float32) - sm) / ss
        with torch.no_grad():
            y = self.net.predict(x, st, torch.tensor([self.tasks.index(te.name)]))[0] * ys + ym
        return y.numpy().astype(np.float64)

    def act(self, te, obs, step):
        a = self.a
        if a.target == "delta":
            if step % 2 == 0:
                self._act = self._predict(te, obs)
            return np.clip(self._act, -1.0, 1.0)
        if self._plan is None or self._since >= a.replan:
            self._plan = self._predict(te, obs).reshape(a.horizon, 4)
            if a.relative:
                self._plan[:, :3] += obs[:3]
            self._since = 0
        u = min(self._since / (a.span / max(a.horizon - 1, 1)), a.horizon - 1)
        h0 = int(u)
        h1 = min(h0 + 1, a.horizon - 1)
        target = (1 - (u - h0)) * self._plan[h0] + (u - h0) * self._plan[h1]
        self._since += 1
        return mwenv.env_action_from_target(obs, target)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m zima_metaworld.bc", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="runs/metaworld/data")
    p.add_argument("--tasks", default="ml10-train")
    p.add_argument("--target", choices=["delta", "chunk"], default="delta")
    p.add_argument("--relative", action="store_true")
    p.add_argument("--flow", action="store_true")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--cams", type=int, choices=[1, 2, 3], default=2)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--span", type=float, default=32.0)
    p.add_argument("--replan", type=int, default=8)
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--benchmark-seed", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    try:
        import torch
        import torch.nn as nn
        import torch.nn.functional as F
    except ImportError:
        raise SystemExit("zima_metaworld.bc needs torch: pip install torch")

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    torch.manual_seed(a.seed)
    tasks = resolve(a.tasks)
    X, S, T, Y = samples(load(a.data, tasks), tasks, a)
    X, S, T, Y = (torch.from_numpy(v) for v in (X, S, T, Y))
    sm, ss, ym, ys = S.mean(0), S.std(0) + 1e-6, Y.mean(0), Y.std(0) + 1e-6
    net = build(torch, nn, a, S.shape[1], Y.shape[1], len(tasks))
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    log(f"zima_metaworld.bc: {len(X)} samples, {sum(p.numel() for p in net.parameters())} parameters, "
        f"{torch.get_num_threads()} threads")
    t0, steps = time.monotonic(), 0
    while time.monotonic() - t0 < a.minutes * 60:
        i = torch.randint(0, len(X), (64,))
        f = net.features(X[i], (S[i] - sm) / ss, T[i])
        y = (Y[i] - ym) / ys
        if a.flow:
            z, tau = torch.randn_like(y), torch.rand(len(i), 1)
            loss = F.mse_loss(net(f, (1 - tau) * z + tau * y, tau), y - z)
        else:
            loss = F.mse_loss(net(f), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
    train_s = time.monotonic() - t0
    log(f"zima_metaworld.bc: {steps} steps in {train_s:.0f} s, last loss {loss.item():.4f}")
    net.eval()
    policy = BCPolicy(torch, net, (sm, ss, ym, ys), tasks, a)
    t1 = time.perf_counter()
    results = run(policy, tasks, [], a.episodes, a.max_steps, a.benchmark_seed, log)
    out = summarise(policy, results, a, time.perf_counter() - t1)
    out["bc"] = {**{k: v for k, v in vars(a).items()}, "steps": steps, "train_minutes": round(train_s / 60, 2)}
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
