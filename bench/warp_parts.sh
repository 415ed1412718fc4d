#!/usr/bin/env bash
# Re-cut the warp-lang wheel that ../shared/tools/split-warp.sh left in .warp1..N into three parts sized for
# the device tool's 64 MiB per call, so that the first part travels together with .whl: MuJoCo Warp then needs
# three back-to-back calls instead of four (carry [.whl, .warp1], then [.warp2], then [.warp3]; every call
# runs bench/gpu_manip_check.sh, which collects the parts in $HOME/warp and installs the wheel once all three
# are there). Run from the repository root after split-warp.sh and gpu-wheels.sh.
set -euo pipefail
limit=$((64 * 1024 * 1024))
tree=$(git ls-files -z | du -cb --files0-from=- | tail -1 | cut -f1)
room=$((limit - tree - 2 * 1000 * 1000))  # what one call can carry besides the tree (2 MB spare for untracked files)
whl=$(du -sb .whl | cut -f1)
name=$(cat .warp1/NAME)
sha=$(cat .warp*/SHA256)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cat $(ls .warp*/part.* | sort -t/ -k2) > "$tmp/$name"
(cd "$tmp" && echo "$sha  $name" | sha256sum -c --quiet)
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
