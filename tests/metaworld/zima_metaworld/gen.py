"""Expert demonstrations: Meta-World's scripted policies, rendered and recorded as MCAP.

One file per task, ``<out>/<task>.mcap``, holding ``episodes`` successful episodes on variants
``0, 1, …`` (a variant whose expert fails within ``max_steps`` is skipped and counted), and a
sidecar ``<task>.json`` with the settings and counts. A task whose sidecar matches the
requested settings is not generated again (the cache; ``--force`` regenerates). Files are
written to a temporary name and renamed, so an interrupted run leaves no half file.

Each episode: the expert acts until Meta-World reports success, then ``post_success`` more
steps (so clips can end after the goal is reached), at most ``max_steps`` steps; states and
actions at every 80 Hz step, the three cameras every ``frame_every`` steps.

``--video-only`` records the same episodes as frames and the instruction only — no joint
states, no actions — as ``<out>/video__<task>.mcap``: video of a task that no action data
covers (stage I and the video part of stage II read it; no action loss ever sees it).
"""

import json
import os
import sys
import time

import numpy as np

from . import env as mwenv
from .mcap_out import EpisodeFile
from .tasks import EVAL_VARIANT_START, instruction

T0 = 1_700_000_000 * 1_000_000_000
DT_NS = int(round(mwenv.CONTROL_DT * 1e9))


def settings_of(args):
    return {
        "size": args.size,
        "frame_every": args.frame_every,
        "post_success": args.post_success,
        "max_steps": args.max_steps,
        "benchmark_seed": args.benchmark_seed,
        "episodes": args.episodes,
        "video_only": bool(getattr(args, "video_only", False)),
        "format": 1,
    }


def _record_episode(te, variant, size, frame_every, post_success, max_steps):
    """Runs the expert on one variant; returns (messages, steps, success, render_s)."""
    obs = te.reset(variant)
    expert = te.expert()
    msgs = []  # (kind, offset_ns, payload)
    first_success = None
    render_s = 0.0
    k = 0
    for k in range(max_steps):
        t = k * DT_NS
        msgs.append(("state", t, mwenv.native_state(obs)))
        if k % frame_every == 0:
            r0 = time.perf_counter()
            msgs.append(("images", t, te.render(size)))
            render_s += time.perf_counter() - r0
        a = np.clip(expert.get_action(obs), -1.0, 1.0)
        msgs.append(("action", t, (mwenv.target_from_env_action(obs, a), a)))
        obs, success = te.step(a)
        if success and first_success is None:
            first_success = k
        if first_success is not None and k >= first_success + post_success:
            break
    steps = k + 1
    t_end = steps * DT_NS
    msgs.append(("state", t_end, mwenv.native_state(obs)))
    if steps % frame_every == 0:
        msgs.append(("images", t_end, te.render(size)))
    return msgs, steps, first_success is not None, render_s, t_end


def generate(tasks, args, log=print):
    """Generates (or finds cached) demonstrations for every task; returns a summary dict."""
    os.makedirs(args.out, exist_ok=True)
    want = settings_of(args)
    summary = {"out": os.path.abspath(args.out), "settings": want, "tasks": {}}
    t_all = time.perf_counter()
    video_only = bool(getattr(args, "video_only", False))
    prefix = "video__" if video_only else ""
    for task in tasks:
        path = os.path.join(args.out, f"{prefix}{task}.mcap")
        side = os.path.join(args.out, f"{prefix}{task}.json")
        if not args.force and os.path.exists(path) and os.path.exists(side):
            try:
                with open(side) as fh:
                    prev = json.load(fh)
                if prev.get("settings") == want:
                    log(f"  {task}: cached ({prev['episodes']} episodes) -> {path}")
                    summary["tasks"][task] = dict(prev, cached=True)
                    continue
            except (OSError, ValueError, KeyError):
                pass
        t0 = time.perf_counter()
        te = mwenv.TaskEnv(task, args.benchmark_seed)
        tmp = path + ".tmp"
        recorded, failed, steps_total, render_total, frames = 0, [], 0, 0.0, 0
        gap = (args.max_steps + 80) * DT_NS  # episodes 1 s apart on the time line
        meta = {
            "embodiment": "sawyer_metaworld", "dataset": "metaworld", "task": task,
            "instruction": instruction(task), "cameras": json.dumps(dict(mwenv.CAMERAS)),
            "settings": json.dumps(want), "source": "metaworld 3.1.1 scripted expert (tests/metaworld)",
        }
        with open(tmp, "wb") as fh:
            w = EpisodeFile(fh, meta)
            variant = 0
            while recorded < args.episodes and variant < EVAL_VARIANT_START:
                msgs, steps, success, render_s, t_end = _record_episode(
                    te, variant, args.size, args.frame_every, args.post_success, args.max_steps)
                render_total += render_s
                if not success:
                    failed.append(variant)
                    log(f"    {task} variant {variant}: expert failed within {args.max_steps} steps, skipped")
                    variant += 1
                    continue
                start = T0 + recorded * gap
                ep = f"{task}#{variant}"
                w.begin(ep, start)
                w.instruction(instruction(task), start)
                for kind, off, payload in msgs:
                    t = start + off
                    if kind == "state":
                        if not video_only:
                            w.state(payload, t)
                    elif kind == "action":
                        if not video_only:
                            w.action(payload[0], payload[1], t)
                    else:
                        frames += 1
                        for cam, role in mwenv.CAMERAS:
                            w.image(role, cam, payload[cam], t)
                w.end(ep, start + t_end)
                recorded += 1
                steps_total += steps
                variant += 1
            w.finish()
        te.close()
        if recorded < args.episodes:
            os.remove(tmp)
            raise SystemExit(f"zima_metaworld: {task}: only {recorded} successful expert episodes in variants "
                             f"0..{EVAL_VARIANT_START - 1} (failed: {failed}); ask for fewer episodes")
        os.replace(tmp, path)
        wall = time.perf_counter() - t0
        info = {
            "settings": want, "episodes": recorded, "variants": list(range(variant)), "failed_variants": failed,
            "steps": steps_total, "frames_per_camera": frames, "wall_s": round(wall, 2),
            "render_ms_per_frame": round(1e3 * render_total / max(frames * len(mwenv.CAMERAS), 1), 2),
            "bytes": os.path.getsize(path), "file": os.path.abspath(path),
        }
        with open(side + ".tmp", "w") as fh:
            json.dump(info, fh, indent=1)
        os.replace(side + ".tmp", side)
        summary["tasks"][task] = dict(info, cached=False)
        log(f"  {task}: {recorded} episodes, {steps_total} steps, {frames} frames x {len(mwenv.CAMERAS)} cameras, "
            f"{info['render_ms_per_frame']} ms/frame, {wall:.1f} s -> {path}")
    summary["wall_s"] = round(time.perf_counter() - t_all, 2)
    return summary


def main(args, tasks):
    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    log(f"zima_metaworld gen: {len(tasks)} tasks x {args.episodes} episodes, {args.size}x{args.size} images "
        f"every {args.frame_every} steps -> {args.out}")
    summary = generate(tasks, args, log)
    print(json.dumps(summary), flush=True)
