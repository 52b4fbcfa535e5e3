#!/usr/bin/env bash
# Packs what the GPU machine needs into the ignored .gpu/ folder, in pieces that fit the 64 MiB a device
# call carries: warp (two parts, ../shared/tools/gpu/pack-warp.sh), the lego_400 data (lego_a: the json
# files and train/; lego_b and lego_c: the two halves of test/, all 200 views), fern (images_8), pylib (pure-Python
# packages the GPU machine lacks) and install-warp.sh. Run once, from the project root:
#   bash benchmarks/gpu_pack.sh [LEGO_DIR]      (default ../shared/data/lego_400)
# Then the calls of benchmarks/gpu_session.sh's header.
set -euo pipefail
root=$(git rev-parse --show-toplevel)
cd "$root"
lego=${1:-../shared/data/lego_400}
mkdir -p .gpu
grep -qxF '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
[ -f .gpu/warp.part2 ] || bash ../shared/tools/gpu/pack-warp.sh
cp ../shared/tools/gpu/install-warp.sh .gpu/
if [ -d "$lego" ] && [ ! -d .gpu/lego_c ]; then
  rm -rf .gpu/lego_a .gpu/lego_b .gpu/lego_c
  mkdir -p .gpu/lego_a .gpu/lego_b/test .gpu/lego_c/test
  cp "$lego"/transforms_*.json .gpu/lego_a/
  cp -r "$lego/train" .gpu/lego_a/
  n=$(ls "$lego/test" | wc -l)
  i=0
  for f in $(ls "$lego/test" | sort -V); do
    if [ $i -lt $((n / 2)) ]; then cp "$lego/test/$f" .gpu/lego_b/test/; else cp "$lego/test/$f" .gpu/lego_c/test/; fi
    i=$((i + 1))
  done
fi
fern=${FERN_DIR:-../shared/data/fern}
if [ -d "$fern/images_8" ] && [ ! -d .gpu/fern ]; then  # fern images_8 and its poses (6.5 MiB)
  mkdir -p .gpu/fern && cp -r "$fern/images_8" "$fern/poses_bounds.npy" .gpu/fern/
fi
if [ ! -d .gpu/pylib ]; then
  python3 -m pip install -q --no-deps --target .gpu/pylib tomli_w
fi
du -sh .gpu/* | sort -h
