#!/usr/bin/env bash
# A CUDA-only warp-lang in two parts, so that MuJoCo Warp reaches the device machine in two back-to-back calls
# instead of three: carry [.whl, .warpslim1], then [.warpslim2, .dmc]. The wheel that split-warp.sh left in
# .warp1..3 is unpacked without warp-clang.so (LLVM, used only to compile kernels for the CPU device; Warp loads
# it only if present, context.py) and without its examples and tests, and packed with xz -9 (149 MB wheel ->
# about 79 MB; -6 gave 83 MB, which stopped fitting once the tracked tree passed 4 MB). The first part is cut
# to fit beside .whl, the second beside .dmc. bench/gpu_manip_check.sh collects the parts in $HOME/warpslim and
# unpacks them into /tmp/site once both are there (SHA256 checked).
# Run from the repository root after split-warp.sh, warp_parts.sh, gpu-wheels.sh and dm_control_slim.sh.
set -euo pipefail
. bench/carry_lib.sh  # room, name, sha, and the wheel in $tmp/$name
mkdir "$tmp/x" && (cd "$tmp/x" && unzip -q "../$name")
tar cf - -C "$tmp/x" --exclude=warp/bin/warp-clang.so --exclude=warp/examples --exclude=warp/tests . \
  | xz -T2 -9 > "$tmp/warp_slim.tar.xz"
size=$(stat -c %s "$tmp/warp_slim.tar.xz")
first=$((room - $(du -sb .whl | cut -f1))); second=$((size - first))
[ $second -le $((room - $(du -sb .dmc | cut -f1))) ] \
  || { echo "$size bytes do not fit in two calls beside .whl and .dmc" >&2; exit 1; }
rm -rf .warpslim1 .warpslim2 && mkdir .warpslim1 .warpslim2
dd if="$tmp/warp_slim.tar.xz" of=.warpslim1/part.00 bs=1M iflag=count_bytes count=$first status=none
dd if="$tmp/warp_slim.tar.xz" of=.warpslim2/part.01 bs=1M iflag=skip_bytes skip=$first status=none
sha256sum "$tmp/warp_slim.tar.xz" | cut -d' ' -f1 > .warpslim2/SHA256
cat .warpslim1/part.00 .warpslim2/part.01 | sha256sum | grep -q "^$(cat .warpslim2/SHA256) " || { echo "parts differ" >&2; exit 1; }
du -sb .whl .warpslim1 .warpslim2 .dmc
