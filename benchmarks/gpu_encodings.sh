#!/usr/bin/env bash
# The encodings on lego_400, on the GPU machine, after `gpu_session.sh stage1` and `stage2` (warp in
# /tmp/site, lego_400 in /tmp/lego_400; carry .gpu/lego_c with this call for the whole 200-view test set).
# PARTS (default "tests dense multires"):
#   tests     the cuda kernel tests but the fused MLP's, the hash grid's and the distortion's included (a fresh
#             machine compiles every kernel: 320 tests ran in ~250 s on an H100 on 2026-12-25); pytest -v, so
#             a log cut by the limit still names each test's outcome; TEST_FILES replaces the list of files
#   mlptests  the fused tile MLP's cuda tests (test_mlp.py, 27 of them): on 2026-12-25 (H100) the first did not
#             finish in ~200 s, twice (likely the cuBLASDx LTO compile of each tile_matmul shape: ~12 s a
#             GEMM cold in Warp's issues 507 and 809; a hang is not ruled out); give it a call of its own,
#             PART_S=500
#   dense     gridnerf bench, preset lego_dense (dense 256^3 x 16 grid)
#   tune      benchmarks/sweep.py on lego (the hash grid): TUNE_VARIANTS (NAME:K=V;K=V ...), a step profile of the
#             first (TUNE_PROFILE steps, default 20), SWEEP budgets TUNE_BUDGETS (default 10,20,60) on
#             TUNE_VIEWS test views (default 25); the winner's overrides go to /tmp/best_multires.txt
#   quality   gridnerf bench, preset lego_quality (the hash grid's 180 s schedule): give it BUDGETS=10,20,60,180
#   multires  gridnerf bench, preset lego (hash grid; lego_multires before 2026-12-25), MULTIRES_SETS adds --set overrides
#             (MULTIRES_SETS=best: the tune part's winner); BENCH_ARGS adds arguments to the dense, multires and
#             quality benches (e.g. "--render-dense --dense-views 8": the dense reference render beside)
#   hashgrid  the hash grid's forward and backward, with and without a padded sample buffer, and the backward
#             with 1-16 consecutive points a thread (hashgrid_bench.py --runs), on spread and packed samples
#   mlp       the fused tile MLP against cuBLAS (benchmarks/mlp_bench.py); on 2026-12-25 (H200) it printed
#             nothing in 200 s (its tile kernels' first compile?): give it PART_S=400 alone
#   fern      gridnerf bench on fern images_8 (carry .gpu/fern): configs/llff_gpu.toml, FERN_BUDGETS (default 120 s),
#             PSNR on the 3 held-out views, then those views rendered accelerated and by the dense reference
#             (--render-dense: no second run without skipping)
#   fernsweep benchmarks/sweep.py on fern images_8: configs/llff_gpu.toml and FERN_VARIANTS on it
#   methods   gridnerf bench --methods (issue 22) on lego_400: METHODS (default nerf,grid-dense,grid,grid-multires),
#             METHOD_BUDGETS (default 10,30,60), METHOD_VIEWS test views (default 25), one run each, into
#             $OUT/METHOD_OUT (default methods); `gridnerf bench --merge` joins several such folders
#   peerbuild torch-ngp's CUDA extensions built (minutes; carry .gpu/peer, made by ../shared/tools/peer/make-bundle.sh):
#             $OUT/peer_ext_sm90.tar.gz comes back, for .gpu/peer/prebuilt/ (then later machines skip the build)
#   peer      torch-ngp beside it at BUDGETS (needs .gpu/peer carried: ../shared/tools/peer/README.md)
# BUDGETS (default 10,20,60), REPEATS (default 3), EVAL_VIEWS (default 0 = all 200), RENDER_VIEWS (default 0 = all).
# Each part has its own time limit (PART_S, default 280 s) so a cut call still returns what ran.
set -uo pipefail
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 NCCL_NVLS_ENABLE=0 PYTHONSAFEPATH=1
OUT=${OUT:-/tmp/out}
PARTS=${PARTS:-tests dense multires}
BUDGETS=${BUDGETS:-10,20,60}
EVAL_VIEWS=${EVAL_VIEWS:-0}
RENDER_VIEWS=${RENDER_VIEWS:-0}
PART_S=${PART_S:-280}
mkdir -p "$OUT"
if [ -d .gpu/lego_c ]; then cp -r .gpu/lego_c/. /tmp/lego_400/; fi
rm -f /tmp/lego_400/transforms_val.json  # the carried json has no val images
python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . 2>&1 | tail -2
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/card.txt"
# a source snapshot (git archive) has no .git: its commit.txt names the commit (or the caller sets
# GRIDNERF_COMMIT, as gpu_issue19.sh does from .gpu/commit.txt), and bench.json reads it
GRIDNERF_COMMIT=${GRIDNERF_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || cat commit.txt 2>/dev/null || echo unknown)}
export GRIDNERF_COMMIT
echo "commit $GRIDNERF_COMMIT" | tee -a "$OUT/card.txt"
for part in $PARTS; do
  case "$part" in
    tests)
      files=${TEST_FILES:-tests/test_kernels.py tests/test_render.py tests/test_march.py tests/test_occupancy.py
        tests/test_visibility.py tests/test_encoding.py tests/test_hashgrid.py tests/test_hashgrid_half.py
        tests/test_distortion.py tests/test_occupancy_rule.py tests/test_step_graph.py tests/test_grid_adam.py
        tests/test_fit_box.py}
      # shellcheck disable=SC2086  # the file list splits on whitespace
      timeout "$PART_S" python3 -P -m pytest -v -rf -k cuda -p no:cacheprovider $files 2>&1 | tee "$OUT/tests_cuda.log" | grep -E "FAILED|ERROR|passed|failed" | tail -8
      ;;
    mlptests)
      timeout "$PART_S" python3 -P -m pytest -v -rf -k cuda -p no:cacheprovider tests/test_mlp.py 2>&1 \
        | tee "$OUT/tests_mlp_cuda.log" | grep -E "FAILED|ERROR|passed|failed" | tail -8
      ;;
    tune)
      variants=()
      set -f  # no globbing of list values such as field.upsample_steps=[1350,2700]
      for v in ${TUNE_VARIANTS:-base:}; do variants+=(--variant "$v"); done
      set +f
      timeout "$PART_S" python3 -P benchmarks/sweep.py --data /tmp/lego_400 --config lego \
        --budgets "${TUNE_BUDGETS:-10,20,60}" --eval-views "${TUNE_VIEWS:-25}" --profile "${TUNE_PROFILE:-20}" \
        "${variants[@]}" --out "$OUT/tune.json" 2>&1 | tee "$OUT/tune.log" | grep -v Warning | grep "^\[" | cut -c1-300
      python3 -P benchmarks/sweep.py --best "$OUT/tune.json" | sed 's/--set //g' > /tmp/best_multires.txt || true
      echo "best: $(cat /tmp/best_multires.txt)"
      ;;
    hashgrid)
      for spacing in 0 0.0017; do  # [E3]'s spread samples, then samples packed as around a surface
        timeout "$PART_S" python3 -P benchmarks/hashgrid_bench.py --spacing $spacing --runs 1,2,4,8,16 \
          --out "$OUT/hashgrid_bench_$spacing.json" 2>&1 | tee "$OUT/hashgrid_bench_$spacing.log" | grep -v Warning | tail -11
      done
      ;;
    mlp)
      timeout "$PART_S" python3 -P benchmarks/mlp_bench.py --out "$OUT/mlp_bench.json" 2>&1 | tee "$OUT/mlp_bench.log" | tail -14
      ;;
    dense|multires|quality)
      preset=lego_dense; sets=()
      if [ "$part" = quality ]; then preset=lego_quality; fi
      if [ "$part" = multires ]; then
        preset=lego
        msets=${MULTIRES_SETS:-}
        if [ "$msets" = best ]; then msets=$(cat /tmp/best_multires.txt 2>/dev/null || true); fi
        set -f; for s in $msets; do sets+=(--set "$s"); done; set +f
      fi
      timeout "$PART_S" python3 -P -m gridnerf bench --data /tmp/lego_400 --config "$preset" --device cuda \
        --budgets "$BUDGETS" --eval-views "$EVAL_VIEWS" --render-views "$RENDER_VIEWS" --repeats "${REPEATS:-3}" \
        "${sets[@]}" ${BENCH_ARGS:-} --out "$OUT/$part" 2>&1 | tee "$OUT/bench_$part.log" | tail -4
      python3 - "$OUT/$part/bench.json" <<'PY' || true
import json, sys
b = json.load(open(sys.argv[1]))
for p in b["time_to_psnr"]["skipping"]:
    print(f"  {p['budget']:>5}s  {p['psnr']:.2f} dB  steps {p['steps']}  {p['samples_per_second'] / 1e6:.0f} M samples/s"
          f"  peak {(p.get('peak_gpu_bytes') or 0) / 2**30:.2f} GiB (training {(p.get('peak_train_gpu_bytes') or 0) / 2**30:.2f},"
          f" evaluation {(p.get('peak_eval_gpu_bytes') or 0) / 2**30:.2f})")
a = b["accelerated"]
print(f"  render {a['ms_per_view']:.2f} ms/view, {a['samples_per_ray']:.1f} samples/ray, {a['psnr']:.2f} dB ({a['views']} views)")
PY
      ;;
    fern)
      mkdir -p /tmp/fern && cp -r .gpu/fern/. /tmp/fern/
      timeout "$PART_S" python3 -P -m gridnerf bench --data /tmp/fern --config llff_gpu --device cuda \
        --budgets "${FERN_BUDGETS:-120}" --eval-views 0 --render-views 0 --render-dense --repeats 3 \
        --out "$OUT/fern" 2>&1 | tee "$OUT/fern.log" | grep -v Warning | tail -4
      ;;
    fernsweep)
      # fern images_8, the 3 held-out views, FERN_BUDGETS (default 120); each of FERN_VARIANTS (NAME:K=V;K=V ...)
      # on top of configs/llff_gpu.toml
      mkdir -p /tmp/fern && cp -r .gpu/fern/. /tmp/fern/
      variants=()
      set -f
      for v in ${FERN_VARIANTS:-llff_gpu: notv:train.tv_weight=0 box:scene.space=box}; do variants+=(--variant "$v"); done
      set +f
      timeout "$PART_S" python3 -P benchmarks/sweep.py --data /tmp/fern --config llff_gpu --budgets "${FERN_BUDGETS:-120}" \
        --eval-views 0 "${variants[@]}" --out "$OUT/fernsweep.json" 2>&1 | tee "$OUT/fernsweep.log" | grep "^\[" | cut -c1-300
      ;;
    methods)
      # the no-skip run as [B1] in BENCHMARKS.md, grid-multires as configs/lego.toml (each method's
      # options only when METHODS names it: bench refuses options of a method it does not run)
      methods=${METHODS:-nerf,grid-dense,grid,grid-multires}
      margs=()
      case ",$methods," in *,grid-dense,*)
        margs+=(--no-skip-set train.batch_rays=8192 --no-skip-set render.train_step_divisions=384
                --no-skip-set render.chunk=16384 --no-skip-set train.steps=8000
                --no-skip-set "field.upsample_steps=[1200,2400,3600]") ;;
      esac
      case ",$methods," in *,grid-multires,*)
        for kv in occupancy.max_samples=524288 occupancy.march_segments=16 train.steps=12000 train.batch_rays=8192 \
                  train.lr_grid=0.01 train.lr_mlp=0.01; do margs+=(--method-set "grid-multires:$kv"); done ;;
      esac
      timeout "$PART_S" python3 -P -m gridnerf bench --data /tmp/lego_400 --config lego_dense --device cuda \
        --methods "$methods" --budgets "${METHOD_BUDGETS:-10,30,60}" \
        --eval-views "${METHOD_VIEWS:-25}" --render-views 5 --repeats 1 "${margs[@]}" \
        --out "$OUT/${METHOD_OUT:-methods}" 2>&1 | tee "$OUT/${METHOD_OUT:-methods}.log" | grep -v Warning | cut -c1-240 | tail -12
      ;;
    peerbuild)
      # torch-ngp builds its extensions by importing them from its source folder: not with PYTHONSAFEPATH
      timeout "$PART_S" env -u PYTHONSAFEPATH -u PYTHONPATH bash .gpu/peer/run_peer.sh /tmp/lego_400 build "" 2>&1 | tee "$OUT/peer_build.log" | tail -4
      ;;
    peer)
      PEER_EVAL_AT_SECONDS=${BUDGETS} PEER_MAX_TRAIN_SECONDS=$(( ${BUDGETS##*,} + 10 )) \
        timeout "$PART_S" env -u PYTHONSAFEPATH -u PYTHONPATH bash .gpu/peer/run_peer.sh /tmp/lego_400 lego400 30000 2>&1 | tee "$OUT/peer.log" | tail -4
      ;;
  esac
done
