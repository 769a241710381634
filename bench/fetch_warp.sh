#!/usr/bin/env bash
# warp-lang for the GPU machine, which lacks it. Its wheel (~150 MB) is over one device call's
# 64 MiB carry, so it travels in three parts over consecutive calls while the machine is warm
# (ignored paths left there survive between calls): .wp1 (with .whl), .wp2, .wp3. This packs
# the wheel's `warp` package (examples and tests left out) as tar.xz (~100 MB) and splits it.
# There, `source bench/warp_unpack.sh` joins the parts into /tmp/warpsite. Run from the root.
set -euo pipefail
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --implementation cp --platform manylinux_2_28_x86_64 -d "$tmp" warp-lang==1.20.1
(cd "$tmp" && unzip -q warp_lang-*.whl && tar --exclude=warp/examples --exclude=warp/tests \
  -cf - warp warp_lang-*.dist-info | xz -T0 -6 > warp.tar.xz)
rm -rf .wp1 .wp2 .wp3 && mkdir -p .wp1 .wp2 .wp3
split -b 30M -d -a 1 "$tmp/warp.tar.xz" "$tmp/part"
mv "$tmp/part0" .wp1/part; mv "$tmp/part1" .wp2/part; cat "$tmp"/part[2-9] > .wp3/part
rm -rf "$tmp"
du -sh .wp1 .wp2 .wp3
