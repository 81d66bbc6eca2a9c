#!/usr/bin/env bash
# The whole Meta-World pipeline in one command (see the README's "Meta-World" section):
#   harness venv → expert demonstrations of the training tasks (MCAP, cached) and expert videos
#   of the held-out tasks (frames + instruction, no states or actions) → normaliser → stages I,
#   II, III (Slow), Fast, DMD of the Fast head, and the no-world-model baseline (the Fast DiT
#   without guidance, trained for the wall time of stages I–III + Fast) → closed-loop evaluation
#   of the expert, a random policy and the served policies (Slow only, Slow + Fast 8 steps,
#   distilled 2 steps, baseline) on the training tasks (`seen`) and the held-out ML10 test
#   tasks (`video_only`). Results: runs/metaworld/results/<policy>.json (one JSON object each,
#   the harness's last line), runs/metaworld/results/summary.md (the table of docs/results.md)
#   and runs/metaworld/results/summary.json (per variant and split: task_macro_success,
#   episodes, ci95, mean_goal_distance_m; train_minutes).
#
# Knobs (environment): VENV (default /work/venv-mw, made if missing), TRAIN_TASKS (ml10-train),
# HELDOUT (ml10-test), DEMOS (10 per task), EPISODES (evaluation episodes per task, 10),
# MAX_STEPS (200), PORT (8765), SKIP_TRAIN=1 (evaluate existing checkpoints), SKIP_BASELINES=1 (keep
# the expert/random results already in results/), ONLY_BASELINES=1
# (expert + random only: no zima build or training needed), RANKS (1; N > 1 trains the guided
# Fast head and the baseline as N MPI ranks × 1 thread each: a build with the `mpi` feature and
# Open MPI's `mpirun`, docs/training.md "Data-parallel training over MPI"), FAST_MINUTES (the
# guided head's budget; default its config's 8.5), EVAL_ARGS (how the served chunks are run:
# default "--replan 4 --ensemble 0.1", a chunk requested every 4 control steps and the chunks
# covering a step averaged, ACT's temporal ensembling; "--replan 16" runs each chunk open-loop
# for 16 steps).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT="$PWD"
VENV="${VENV:-/work/venv-mw}"
TRAIN_TASKS="${TRAIN_TASKS:-ml10-train}"
HELDOUT="${HELDOUT:-ml10-test}"
DEMOS="${DEMOS:-10}"
EPISODES="${EPISODES:-10}"
MAX_STEPS="${MAX_STEPS:-200}"
PORT="${PORT:-8765}"
RANKS="${RANKS:-1}"
FAST_MINUTES="${FAST_MINUTES:-}"
EVAL_ARGS="${EVAL_ARGS:---replan 4 --ensemble 0.1}"
RUN="$ROOT/runs/metaworld"
RES="$RUN/results"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p "$RES"
t_start=$(date +%s)
step() { printf '\n=== %s (%s) ===\n' "$1" "$(date -u +%H:%M:%S)"; }
timed() { local t0; t0=$(date +%s); "$@"; echo "  ($(( $(date +%s) - t0 )) s)" >&2; }

step "harness venv ($VENV)"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import metaworld, openpi_client, mcap_ros2" 2>/dev/null; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r tests/metaworld/requirements.txt
fi
PY="$VENV/bin/python"
mw() { (cd "$ROOT/tests/metaworld" && "$PY" -m zima_metaworld "$@"); }

if [ "${SKIP_BASELINES:-0}" != 1 ]; then
step "baselines: scripted expert and random policy"
mw expert --tasks "$TRAIN_TASKS" --heldout "$HELDOUT" --heldout-split video_only --episodes "$EPISODES" --max-steps "$MAX_STEPS" | tail -n 1 > "$RES/expert.json"
mw random --tasks "$TRAIN_TASKS" --heldout "$HELDOUT" --heldout-split video_only --episodes "$EPISODES" --max-steps "$MAX_STEPS" --seed 0 | tail -n 1 > "$RES/random.json"
fi
if [ "${ONLY_BASELINES:-0}" = 1 ]; then
  echo "baselines written to $RES"; exit 0
fi

step "build zima"
if [ "$RANKS" -gt 1 ]; then
  cargo build --release -p zima-runtime --bin zima --features mpi
else
  cargo build --release -p zima-runtime --bin zima
fi
ZIMA="$ROOT/target/release/zima"
export OMPI_ALLOW_RUN_AS_ROOT="${OMPI_ALLOW_RUN_AS_ROOT:-1}" OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="${OMPI_ALLOW_RUN_AS_ROOT_CONFIRM:-1}"
# `zima train` of configs/metaworld/<stage>.toml; with RANKS > 1 the Fast heads (stage3_fast,
# baseline_fast) train as RANKS ranks of one thread each, from a copy of the config beside it
train() {
  local s=$1; shift
  local cfg="configs/metaworld/$s.toml"
  if [ "$RANKS" -gt 1 ] && { [ "$s" = stage3_fast ] || [ "$s" = baseline_fast ]; }; then
    local ranked="configs/metaworld/.ranks_$s.toml"
    sed -e 's|^threads = .*|threads = 1|' "$cfg" > "$ranked"
    mpirun -n "$RANKS" --oversubscribe --bind-to none "$ZIMA" train --quiet --config "$ranked" "$@"
    rm -f "$ranked"
  else
    "$ZIMA" train --quiet --config "$cfg" "$@"
  fi
}

step "expert demonstrations ($TRAIN_TASKS x $DEMOS, cached)"
timed mw gen --tasks "$TRAIN_TASKS" --episodes "$DEMOS" --out "$RUN/data" | tail -n 1 > "$RES/gen.json"
# The stage configs train on every MCAP in runs/metaworld/data: a held-out task there would leak.
leak=$(cd tests/metaworld && "$PY" -c 'import sys, os
from zima_metaworld.tasks import resolve
print(" ".join(t for t in resolve(sys.argv[1]) if os.path.exists(os.path.join(sys.argv[2], t + ".mcap"))))' "$HELDOUT" "$RUN/data")
if [ -n "$leak" ]; then
  echo "run_all: held-out task(s) in $RUN/data (the configs train on every file there): $leak" >&2; exit 1
fi
step "expert videos of the held-out tasks ($HELDOUT x $DEMOS, no states or actions, cached)"
timed mw gen --video-only --tasks "$HELDOUT" --episodes "$DEMOS" --out "$RUN/data_video" | tail -n 1 > "$RES/gen_video.json"

if [ "${SKIP_TRAIN:-0}" != 1 ]; then
  # Each stage resumes from its run folder (a crashed run goes on where it stopped); folders
  # trained on another task list or demo count are cleared first.
  key="tasks=$TRAIN_TASKS demos=$DEMOS video=$HELDOUT"
  if [ -f "$RUN/trained_on.txt" ] && [ "$(cat "$RUN/trained_on.txt")" != "$key" ]; then
    echo "stage folders were trained on '$(cat "$RUN/trained_on.txt")', not '$key': starting the stages afresh"
    rm -rf "$RUN"/stage1_video "$RUN"/stage2_video_action "$RUN"/stage3_post "$RUN"/stage3_fast "$RUN"/dmd_fast "$RUN"/baseline_fast
  fi
  echo "$key" > "$RUN/trained_on.txt"
  step "normaliser"
  "$ZIMA" stats --config configs/metaworld/serve_random.toml --horizon 33 --out "$RUN/normalizer.json" "$RUN"/data/*.mcap
  for s in stage1_video stage2_video_action stage3_post stage3_fast dmd_fast; do
    step "train $s"
    if [ "$s" = stage3_fast ] && [ -n "$FAST_MINUTES" ]; then
      timed train "$s" --max-minutes "$FAST_MINUTES" | tail -n 1 > "$RES/train_$s.json"
    else
      timed train "$s" | tail -n 1 > "$RES/train_$s.json"
    fi
  done
  # the baseline gets the wall time the world model's stages I-III and its Fast head took
  budget=$("$PY" -c 'import json, sys
print(sum(json.loads(open(f).read().strip().splitlines()[-1])["train_seconds"] for f in sys.argv[1:]) / 60.0)' \
    "$RES"/train_stage1_video.json "$RES"/train_stage2_video_action.json "$RES"/train_stage3_post.json "$RES"/train_stage3_fast.json)
  step "train baseline_fast (no world model, $budget min)"
  timed train baseline_fast --max-minutes "$budget" | tail -n 1 > "$RES/train_baseline_fast.json"
fi

for p in policy_slow_only policy_slow_fast policy_distilled policy_baseline; do
  step "evaluate $p through zima serve"
  "$ZIMA" serve --config "configs/metaworld/$p.toml" --port "$PORT" > "$RES/serve_$p.log" 2>&1 &
  pid=$!
  trap 'kill $pid 2>/dev/null || true' EXIT
  # shellcheck disable=SC2086 # EVAL_ARGS is a list of flags
  mw eval --port "$PORT" --tasks "$TRAIN_TASKS" --heldout "$HELDOUT" --heldout-split video_only --episodes "$EPISODES" --max-steps "$MAX_STEPS" $EVAL_ARGS | tail -n 1 > "$RES/$p.json"
  kill "$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
  trap - EXIT
done

step "summary"
"$PY" tests/metaworld/summarize.py "$RES" --json "$RES/summary.json" > "$RES/summary.md"
cat "$RES/summary.md"
echo "total $(( $(date +%s) - t_start )) s"
