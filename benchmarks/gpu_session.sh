#!/usr/bin/env bash
# One GPU session in three device calls (the carry limit is 64 MiB a call; see BENCHMARKS.md).
#   call 1: carry .gpu/warp.part1 .gpu/lego_a          -> bash benchmarks/gpu_session.sh stage1
#   call 2: carry .gpu/warp.part2 .gpu/install-warp.sh .gpu/lego_t|.gpu/lego_b .gpu/pylib
#                                                      -> bash benchmarks/gpu_session.sh stage2
# The first 25 test views: lego_t in call 2. The whole 200-view test set: lego_b and lego_c in call 2
# (63.3 MiB with the working tree, under the 64 MiB a call carries), or lego_c with the next call
# (gpu_final.sh copies it too).
#   call 3: bash benchmarks/gpu_session.sh run [ARGS...]  (or benchmarks/gpu_final.sh)
# .gpu/lego_a holds lego_400's json files and train/; lego_t the first 25 test views with a
# transforms_test.json trimmed to them (the bench evaluates the first 10); lego_b and lego_c, when
# carried, the two halves of the whole test/ (with lego_a's full transforms_test.json); pylib the pure-Python
# dependencies the GPU machine lacks (tomli_w: `gridnerf train` writes config.toml with it).
set -euo pipefail
stage=${1:?stage1 | stage2 | run}
shift || true
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 NCCL_NVLS_ENABLE=0 PYTHONSAFEPATH=1
case "$stage" in
  stage1)
    mkdir -p /tmp/gpu /tmp/lego_400
    cp .gpu/warp.part1 /tmp/gpu/
    cp -r .gpu/lego_a/. /tmp/lego_400/
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
    ;;
  stage2)
    bash .gpu/install-warp.sh
    if [ -d .gpu/pylib ]; then cp -r .gpu/pylib/. /tmp/site/; fi
    for part in lego_b lego_c lego_t; do if [ -d .gpu/$part ]; then cp -r .gpu/$part/. /tmp/lego_400/; fi; done
    rm -f /tmp/lego_400/transforms_val.json  # the carried json has no val images
    python3 -m pip install -q --no-deps --no-build-isolation --no-index --target /tmp/site . 2>&1 | tail -2
    python3 -c "import warp as wp; wp.init(); print(wp.get_devices())"
    ;;
  run)
    [ -d .gpu/lego_c ] && cp -r .gpu/lego_c/. /tmp/lego_400/
    # Reinstall: the working tree may have changed since stage2.
    python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . 2>&1 | tail -2
    ls /tmp/lego_400/test | wc -l
    bash benchmarks/gpu_bench.sh "$@"
    ;;
esac
