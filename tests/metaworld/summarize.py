"""Markdown table of the Meta-World results: ``python summarize.py runs/metaworld/results``.

Reads ``<policy>.json`` (the harness's final JSON line) for the expert, the random policy and
the served zima policies, and prints one row per task (successes/attempts, one column per policy), the task-macro
averages on the training and held-out tasks, and the mean server latency.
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
]


def main(folder):
    results = {}
    for key, _ in ROWS:
        path = os.path.join(folder, f"{key}.json")
        if os.path.exists(path):
            with open(path) as fh:
                text = fh.read().strip()
            if text:
                results[key] = json.loads(text.splitlines()[-1])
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
    print("| **task-macro** | train | " + " | ".join(cell(k, lambda r: f"**{fmt(r['task_macro_train'])}**") for k, _ in cols) + " |")
    print("| **task-macro** | held out | " + " | ".join(cell(k, lambda r: f"**{fmt(r['task_macro_heldout'])}**") for k, _ in cols) + " |")
    lat = lambda r: "—" if r.get("mean_server_latency_ms") is None else f"{r['mean_server_latency_ms']:.1f} ms"  # noqa: E731
    print("| server latency (mean `infer_ms`) | | " + " | ".join(cell(k, lat) for k, _ in cols) + " |")
    print()
    print(f"Episodes per task: {first['episodes_per_task']} (variants {first['variants'][0]}–{first['variants'][1] - 1}), "
          f"max {first['max_steps']} steps, benchmark seed {first['benchmark_seed']}, random-policy seed {first['seed']}.")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/metaworld/results")
