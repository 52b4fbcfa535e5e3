#!/usr/bin/env bash
# One burst on the GPU machine after `gpu_session.sh stage1` and `stage2` (carry .gpu/lego_c with it):
# the lego bench (issues 2/3), the cuda tests, then a short joint-distilled lego run and the NeRV head
# benchmark (issue 7). Each part has its own time limit, so a cut-off call still returns what ran.
set -uo pipefail
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 NCCL_NVLS_ENABLE=0 PYTHONSAFEPATH=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
[ -d .gpu/lego_c ] && cp -r .gpu/lego_c/. /tmp/lego_400/
rm -f /tmp/lego_400/transforms_val.json  # the carried json has no val images
python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . 2>&1 | tail -2
BUDGETS=${BUDGETS:-10,30,60,120} EVAL_VIEWS=${EVAL_VIEWS:-10} DENSE_VIEWS=${DENSE_VIEWS:-8} \
  timeout "${BENCH_S:-400}" bash benchmarks/gpu_bench.sh lego
timeout "${TEST_S:-80}" python3 -P -m pytest -q -k cuda -p no:cacheprovider tests/test_kernels.py \
  tests/test_render.py tests/test_march.py tests/test_occupancy.py tests/test_visibility.py tests/test_encoding.py \
  tests/test_joint_visibility.py 2>&1 | tee "$OUT/tests_cuda.log" | tail -12
timeout "${NERV_S:-150}" sh -c "python3 -P -m gridnerf train --config lego --data /tmp/lego_400 --device cuda \
  --max-seconds 40 --set visibility.enabled=true --no-progress --out /tmp/run_vis > $OUT/train_vis.log 2>&1; \
  tail -3 $OUT/train_vis.log; python3 -P benchmarks/bench_visibility.py --run /tmp/run_vis --pairs 1000000 \
  --out $OUT/visibility.json 2>&1 | tail -8"
