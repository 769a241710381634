#!/usr/bin/env bash
# Download, on the CPU machine, the wheels the GPU machine lacks (the shared list plus tyro and
# its needs) into the project root's .whl, to be named in the device call's carry (it cds to the
# root first, so it runs from anywhere).
# (imageio-ffmpeg, needed only for --video, is left out: its wheel alone is ~30 MB of the 64 MiB carry.)
set -euo pipefail
cd "$(dirname "$0")/../.."
# playground (8 MB, pure Python: the dmc/ tasks) and lxml (5 MB, the one compiled wheel), which
# its swimmer imports; the rest of what it imports (etils, absl, tqdm, ml_collections, warp) is
# already there, and mediapy (only for its videos) is left out.
bash ../shared/device/wheels.sh tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0 shtab==1.14.2 \
  playground==0.2.0 lxml==6.2.1
