"""``python -m zima_metaworld {gen,eval,expert,random,bench}`` — see the package docstring."""

import argparse
import sys


def _common_eval(p):
    p.add_argument("--tasks", default="ml10-train", help="training-task list: splits and/or env names, comma-separated")
    p.add_argument("--heldout", default="", help="held-out task list (reported separately), e.g. ml10-test")
    p.add_argument("--episodes", type=int, default=5, help="episodes per task (variants 25, 26, ...)")
    p.add_argument("--max-steps", type=int, default=200, help="control steps per episode (Meta-World's own cap is 500)")
    p.add_argument("--benchmark-seed", type=int, default=0, help="seed of metaworld.MT1 (which 50 variants)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random policy")
    p.add_argument("--heldout-split", choices=["unseen", "video_only"], default="unseen",
                   help="how the held-out tasks are reported: video_only when their expert videos "
                        "(no states, no actions) were in the training data")


def parser():
    ap = argparse.ArgumentParser(prog="python -m zima_metaworld", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    g = sub.add_parser("gen", help="record scripted-expert demonstrations as MCAP (cached)")
    g.add_argument("--tasks", default="ml10-train")
    g.add_argument("--episodes", type=int, default=10, help="successful episodes per task")
    g.add_argument("--out", default="runs/metaworld/data")
    g.add_argument("--size", type=int, default=64, help="rendered image side (pixels)")
    g.add_argument("--frame-every", type=int, default=2, help="render the cameras every N control steps (80 Hz / N)")
    g.add_argument("--post-success", type=int, default=16, help="steps recorded after the first success")
    g.add_argument("--max-steps", type=int, default=300)
    g.add_argument("--benchmark-seed", type=int, default=0)
    g.add_argument("--force", action="store_true", help="regenerate even when cached")
    g.add_argument("--video-only", action="store_true",
                   help="record the cameras and the instruction only (no joint states, no actions): "
                        "video for stage I of tasks that get no action data")

    e = sub.add_parser("eval", help="evaluate a policy served by `zima serve`")
    _common_eval(e)
    e.add_argument("--host", default="127.0.0.1")
    e.add_argument("--port", type=int, default=8000)
    e.add_argument("--api-key", default=None)
    e.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the server's /healthz")
    e.add_argument("--size", type=int, default=64, help="render size before resizing to the server's spec")
    e.add_argument("--replan", type=int, default=16, help="control steps executed open-loop per chunk")
    e.add_argument("--ensemble", type=float, default=None, metavar="M",
                   help="temporal ensembling: every chunk still covering the step votes, weighted exp(-M*age_in_chunks); "
                        "off by default (the newest chunk alone)")
    e.add_argument("--clip-span-steps", type=float, default=32.0,
                   help="control steps one training clip spans (frames_per_chunk*chunks*frame_stride*frame_every)")

    for name, text in (("expert", "the scripted expert"), ("random", "a uniform random policy")):
        _common_eval(sub.add_parser(name, help=f"evaluate {text} (no server)"))

    b = sub.add_parser("bench", help="render cost per frame and one expert episode's time")
    b.add_argument("--task", default="pick-place-v3")
    b.add_argument("--size", type=int, default=64)
    b.add_argument("--frames", type=int, default=30)
    return ap


def bench(args):
    import json
    import time

    from . import env as mwenv

    te = mwenv.TaskEnv(args.task)
    obs = te.reset(0)
    te.render(args.size)  # context creation
    t0 = time.perf_counter()
    n = 0
    for _ in range(max(1, args.frames // 3)):
        te.render(args.size)
        n += 3
    per_frame = (time.perf_counter() - t0) / n
    expert = te.expert()
    t0 = time.perf_counter()
    k, ok = 0, False
    for k in range(te.max_path_length):
        obs, ok = te.step(expert.get_action(obs))
        if ok:
            break
    ep = time.perf_counter() - t0
    te.close()
    print(json.dumps({"task": args.task, "size": args.size, "render_ms_per_frame": round(per_frame * 1e3, 2),
                      "expert_steps": k + 1, "expert_success": ok, "expert_episode_s_no_render": round(ep, 3),
                      "expert_ms_per_step": round(ep * 1e3 / (k + 1), 3)}))


def main(argv=None):
    args = parser().parse_args(argv)
    from .tasks import resolve

    if args.cmd == "bench":
        return bench(args)
    if args.cmd == "gen":
        from . import gen

        if args.episodes < 1 or args.size < 8 or args.frame_every < 1 or args.max_steps < 10:
            raise SystemExit("zima_metaworld gen: need --episodes >= 1, --size >= 8, --frame-every >= 1, --max-steps >= 10")
        return gen.main(args, resolve(args.tasks))
    from . import evaluate

    tasks = resolve(args.tasks) if args.tasks else []
    heldout = resolve(args.heldout) if args.heldout else []
    if args.max_steps < 1:
        raise SystemExit("zima_metaworld: --max-steps must be positive")
    mode = "server" if args.cmd == "eval" else args.cmd
    return evaluate.main(args, tasks, heldout, mode)


if __name__ == "__main__":
    sys.exit(main())
