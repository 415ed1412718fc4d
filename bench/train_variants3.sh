#!/usr/bin/env bash
# Third round: bf16 activations (halving elementwise memory traffic) and the rbg PRNG, against the baseline.
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput3.jsonl
B="python bench/train_throughput.py --json $J --reference-steps 0 --repeats 2 --chunk 500 --seeds 1 8 40"
BENCH_VARIANT=default $B 2>&1 | tail -4
BENCH_VARIANT=bf16-act $B --compute-dtype bfloat16 2>&1 | tail -4
BENCH_VARIANT=rbg $B --prng rbg 2>&1 | tail -4
BENCH_VARIANT=bf16-rbg-u4 $B --compute-dtype bfloat16 --prng rbg --unroll 4 2>&1 | tail -4
python bench/table.py $J
