#!/usr/bin/env bash
# Seventh round: the Pallas epilogues (VGFMConfig.pallas_xla_gemm: XLA's GEMMs, bias + GELU + LayerNorm as one
# Pallas pass; 1.13x at 40 seeds in bench/step_floor.py on an H200, session 56) timed end to end by
# bench/train_throughput.py, the figures issue 2's targets are stated in: seed-steps/s at 1, 8 and 40 seeds, and
# the reference-style loop in the first (train-default) process. Every variant compiles with train.py's options
# (--train-defaults) in its own process; `train-default` is the baseline of the same call. One device call,
# nothing carried. VARIANTS picks a subset, SEEDS the seed counts, REF_STEPS the reference loop's steps (0: none),
# REPEATS and CHUNK the timed chunks, EXTRA more train_throughput.py flags (a quick local try: "--hidden 64
# --dataset-size 5000"). A variant killed at VARIANT_S seconds leaves the rows it had printed. pallas-epi-fused adds
# the fused critic pass (VGFMConfig.fused_critic_pass; its online critic keeps XLA's layers).
set -u
export PYTHONUNBUFFERED=1
J=$OUT/train_throughput7.jsonl
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
declare -A XA=([train-default]="" [pallas-epi]="--pallas-layers --pallas-xla-gemm"
               [pallas-epi-critic]="--pallas-layers --pallas-xla-gemm --pallas-critic-only"
               [pallas-epi-64]="--pallas-layers --pallas-xla-gemm --pallas-tiles 64 32 16"
               [pallas-epi-16]="--pallas-layers --pallas-xla-gemm --pallas-tiles 16 32 8"
               [pallas-epi-lt]="--pallas-layers --pallas-xla-gemm"
               [pallas-epi-critic-lt]="--pallas-layers --pallas-xla-gemm --pallas-critic-only"
               [pallas-epi-fused]="--pallas-layers --pallas-xla-gemm --fused-critic-pass"
               [bf16]="--compute-dtype bfloat16")
# XLA_FLAGS per variant. The -lt variants hand every GEMM to cuBLAS(Lt), whose epilogue then takes the actor's bias
# and GELU (no LayerNorm to fuse there); compiled offline for an H100 (bench/gpu_aot.py, 40 seeds) the critic-only
# one moves 11.92 GB per step, against 12.22 with the actor's Pallas epilogues on cuBLAS GEMMs.
LT="--xla_gpu_enable_cublaslt=true --xla_gpu_enable_triton_gemm=false"
declare -A XF=([pallas-epi-lt]="$LT" [pallas-epi-critic-lt]="$LT")
ref=${REF_STEPS:-2000}
base_flags=${XLA_FLAGS:-}
for v in ${VARIANTS:-train-default pallas-epi}; do
  echo "== $v: ${XA[$v]} ${XF[$v]:-}"
  flags=$(echo $base_flags ${XF[$v]:-})  # XLA reads a value not starting with -- (even " ") as a file name
  if [ -n "$flags" ]; then export XLA_FLAGS="$flags"; else unset XLA_FLAGS; fi
  BENCH_VARIANT=$v timeout ${VARIANT_S:-240} python bench/train_throughput.py --json $J --train-defaults ${XA[$v]} \
    --seeds ${SEEDS:-1 8 40} --repeats ${REPEATS:-3} --chunk ${CHUNK:-1000} --reference-steps $ref ${EXTRA:-} 2>&1 \
    | grep -v Warn | tail -6
  ref=0  # the reference loop runs once, in the first variant's process
done | tee $OUT/variants7.txt
[ -s $J ] && python bench/table.py $J
python - $J <<'EOF'
import json, os, sys
if not os.path.exists(sys.argv[1]):
    sys.exit('no rows')
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
comp = {(r['variant'], r['seeds']): r for r in rows if r['mode'] == 'compiled'}
print(f'{"variant":<18}{"seeds":>6}{"seed-steps/s":>14}{"vs train-default":>18}{"vs its 1 seed":>15}{"checksum rel":>14}')
for (v, s), r in comp.items():
    b, one = comp.get(('train-default', s)), comp.get((v, 1))
    ratio = f"{r['seed_steps_per_s'] / b['seed_steps_per_s']:.3f}x" if b else '-'
    rel = f"{r['actor_param_abs_sum'] / b['actor_param_abs_sum'] - 1:+.1e}" if b and 'actor_param_abs_sum' in r else '-'
    vs1 = f"{r['seed_steps_per_s'] / one['seed_steps_per_s']:.2f}x" if one else '-'
    print(f'{v:<18}{s:>6}{r["seed_steps_per_s"]:>14,.0f}{ratio:>18}{vs1:>15}{rel:>14}')
EOF
