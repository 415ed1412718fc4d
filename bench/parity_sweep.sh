#!/usr/bin/env bash
# envs.parity for every task of the given OGBench datasets, one JSON per task under DIR (default
# docs/runs/sweep), then bench/parity_table.py prints the table. Settings are small enough for a CPU:
#   bash bench/parity_sweep.sh humanoidmaze-medium-navigate antsoccer-arena-navigate
# PARITY_ARGS overrides the measurement flags; DIR the output folder. A task whose JSON is already there is
# skipped (so an interrupted sweep resumes); FORCE=1 measures it again.
set -o pipefail
dir=${DIR:-docs/runs/sweep}; mkdir -p "$dir"
args=${PARITY_ARGS:---resets 100 --states 8 --horizon 5}
for dataset in "$@"; do
  for task in 1 2 3 4 5; do
    id=$dataset-singletask-task$task-v0
    if [ -f "$dir/$id.json" ] && [ -z "${FORCE:-}" ]; then echo "$id skipped ($dir/$id.json exists)"; continue; fi
    python -m envs.parity "$id" $args --json "$dir/$id.json" > "$dir/$id.log" 2>&1 \
      && echo "$id done" || echo "$id FAILED (rc $?, see $dir/$id.log)"
  done
done
