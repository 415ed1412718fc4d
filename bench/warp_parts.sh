#!/usr/bin/env bash
# Re-cut the warp-lang wheel that ../shared/tools/split-warp.sh left in .warp1..N into three parts sized for
# the device tool's 64 MiB per call, so that the first part travels together with .whl: MuJoCo Warp then needs
# three back-to-back calls instead of four (carry [.whl, .warp1], then [.warp2], then [.warp3]; every call
# runs bench/gpu_manip_check.sh, which collects the parts in $HOME/warp and installs the wheel once all three
# are there). Run from the repository root after split-warp.sh and gpu-wheels.sh.
set -euo pipefail
. bench/carry_lib.sh  # room, name, sha, and the wheel in $tmp/$name
whl=$(du -sb .whl | cut -f1)
size=$(stat -c %s "$tmp/$name")
first=$((room - whl)); second=$room; third=$((size - first - second))
[ $first -gt 0 ] && [ $third -gt 0 ] && [ $third -le $room ] \
  || { echo "cannot cut $size bytes into three parts with $whl bytes of .whl beside the first" >&2; exit 1; }
for k in $(seq 1 9); do rm -rf ".warp$k"; done
mkdir .warp1 .warp2 .warp3
piece() { dd if="$tmp/$name" of="$3" bs=1M iflag=skip_bytes,count_bytes skip=$1 count=$2 status=none; }
piece 0 $first .warp1/part.00
piece $first $second .warp2/part.01
piece $((first + second)) $third .warp3/part.02
for k in 1 2 3; do echo "$name" > .warp$k/NAME; done
echo "$sha" > .warp3/SHA256
cat .warp1/part.00 .warp2/part.01 .warp3/part.02 | sha256sum | grep -q "^$sha " || { echo "re-cut parts differ" >&2; exit 1; }
du -sb .whl .warp1 .warp2 .warp3
