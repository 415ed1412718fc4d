#!/usr/bin/env bash
# OGBench's manipulation envs import dm_control.mjcf; the device image has no dm_control, and its wheel (56 MB)
# does not fit beside a .warpN part in one call's 64 MiB. This packs what `from dm_control import mjcf` needs
# (dm_control without its suite, locomotion, manipulation and blender assets, plus lxml, dm-tree and dm-env, for
# CPython 3.12 on x86-64 Linux) into .dmc/dm_control_slim.tgz (about 10 MB, git-ignored). gpu_manip_check.sh
# unpacks it into /tmp/site. Carry .dmc with .warp3 (or any call with room).
set -euo pipefail
top=$(git rev-parse --show-toplevel)
cd "$top"
grep -qx '/.dmc/' .git/info/exclude 2>/dev/null || echo '/.dmc/' >> .git/info/exclude
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$tmp/whl" "dm-control==${DM_CONTROL_VERSION:-1.0.53}" lxml dm-tree dm-env
mkdir -p "$tmp/site"
for w in "$tmp"/whl/*.whl; do python3 -m zipfile -e "$w" "$tmp/site"; done
rm -rf "$tmp"/site/dm_control/{suite,locomotion,manipulation,blender}
mkdir -p .dmc
tar czf .dmc/dm_control_slim.tgz -C "$tmp/site" .
rm -rf "$tmp"
du -sh .dmc/dm_control_slim.tgz
