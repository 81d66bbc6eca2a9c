"""Closed-loop evaluation: N episodes per task, per-task success and the task-macro average.

Policies:

- ``server`` — a policy served by ``zima serve``, driven through ``openpi-client``'s
  ``WebsocketClientPolicy``. Each request sends the keys, shapes and dtypes the server's
  metadata ``observation_spec`` states (cameras rendered at ``--size`` and resized to the
  spec with zima's own bilinear sampling, ``observation/state`` = ``obs[0:4]`` as float32, the
  task's instruction as ``prompt``) and receives an ``[H, 4]`` chunk of absolute hand targets
  + gripper commands. **Chunking**: the chunk is executed open-loop for ``--replan`` control
  steps, then the next request is made. The chunk's steps lie ``span / (H − 1)`` control steps
  apart (the training clips put ``H`` actions over the clip's span, ``--clip-span-steps``), so
  the target at control step ``s`` after the request is the chunk interpolated linearly at
  ``s / (span / (H − 1))``, converted into Meta-World's delta action against the current hand
  position. The server's ``server_timing`` (``infer_ms``, ``total_ms``) and the client's round
  trip are recorded per request.
- ``expert`` — Meta-World's scripted policy (the upper reference).
- ``random`` — uniform actions in ``[-1, 1]^4`` (seeded).

Success is Meta-World's ``info["success"]`` at any step within ``--max-steps``; the goal
distance is ``info["obj_to_target"]`` when the episode ends. Episode ``i``
of a task uses variant ``EVAL_VARIANT_START + i`` (goal/object positions never demonstrated).
The last stdout line is one JSON object (see :func:`summarise`).
"""

import json
import math
import sys
import time
import urllib.error
import urllib.request

import numpy as np

from . import env as mwenv
from .tasks import EVAL_VARIANT_START, VARIANTS_PER_ENV, instruction


class ExpertPolicy:
    name = "expert"

    def reset(self, te, obs):
        self._p = te.expert()

    def act(self, te, obs, step):
        return np.clip(self._p.get_action(obs), -1.0, 1.0)


class RandomPolicy:
    name = "random"

    def __init__(self, seed):
        self._rng = np.random.default_rng(seed)

    def reset(self, te, obs):
        pass

    def act(self, te, obs, step):
        return self._rng.uniform(-1.0, 1.0, size=4)


def wait_for_server(host, port, timeout_s):
    """Polls ``GET /healthz`` until the server answers (the client itself connects once)."""
    url = f"http://{host}:{port}/healthz"
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError) as e:
            last = e
        time.sleep(0.2)
    raise SystemExit(f"zima_metaworld: no policy server at {url} after {timeout_s:.0f} s ({last}); "
                     f"start one with `zima serve --config configs/metaworld/<policy>.toml --port {port}`")


class ServerPolicy:
    name = "server"

    def __init__(self, host, port, api_key, size, replan, clip_span_steps, wait_s, ensemble=None):
        from openpi_client import websocket_client_policy

        wait_for_server(host, port, wait_s)
        self.client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
        self.meta = self.client.get_server_metadata()
        spec = self.meta.get("observation_spec")
        shape = self.meta.get("action_shape")
        if not isinstance(spec, dict) or not shape or len(shape) != 2:
            raise SystemExit(f"zima_metaworld: the server's metadata has no observation_spec/action_shape: {self.meta}")
        self.spec = spec
        self.horizon, dim = int(shape[0]), int(shape[1])
        if dim != 4:
            raise SystemExit(f"zima_metaworld: the server returns {dim}-D actions; the Meta-World harness needs "
                             f"the sawyer_metaworld embodiment's 4 (served embodiment: {self.meta.get('embodiment')!r})")
        if self.horizon < 1:
            raise SystemExit("zima_metaworld: the server announces an empty action horizon")
        self.cameras = []
        for key, s in spec.items():
            if s.get("dtype") == "uint8":
                role = key.split("/", 1)[-1]
                if role not in mwenv.ROLE_TO_CAMERA:
                    raise SystemExit(f"zima_metaworld: the server wants image '{key}', but Meta-World cameras map to "
                                     f"{sorted('observation/' + r for r in mwenv.ROLE_TO_CAMERA)}")
                sh = s.get("shape", [])
                if len(sh) != 3 or sh[2] != 3:
                    raise SystemExit(f"zima_metaworld: image '{key}' has shape {sh}, expected [H, W, 3]")
                self.cameras.append((key, mwenv.ROLE_TO_CAMERA[role], int(sh[0]), int(sh[1])))
        st = spec.get("observation/state")
        if st is None or list(st.get("shape", [])) != [4]:
            raise SystemExit(f"zima_metaworld: the server's observation/state is {st}, expected float32 [4]")
        self.size = size
        self.replan = max(1, replan)
        self.dt_steps = clip_span_steps / max(self.horizon - 1, 1)
        self.span = clip_span_steps
        self.ensemble = ensemble
        self.infer_ms, self.total_ms, self.roundtrip_ms = [], [], []

    def reset(self, te, obs):
        self._plan = None
        self._since = 0
        self._plans = []  # (plan, control step it was requested at), oldest first
        self._step = 0

    def _request(self, te, obs):
        images = te.render(self.size, [cam for _, cam, _, _ in self.cameras])
        req = {}
        for key, cam, h, w in self.cameras:
            req[key] = mwenv.resize_bilinear(images[cam], h, w)
        req["observation/state"] = mwenv.native_state(obs).astype(np.float32)
        if "prompt" in self.spec:
            req["prompt"] = instruction(te.name)
        t0 = time.perf_counter()
        try:
            out = self.client.infer(req)
        except RuntimeError as e:
            raise SystemExit(f"zima_metaworld: the server refused the request: {e}")
        self.roundtrip_ms.append(1e3 * (time.perf_counter() - t0))
        timing = out.get("server_timing", {})
        if "infer_ms" in timing:
            self.infer_ms.append(float(timing["infer_ms"]))
        if "total_ms" in timing:
            self.total_ms.append(float(timing["total_ms"]))
        acts = np.asarray(out["actions"], dtype=np.float64)
        if acts.shape != (self.horizon, 4) or not np.all(np.isfinite(acts)):
            raise SystemExit(f"zima_metaworld: bad action chunk from the server: shape {acts.shape}")
        return acts

    def _target(self, s, plan=None):
        plan = self._plan if plan is None else plan
        u = min(s / self.dt_steps, self.horizon - 1)
        h0 = int(np.floor(u))
        h1 = min(h0 + 1, self.horizon - 1)
        w = u - h0
        return (1.0 - w) * plan[h0] + w * plan[h1]

    def _ensembled(self):
        """ACT's temporal ensembling: the chunks whose span still covers this step, weighted
        ``exp(-M·i)`` with ``i`` the chunk's age rank (0 the oldest)."""
        self._plans = [(p, t0) for p, t0 in self._plans if self._step - t0 <= self.span]
        acc, wsum = 0.0, 0.0
        for i, (p, t0) in enumerate(self._plans):
            w = math.exp(-self.ensemble * i)
            acc = acc + w * self._target(self._step - t0, p)
            wsum += w
        return acc / wsum

    def act(self, te, obs, step):
        if self._plan is None or self._since >= self.replan:
            self._plan = self._request(te, obs)
            self._plans.append((self._plan, self._step))
            self._since = 0
        target = self._target(self._since) if self.ensemble is None else self._ensembled()
        self._since += 1
        self._step += 1
        return mwenv.env_action_from_target(obs, target)

    def timing(self):
        def mean(v):
            return round(float(np.mean(v)), 3) if v else None

        def p(v, q):
            return round(float(np.percentile(v, q)), 3) if v else None

        return {
            "requests": len(self.roundtrip_ms),
            "server_infer_ms_mean": mean(self.infer_ms), "server_infer_ms_p50": p(self.infer_ms, 50),
            "server_infer_ms_p99": p(self.infer_ms, 99),
            "server_total_ms_mean": mean(self.total_ms),
            "client_roundtrip_ms_mean": mean(self.roundtrip_ms),
        }


def run(policy, tasks, heldout, episodes, max_steps, benchmark_seed, log):
    """Runs ``episodes`` episodes of every task; returns the per-task results."""
    if episodes < 1:
        raise SystemExit("zima_metaworld: --episodes must be at least 1")
    if EVAL_VARIANT_START + episodes > VARIANTS_PER_ENV:
        raise SystemExit(f"zima_metaworld: at most {VARIANTS_PER_ENV - EVAL_VARIANT_START} evaluation episodes per task")
    results = {}
    for split, names in (("train", tasks), ("heldout", heldout)):
        for task in names:
            te = mwenv.TaskEnv(task, benchmark_seed)
            t0 = time.perf_counter()
            succ, lengths, dists = 0, [], []
            for i in range(episodes):
                obs = te.reset(EVAL_VARIANT_START + i)
                policy.reset(te, obs)
                ok, k = False, 0
                for k in range(max_steps):
                    obs, success = te.step(policy.act(te, obs, k))
                    if success:
                        ok = True
                        break
                succ += int(ok)
                lengths.append(k + 1)
                if te.last_goal_distance is not None:
                    dists.append(te.last_goal_distance)
            te.close()
            results[task] = {"split": split, "successes": succ, "attempts": episodes,
                             "success_rate": succ / episodes, "ci95": wilson95(succ, episodes),
                             "mean_goal_distance_m": float(np.mean(dists)) if dists else None,
                             "mean_steps": float(np.mean(lengths)),
                             "wall_s": round(time.perf_counter() - t0, 2)}
            log(f"  {policy.name:<7} {split:<7} {task:<26} {succ}/{episodes}  ({time.perf_counter() - t0:.1f} s)")
    return results


Z95 = 1.959963984540054


def wilson95(successes, trials):
    """The 95% Wilson score interval ``[low, high]`` of ``successes`` in ``trials`` (``[0, 1]``
    for no trials) — the same arithmetic as ``zima_runtime::closed_loop::wilson95``."""
    if trials <= 0:
        return [0.0, 1.0]
    n = float(trials)
    p = min(successes, trials) / n
    z2 = Z95 * Z95
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z95 / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return [max(0.0, centre - half), min(1.0, centre + half)]


def split_summary(results, split):
    """One split's figures, the keys `zima demo` reports per split: task-macro success, episodes,
    successes, the pooled 95% Wilson interval and the mean goal distance (None when unknown)."""
    rows = [r for r in results.values() if r["split"] == split]
    episodes = sum(r["attempts"] for r in rows)
    successes = sum(r["successes"] for r in rows)
    dists = [r["mean_goal_distance_m"] for r in rows if r.get("mean_goal_distance_m") is not None]
    return {
        "task_macro_success": round(float(np.mean([r["success_rate"] for r in rows])), 4) if rows else 0.0,
        "episodes": episodes,
        "successes": successes,
        "ci95": wilson95(successes, episodes),
        "mean_goal_distance_m": float(np.mean(dists)) if dists else None,
        "tasks": {t: [r["successes"], r["attempts"]] for t, r in results.items() if r["split"] == split},
    }


def summarise(policy, results, args, wall_s):
    """The final JSON object: per-task successes/attempts, task-macro averages, server latency,
    and ``splits`` (``seen`` = the training tasks; the held-out tasks as ``video_only`` when
    ``--heldout-split video_only`` says their videos were in the training data, else ``unseen``)."""
    def macro(split=None):
        rates = [r["success_rate"] for r in results.values() if split is None or r["split"] == split]
        return round(float(np.mean(rates)), 4) if rates else None

    heldout_name = getattr(args, "heldout_split", "unseen")
    out = {
        "policy": policy.name,
        "tasks": results,
        "splits": {"seen": split_summary(results, "train"), heldout_name: split_summary(results, "heldout")},
        "task_macro": macro(),
        "task_macro_train": macro("train"),
        "task_macro_heldout": macro("heldout"),
        "episodes_per_task": args.episodes,
        "variants": [EVAL_VARIANT_START, EVAL_VARIANT_START + args.episodes],
        "max_steps": args.max_steps,
        "benchmark_seed": args.benchmark_seed,
        "seed": args.seed,
        "wall_s": round(wall_s, 2),
    }
    if isinstance(policy, ServerPolicy):
        t = policy.timing()
        out["mean_server_latency_ms"] = t["server_infer_ms_mean"]
        out["latency"] = t
        out["chunking"] = {"action_shape": [policy.horizon, 4], "replan_every_steps": policy.replan,
                           "action_dt_steps": round(policy.dt_steps, 4), "image_size": policy.size,
                           "ensemble": policy.ensemble}
        out["server"] = {k: policy.meta.get(k) for k in ("embodiment", "policy", "zima_version")}
    else:
        out["mean_server_latency_ms"] = None
    return out


def main(args, tasks, heldout, mode):
    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    if mode == "expert":
        policy = ExpertPolicy()
    elif mode == "random":
        policy = RandomPolicy(args.seed)
    else:
        policy = ServerPolicy(args.host, args.port, args.api_key, args.size, args.replan, args.clip_span_steps, args.wait,
                              getattr(args, "ensemble", None))
        log(f"zima_metaworld eval: server policy {policy.meta.get('policy')!r} ({policy.meta.get('embodiment')}), "
            f"chunk {policy.horizon}x4, replan every {policy.replan} steps")
    t0 = time.perf_counter()
    results = run(policy, tasks, heldout, args.episodes, args.max_steps, args.benchmark_seed, log)
    print(json.dumps(summarise(policy, results, args, time.perf_counter() - t0)), flush=True)
