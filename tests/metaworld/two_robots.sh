#!/usr/bin/env bash
# Two robots in one world model (docs/results.md, "Two robots in one world model"): does the
# other robot's data in stage II help, hurt, or neither?
#
# Stage II on the Meta-World Sawyer's data and the tabletop Franka's episodes at once
# (configs/metaworld/stage2_mixed.toml: each robot through its own embodiment and normaliser),
# against stage II on each robot's own data alone, from the same stage I and for the same steps;
# then the same stage III and Fast head per robot from each Slow, and closed-loop evaluation on
# new scenes (Meta-World: 20 episodes per task on variants 25-44, ML10 train and the video-only
# test tasks; the tabletop: `zima eval`, 10 scenes per task).
#
# Needs runs/metaworld from tests/metaworld/run_all.sh (data, normaliser, stage I, and the
# Sawyer-only stages II, III and Fast head it trains) and runs/demo from `zima demo` (the
# Franka's data, normaliser and the stage configs it writes). Results: runs/two_robots/.
# Knobs (environment): VENV (/work/venv-mw), EPISODES (20), PORT (8765).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT="$PWD"
VENV="${VENV:-/work/venv-mw}"
EPISODES="${EPISODES:-20}"
PORT="${PORT:-8765}"
OUT="$ROOT/runs/two_robots"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p "$OUT"
for f in runs/metaworld/stage1_video/slow.safetensors runs/metaworld/stage3_fast/fast.safetensors \
  runs/demo/normalizer.json runs/demo/stage2_video_action.toml; do
  [ -e "$f" ] || { echo "two_robots: $f missing (run tests/metaworld/run_all.sh and zima demo first)" >&2; exit 1; }
done
cargo build --release -p zima-runtime --bin zima
ZIMA="$ROOT/target/release/zima"
step() { printf '\n=== %s (%s) ===\n' "$1" "$(date -u +%H:%M:%S)"; }

# A config of the demo's (runs/demo/<src>.toml) written to $OUT/<name>.toml with the given
# keys replaced: `section.key=value` (value as TOML), e.g. 'world_model.checkpoint="…"'.
derive() {
  python3 - "$ROOT/runs/demo/$1.toml" "$OUT/$2.toml" "${@:3}" <<'EOF'
import re, sys
src, dst, edits = sys.argv[1], sys.argv[2], sys.argv[3:]
want = {}
for e in edits:
    k, v = e.split("=", 1)
    sec, key = k.rsplit(".", 1)
    want[(sec, key)] = v
lines, sec, seen = open(src).read().splitlines(), None, set()
for i, line in enumerate(lines):
    m = re.match(r"^\[([^\[\]]+)\]\s*$", line)
    if m:
        sec = m.group(1)
        continue
    m = re.match(r"^([A-Za-z_]+)\s*=", line)
    if m and (sec, m.group(1)) in want:
        lines[i] = f"{m.group(1)} = {want[(sec, m.group(1))]}"
        seen.add((sec, m.group(1)))
missing = set(want) - seen
if missing:
    sys.exit(f"two_robots: {src} has no {sorted(missing)}")
open(dst, "w").write("\n".join(lines) + "\n")
EOF
}

# --- the Sawyer: stage II on both robots, then its own stage III and Fast head -------------
for s in stage2_mixed stage3_post_mixed stage3_fast_mixed; do
  step "sawyer: $s"
  "$ZIMA" train --quiet --config "configs/metaworld/$s.toml" | tail -n 1 > "$OUT/train_sawyer_$s.json"
done

# --- the Franka: stage II on its own data (the same stage I, steps and settings), then the ---
# --- demo's stage III and Fast head from each Slow -----------------------------------------
step "franka: stage II on its own data (configs/metaworld/stage2_franka_only.toml)"
"$ZIMA" train --quiet --config configs/metaworld/stage2_franka_only.toml | tail -n 1 > "$OUT/train_franka_stage2_own.json"
for v in own mixed; do
  case $v in
    own) slow2="$OUT/franka_stage2_own/slow.safetensors" ;;
    mixed) slow2="$ROOT/runs/metaworld/stage2_mixed/slow.safetensors" ;;
  esac
  derive stage3_post "franka_post_$v" "world_model.checkpoint=\"$slow2\"" "train.out=\"franka_post_$v\""
  derive stage3_fast "franka_fast_$v" "world_model.checkpoint=\"$OUT/franka_post_$v/slow.safetensors\"" \
    "train.out=\"franka_fast_$v\""
  derive policy_slow_fast "franka_policy_$v" "world_model.checkpoint=\"$OUT/franka_post_$v/slow.safetensors\"" \
    "action_head.checkpoint=\"$OUT/franka_fast_$v/fast.safetensors\""
  for s in post fast; do
    step "franka ($v stage II): $s"
    "$ZIMA" train --quiet --config "$OUT/franka_${s}_$v.toml" | tail -n 1 > "$OUT/train_franka_${s}_$v.json"
  done
  step "franka ($v stage II): zima eval"
  "$ZIMA" eval --config "$OUT/franka_policy_$v.toml" --episodes 10 | tail -n 1 > "$OUT/eval_franka_$v.json"
done

# --- the Sawyer's evaluation: both Slows' policies, the same episodes, a fresh server (its ----
# --- noise seeded anew) for each split ----------------------------------------------------------
mw() { (cd "$ROOT/tests/metaworld" && "$VENV/bin/python" -m zima_metaworld "$@"); }
for p in policy_slow_fast policy_slow_fast_mixed; do
  for split in ml10-train ml10-test; do
    step "sawyer: $p on $split"
    "$ZIMA" serve --config "configs/metaworld/$p.toml" --port "$PORT" > "$OUT/serve_${p}_$split.log" 2>&1 &
    pid=$!
    trap 'kill $pid 2>/dev/null || true' EXIT
    mw eval --port "$PORT" --tasks "$split" --episodes "$EPISODES" --max-steps 200 | tail -n 1 > "$OUT/eval_sawyer_${p}_$split.json"
    kill "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
    trap - EXIT
  done
done
python3 - "$OUT" <<'EOF'
import json, sys, os
out = sys.argv[1]
def last(f):
    return json.loads(open(os.path.join(out, f)).read().strip().splitlines()[-1])
for robot, runs in [("sawyer", [("own", "eval_sawyer_policy_slow_fast_ml10-train.json"), ("mixed", "eval_sawyer_policy_slow_fast_mixed_ml10-train.json")]),
                    ("franka", [("own", "eval_franka_own.json"), ("mixed", "eval_franka_mixed.json")])]:
    for v, f in runs:
        s = last(f)["seen"] if robot == "franka" else last(f)["splits"]["seen"]
        print(f"{robot:6} stage II {v:5}: seen {s['task_macro_success']:.2f} {[round(c, 2) for c in s['ci95']]} over {s['episodes']} episodes, mean goal distance {s['mean_goal_distance_m']:.3f} m")
EOF
