#!/usr/bin/env bash
# Fourth round: the fused online-critic pass (VGFMConfig.fused_critic_pass), alone and with bf16 activations,
# against the baseline, in one call (device tool, nothing carried). VARIANTS picks a subset (default first,
# so every call holds its own baseline); SEEDS the seed counts.
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput4.jsonl
B="python bench/train_throughput.py --json $J --reference-steps ${REF_STEPS:-0} --repeats 2 --chunk 500 --seeds ${SEEDS:-1 8 40}"
declare -A FLAGS=([default]="" [fused]="--fused-critic-pass" [bf16-act]="--compute-dtype bfloat16"
                  [bf16-fused]="--compute-dtype bfloat16 --fused-critic-pass")
for v in ${VARIANTS:-default fused bf16-act bf16-fused}; do
  BENCH_VARIANT=$v $B ${FLAGS[$v]} 2>&1 | tail -4
done
python bench/table.py $J
