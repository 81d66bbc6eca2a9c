#!/usr/bin/env bash
# Data-parallel throughput on one machine: the same stage config trained for the same steps
# (same global batch) as 1 process × 2 compute threads and as 2 MPI ranks × 1 thread each.
# Prints both runs' samples/s, the all-reduce overlap of the 2-rank run and one JSON line
# {"samples_per_s_1x2", "samples_per_s_2x1", "allreduce_overlap", ...}.
#
#   bash tests/mpi/data_parallel.sh [stage config] [steps]
#
# Default: the Meta-World no-world-model Fast head (needs runs/metaworld/data, written by
# `python -m zima_metaworld gen`, tests/metaworld/README) for 600 steps at its batch of 32.
# Needs a release build with the `mpi` feature (built here) and Open MPI's `mpirun`.
set -euo pipefail
cd "$(dirname "$0")/../.."
CONFIG="${1:-configs/metaworld/baseline_fast.toml}"
STEPS="${2:-600}"
cargo build --release --quiet -p zima-runtime --features mpi
ZIMA=target/release/zima
DIR="$(dirname "$CONFIG")"
TMP="$(mktemp -d)"
# the derived configs live beside the original (its relative data paths stay valid)
trap 'rm -rf "$TMP" "$DIR"/.dp_1x2.toml "$DIR"/.dp_2x1.toml' EXIT
derive() { # threads out
  sed -e "s|^threads = .*|threads = $1|" -e "s|^steps = .*|steps = $STEPS|" -e "/^max_minutes = /d" \
      -e "s|^checkpoint_every = .*|checkpoint_every = $STEPS|" -e "s|^out = .*|out = \"$2\"|" "$CONFIG"
}
derive 2 "$TMP/run_1x2" > "$DIR/.dp_1x2.toml"
derive 1 "$TMP/run_2x1" > "$DIR/.dp_2x1.toml"
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
one=$("$ZIMA" train --quiet --config "$DIR/.dp_1x2.toml" | tail -1)
two=$(mpirun -n 2 --oversubscribe --bind-to none "$ZIMA" train --quiet --config "$DIR/.dp_2x1.toml" 2>/dev/null | tail -1)
echo "1 process x 2 threads: $one"
echo "2 ranks x 1 thread:    $two"
python3 - "$one" "$two" "$(lscpu | sed -n 's/^Model name: *//p' | head -1)" <<'PY'
import json, sys
a, b = json.loads(sys.argv[1]), json.loads(sys.argv[2])
r = b["allreduce"]
print(json.dumps({
    "samples_per_s_1x2": round(a["samples_per_s"], 1),
    "samples_per_s_2x1": round(b["samples_per_s"], 1),
    "ratio_2x1_over_1x2": round(b["samples_per_s"] / a["samples_per_s"], 3),
    "allreduce_overlap": round(r["overlap"], 3),
    "allreduce_blocking_ms": round(r["blocking_ms"], 3),
    "allreduce_wait_ms": round(r["wait_ms"], 3),
    "floats_per_reduce": r["floats_per_reduce"],
    "steps": a["steps"],
    "cpu": sys.argv[3],
}))
PY
