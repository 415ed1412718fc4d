#!/usr/bin/env bash
# Fourth round: the fused online-critic pass (VGFMConfig.fused_critic_pass), alone and with bf16 activations,
# against the baseline, in one call (device tool, nothing carried).
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput4.jsonl
B="python bench/train_throughput.py --json $J --reference-steps ${REF_STEPS:-0} --repeats 2 --chunk 500 --seeds ${SEEDS:-1 8 40}"
BENCH_VARIANT=default $B 2>&1 | tail -4
BENCH_VARIANT=fused $B --fused-critic-pass 2>&1 | tail -4
BENCH_VARIANT=bf16-act $B --compute-dtype bfloat16 2>&1 | tail -4
BENCH_VARIANT=bf16-fused $B --compute-dtype bfloat16 --fused-critic-pass 2>&1 | tail -4
python bench/table.py $J
