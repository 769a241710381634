# Sourced on the device machine once .wp1, .wp2 and .wp3 have arrived (bench/fetch_warp.sh):
# unpacks warp-lang into /tmp/warpsite (kept while the machine stays warm) and puts it on the path.
if [ ! -d /tmp/warpsite/warp ]; then
  mkdir -p /tmp/warpsite && cat .wp1/part .wp2/part .wp3/part | xz -d -T0 | tar -x -C /tmp/warpsite || return 1
fi
export PYTHONPATH=/tmp/warpsite:$PYTHONPATH
python3 -c "import warp; print('warp', warp.__version__)"
