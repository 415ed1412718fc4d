#!/usr/bin/env bash
# One device call: the training benchmark's baseline and candidate variants, a trace, and one table last.
#   OUT=/some/dir bash bench/train_variants.sh
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput.jsonl
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
B="python bench/train_throughput.py --json $J"
BENCH_VARIANT=default $B --seeds 1 8 40 --reference-steps 2000 2>&1 | grep -v Warn | tee $OUT/default.log
BENCH_VARIANT=unroll4 $B --seeds 1 8 40 --reference-steps 0 --repeats 2 --unroll 4 2>&1 | grep -v Warn | tail -6
XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL \
  BENCH_VARIANT=cmdbuf-while $B --seeds 1 8 40 --reference-steps 0 --repeats 2 2>&1 | grep -v Warn | tail -6
python bench/train_throughput.py --seeds 8 --chunk 200 --repeats 1 --reference-steps 0 --profile /tmp/prof8 > /dev/null 2>&1
python bench/trace_summary.py /tmp/prof8 --top 30 > $OUT/trace8.txt 2>&1; head -12 $OUT/trace8.txt
python bench/table.py $J
