#!/usr/bin/env bash
# Fifth round: XLA's command-buffer scheduling. By default (LHS) XLA makes every command of a CUDA graph depend
# on the one before, so independent kernels of the update (the TD target's actor chain, the critic's forward,
# the actor loss's forward) run one after another; CONCURRENT lets the graph follow the buffer dependencies.
# One device call, nothing carried; default first, so every call holds its own baseline. VARIANTS picks a
# subset, SEEDS the seed counts, REF_STEPS the reference loop's steps (0: none). PROFILE_SEEDS=N also traces the
# default and CONCURRENT steps at N seeds; $OUT/trace_<variant>_<N>.txt lists the top kernels (busy > span: overlap).
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput5.jsonl
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
B="python bench/train_throughput.py --json $J --repeats 2 --chunk 500 --seeds ${SEEDS:-1 8 40}"
CB=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION
declare -A XF=([default]="" [concurrent]="--xla_gpu_command_buffer_scheduling_mode=CONCURRENT"
               [concurrent-while]="--xla_gpu_command_buffer_scheduling_mode=CONCURRENT --xla_gpu_enable_command_buffer=$CB,WHILE,CONDITIONAL"
               [concurrent-unroll]="--xla_gpu_command_buffer_scheduling_mode=CONCURRENT --xla_gpu_enable_command_buffer=$CB,WHILE,CONDITIONAL --xla_gpu_command_buffer_unroll_loops=true"
               [bf16-act]="" [bf16-concurrent]="--xla_gpu_command_buffer_scheduling_mode=CONCURRENT")
# train-default: the chunk compiled with train.py's own options (CONCURRENT through jax.jit's compiler_options on a
# GPU, not XLA_FLAGS); it should time and sum as `concurrent` does.
XF[train-default]=""; XF[bf16-train-default]=""
declare -A FLAGS=([bf16-act]="--compute-dtype bfloat16" [bf16-concurrent]="--compute-dtype bfloat16"
                  [train-default]="--train-defaults" [bf16-train-default]="--compute-dtype bfloat16 --train-defaults")
ref=${REF_STEPS:-3000}
for v in ${VARIANTS:-default concurrent concurrent-while bf16-act bf16-concurrent concurrent-unroll}; do
  XLA_FLAGS="${XF[$v]}" BENCH_VARIANT=$v $B --reference-steps $ref ${FLAGS[$v]:-} 2>&1 | grep -v Warn | tail -6
  ref=0  # the reference loop runs once, in the first (default) variant's process
done
for v in ${PROFILE_SEEDS:+default concurrent}; do
  XLA_FLAGS="${XF[$v]}" BENCH_VARIANT=$v python bench/train_throughput.py --json /tmp/profile_$v.jsonl --repeats 1 --chunk 200 \
    --seeds $PROFILE_SEEDS --reference-steps 0 --profile /tmp/trace_$v 2>&1 | grep -v Warn | tail -2
  python bench/trace_summary.py /tmp/trace_$v --top 30 > $OUT/trace_${v}_$PROFILE_SEEDS.txt && head -4 $OUT/trace_${v}_$PROFILE_SEEDS.txt
done
python bench/table.py $J
