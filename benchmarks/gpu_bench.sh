#!/usr/bin/env bash
# Runs on the GPU machine after benchmarks/gpu_session.sh stage1/stage2 (lego_400 in /tmp/lego_400).
#   gpu_bench.sh tests      the kernel/render/march/visibility tests on cuda
#   gpu_bench.sh lego       gridnerf bench on lego_400: time-to-PSNR with and without skipping,
#                           accelerated vs dense rendering
#   gpu_bench.sh procedural the default built-in scene, for the CPU/GPU comparison
# Logs and bench.json/bench.png go to $OUT.
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
what=${1:-lego}
shift || true
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/card.txt"
case "$what" in
  tests)
    python3 -P -m pytest -q -x -k cuda -p no:cacheprovider tests/test_kernels.py tests/test_render.py \
      tests/test_march.py tests/test_occupancy.py tests/test_visibility.py tests/test_encoding.py \
      tests/test_joint_visibility.py tests/test_step_graph.py tests/test_fit_box.py tests/test_grid_adam.py "$@" 2>&1 | tee "$OUT/tests_cuda.log" | tail -12
    ;;
  lego)
    python3 -P -m gridnerf bench --data /tmp/lego_400 --config lego --device cuda --compare-dense \
      --budgets "${BUDGETS:-10,30,60,120}" --eval-views "${EVAL_VIEWS:-25}" --dense-views "${DENSE_VIEWS:-20}" \
      --out "$OUT/lego" "$@" 2>&1 | tee "$OUT/bench_lego.log" | tail -25
    ;;
  procedural)
    python3 -P -m gridnerf bench --scene spheres --device cuda --compare-dense --budgets 5,10,30 \
      --out "$OUT/spheres" "$@" 2>&1 | tee "$OUT/bench_spheres.log" | tail -12
    ;;
esac
