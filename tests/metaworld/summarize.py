"""Markdown table of the Meta-World results: ``python summarize.py runs/metaworld/results [--json out.json]``.

Reads ``<policy>.json`` (the harness's final JSON line) for the expert, the random policy and
the served zima policies, and prints one row per task (successes/attempts, one column per
policy), the task-macro averages with their 95% Wilson intervals on the training and held-out
tasks, and the mean server latency. ``--json`` also writes the machine-readable summary: per
variant and split (``seen``, ``video_only`` / ``unseen``) the harness's ``splits`` figures, and
per variant ``train_minutes`` (from the ``train_<stage>.json`` lines beside them).
"""

import json
import os
import sys

ROWS = [
    ("expert", "scripted expert"),
    ("random", "random (uniform actions)"),
    ("policy_slow_only", "zima Slow only"),
    ("policy_slow_fast", "zima Slow + Fast (8 steps)"),
    ("policy_distilled", "zima distilled Fast (2 steps)"),
    ("policy_baseline", "no world model (Fast DiT, no guidance)"),
]

# the training stages behind each served variant
STAGES = {
    "policy_slow_only": ["stage1_video", "stage2_video_action", "stage3_post"],
    "policy_slow_fast": ["stage1_video", "stage2_video_action", "stage3_post", "stage3_fast"],
    "policy_distilled": ["stage1_video", "stage2_video_action", "stage3_post", "stage3_fast", "dmd_fast"],
    "policy_baseline": ["baseline_fast"],
}


def last_json(path):
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        text = fh.read().strip()
    return json.loads(text.splitlines()[-1]) if text else None


def train_minutes(folder, key):
    """Minutes of training behind a variant (None when a stage's summary is missing)."""
    secs = []
    for s in STAGES.get(key, []):
        r = last_json(os.path.join(folder, f"train_{s}.json"))
        if r is None or "train_seconds" not in r:
            return None
        secs.append(r["train_seconds"])
    return sum(secs) / 60.0 if secs else 0.0


def main(folder, json_out=None):
    results = {}
    for key, _ in ROWS:
        r = last_json(os.path.join(folder, f"{key}.json"))
        if r is not None:
            results[key] = r
    if not results:
        raise SystemExit(f"no results in {folder}")
    first = next(iter(results.values()))
    tasks = list(first["tasks"])
    cols = [(k, label) for k, label in ROWS]
    print("| task | split | " + " | ".join(label for _, label in cols) + " |")
    print("|---|---|" + "---|" * len(cols))

    def cell(key, fn):
        r = results.get(key)
        return "not yet measured" if r is None else fn(r)

    for t in tasks:
        split = "held out" if first["tasks"][t]["split"] == "heldout" else "train"
        row = [cell(k, lambda r: f"{r['tasks'][t]['successes']}/{r['tasks'][t]['attempts']}" if t in r["tasks"] else "—")
               for k, _ in cols]
        print(f"| {t} | {split} | " + " | ".join(row) + " |")
    fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
    def macro(r, split_key, legacy):
        sp = [v for k, v in r.get("splits", {}).items() if (k == "seen") == (split_key == "seen")]
        if not sp:
            return f"**{fmt(r[legacy])}**"
        lo, hi = sp[0]["ci95"]
        return f"**{fmt(sp[0]['task_macro_success'])}** [{lo:.2f}, {hi:.2f}]"

    print("| **task-macro** [95% Wilson] | train | " + " | ".join(cell(k, lambda r: macro(r, "seen", "task_macro_train")) for k, _ in cols) + " |")
    print("| **task-macro** [95% Wilson] | held out | " + " | ".join(cell(k, lambda r: macro(r, "held", "task_macro_heldout")) for k, _ in cols) + " |")
    lat = lambda r: "—" if r.get("mean_server_latency_ms") is None else f"{r['mean_server_latency_ms']:.1f} ms"  # noqa: E731
    print("| server latency (mean `infer_ms`) | | " + " | ".join(cell(k, lat) for k, _ in cols) + " |")
    print()
    print(f"Episodes per task: {first['episodes_per_task']} (variants {first['variants'][0]}–{first['variants'][1] - 1}), "
          f"max {first['max_steps']} steps, benchmark seed {first['benchmark_seed']}, random-policy seed {first['seed']}.")


    if json_out:
        names = {"expert": "expert", "random": "random", "policy_slow_only": "slow_only",
                 "policy_slow_fast": "slow_fast", "policy_distilled": "distilled", "policy_baseline": "baseline"}
        variants = {}
        for key, r in results.items():
            v = dict(r.get("splits", {}))
            if key in STAGES:
                v["train_minutes"] = train_minutes(folder, key)
            variants[names[key]] = v
        total = [train_minutes(folder, k) for k in ("policy_distilled", "policy_baseline")]
        summary = {"variants": variants,
                   "train_minutes": None if None in total else sum(total),
                   "episodes_per_task": first["episodes_per_task"]}
        with open(json_out + ".tmp", "w") as fh:
            json.dump(summary, fh, indent=1)
        os.replace(json_out + ".tmp", json_out)


if __name__ == "__main__":
    args = sys.argv[1:]
    out = None
    if "--json" in args:
        i = args.index("--json")
        out = args[i + 1]
        del args[i:i + 2]
    main(args[0] if args else "runs/metaworld/results", out)
