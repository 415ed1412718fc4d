#!/usr/bin/env bash
# Second round: matmul precision and GEMM backend (after the trace showed GEMMs at ~70 TFLOP/s, Adam memory-bound).
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput2.jsonl
B="python bench/train_throughput.py --json $J --reference-steps 0 --repeats 2 --chunk 500"
BENCH_VARIANT=default $B --seeds 1 8 40 2>&1 | tail -5
BENCH_VARIANT=tf32 $B --seeds 1 8 40 --matmul-precision tensorfloat32 2>&1 | tail -5
XLA_FLAGS=--xla_gpu_enable_triton_gemm=false BENCH_VARIANT=cublas $B --seeds 1 8 40 2>&1 | tail -5
XLA_FLAGS=--xla_gpu_enable_triton_gemm=false BENCH_VARIANT=tf32-cublas $B --seeds 1 8 40 --matmul-precision tensorfloat32 2>&1 | tail -5
BENCH_VARIANT=bf16 $B --seeds 8 40 --matmul-precision bfloat16 2>&1 | tail -4
BENCH_VARIANT=tf32-ref python bench/train_throughput.py --json $J --seeds 8 --repeats 1 --chunk 200 --reference-steps 2000 --matmul-precision tensorfloat32 2>&1 | tail -3
python bench/table.py $J
