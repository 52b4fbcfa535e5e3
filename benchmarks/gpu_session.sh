#!/usr/bin/env bash
# One GPU session in three device calls (the carry limit is 64 MiB a call; see BENCHMARKS.md).
#   call 1: carry .gpu/warp.part1 .gpu/lego_a          -> bash benchmarks/gpu_session.sh stage1
#   call 2: carry .gpu/warp.part2 .gpu/install-warp.sh .gpu/lego_b -> bash benchmarks/gpu_session.sh stage2
#   call 3: carry .gpu/lego_c                          -> bash benchmarks/gpu_session.sh run [ARGS...]
# .gpu/lego_a holds lego_400's json files and train/, lego_b and lego_c the two halves of test/.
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
    cp -r .gpu/lego_b/. /tmp/lego_400/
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
