#!/usr/bin/env bash
# Sixth round: XLA fusion options that could cut the bytes the float32 step moves (it is bound by them: "What bounds
# the float32 target" in docs/benchmarks.md). Each variant runs bench/step_floor.py --parts step in its own process:
# XLA's byte count of the compiled step, its measured time in the scanned loop, the actor checksum, and the step's
# optimized HLO, summarised as bytes per source scope (bench/trace_summary.py --hlo). All but `default` compile
# with train.py's own options (CONCURRENT on a GPU); `train-default` is their baseline. One device call, nothing
# carried. VARIANTS picks a subset, SEEDS the seed counts; PROFILE_SEEDS=N also traces PROFILE_VARIANTS at N seeds
# and splits their device time by scope. EXTRA: more step_floor.py flags (a quick local try: "--hidden 64 --dataset-size 5000").
set -u
export PYTHONUNBUFFERED=1
J=$OUT/step_floor6.jsonl
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
declare -A XF=([default]="" [train-default]=""
               [cublaslt]="--xla_gpu_enable_cublaslt=true"
               [cublaslt-only]="--xla_gpu_enable_cublaslt=true --xla_gpu_enable_triton_gemm=false"
               [block-level]="--xla_gpu_experimental_enable_fusion_block_level_rewriter=true"
               [triton-only]="--xla_gpu_cublas_fallback=false"
               [autotune-0]="--xla_gpu_autotune_level=0")
# triton-only: the autotuner picks among Triton tilings only, so no GEMM goes to cuBLAS and XLA keeps the elementwise
# work it fused into the GEMMs. autotune-0: no autotuning, default Triton tilings: the program bench/gpu_aot.py
# compiles on a CPU machine (its bytes: docs/benchmarks.md, session 54). Option names are checked offline with
# bench/gpu_aot.py against the device's XLA (jax 0.11.2); it rejects, as the device did in session 53,
# xla_gpu_experimental_enable_triton_softmax_priority_fusion and xla_gpu_unsupported_enable_generic_triton_emitter_for_gemms.
# train-default also writes its autotuning results ($OUT/autotune_train-default.txt), which bench/gpu_aot.py
# --autotune-results loads to compile the device's own GEMM choices offline.
# Variants of the step itself (bench/step_floor.py flags, with train.py's options): the hidden layers as Pallas
# kernels (vgfm_mjx/agents/pallas_layers.py; rows per program, K step, warps). Every program reads its matrix's whole
# weight, so 64 rows per program read the weights half as often from L2 as 32 (docs/benchmarks.md, session 55); on
# an H200 every tiling was slower than train-default (session 56). pallas-epi: XLA's GEMMs, Pallas epilogues
# (1.13x at 40 seeds there); -critic: the actor's layers left to XLA (11.58 GB offline at 40 seeds against 11.92);
# -64, -16: 64 or 16 rows per program (11.89 and 11.97 GB offline).
declare -A XA=([pallas]="--pallas-layers" [pallas-16]="--pallas-layers --pallas-tiles 16 32 4"
               [pallas-64]="--pallas-layers --pallas-tiles 64 32 8" [pallas-w8]="--pallas-layers --pallas-tiles 32 32 8"
               [pallas-w4]="--pallas-layers --pallas-tiles 32 32 4" [pallas-epi]="--pallas-layers --pallas-xla-gemm"
               [pallas-epi-critic]="--pallas-layers --pallas-xla-gemm --pallas-critic-only"
               [pallas-epi-64]="--pallas-layers --pallas-xla-gemm --pallas-tiles 64 32 16"
               [pallas-epi-16]="--pallas-layers --pallas-xla-gemm --pallas-tiles 16 32 8")
XF[train-default]="--xla_gpu_dump_autotune_results_to=$OUT/autotune_train-default.txt"
for v in ${VARIANTS:-train-default pallas-epi pallas triton-only autotune-0}; do
  opt=--train-defaults; [ $v = default ] && opt=
  opt="$opt ${XA[$v]:-}"
  echo "== $v: XLA_FLAGS='${XF[$v]:-}' $opt"
  XLA_FLAGS="${XF[$v]:-}" BENCH_VARIANT=$v timeout ${VARIANT_S:-170} python bench/step_floor.py --parts step $opt \
    --seeds ${SEEDS:-8 40} --chunk 300 --copy-mib 1024 ${EXTRA:-} --json $J --hlo-dir /tmp/hlo6/$v 2>&1 | grep -v Warn | tail -3
  for f in /tmp/hlo6/$v/*.txt; do [ -f "$f" ] && echo "$f" && python bench/trace_summary.py --hlo $f 2>/dev/null | head -24; done
done | tee $OUT/variants6.txt
# PROFILE_SEEDS=N traces each of PROFILE_VARIANTS (default train-default; any variant above) at N seeds: device time
# per kernel and per scope (bench/trace_summary.py), e.g. PROFILE_VARIANTS="train-default pallas".
if [ -n "${PROFILE_SEEDS:-}" ]; then
  for v in ${PROFILE_VARIANTS:-train-default}; do
    XLA_FLAGS="${XF[$v]:-}" BENCH_VARIANT=$v python bench/train_throughput.py --json /tmp/profile6.jsonl --repeats 1 \
      --chunk 200 --seeds $PROFILE_SEEDS --reference-steps 0 --train-defaults ${XA[$v]:-} --profile /tmp/trace6_$v \
      2>&1 | grep -v Warn | tail -2
    python bench/trace_summary.py /tmp/trace6_$v --top 30 --hlo /tmp/trace6_$v/hlo.txt > $OUT/trace6_${v}_$PROFILE_SEEDS.txt
    gzip -c /tmp/trace6_$v/hlo.txt > $OUT/trace6_${v}_hlo.txt.gz  # the traced program's own names
    tail -12 $OUT/trace6_${v}_$PROFILE_SEEDS.txt
  done
fi
tar czf $OUT/hlo6.tgz -C /tmp hlo6 2>/dev/null
python - $J <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
base = {r['seeds']: r for r in rows if r['variant'] == 'train-default'}
print(f"{rows[0]['device'] if rows else ''}: copy {rows[0]['copy_bytes_per_s'] / 1e12:.2f} TB/s" if rows else 'no rows')
print(f'{"variant":<15}{"seeds":>6}{"GB":>8}{"ms":>8}{"seed-steps/s":>14}{"vs train-default":>18}{"checksum rel":>14}')
for r in rows:
    b = base.get(r['seeds'])
    ratio = f"{b['measured_s'] / r['measured_s']:.3f}x" if b else '-'
    rel = f"{r['actor_param_abs_sum'] / b['actor_param_abs_sum'] - 1:+.1e}" if b else '-'
    print(f"{r['variant']:<15}{r['seeds']:>6}{r['bytes'] / 1e9:>8.2f}{r['measured_s'] * 1e3:>8.3f}"
          f"{r['seeds'] / r['measured_s']:>14,.0f}{ratio:>18}{rel:>14}")
EOF
