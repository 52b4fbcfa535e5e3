#!/usr/bin/env bash
# One burst on the GPU machine after `gpu_session.sh stage1` and `stage2`: the lego bench (issues 2/3),
# the cuda tests, then a short joint-distilled lego run, the NeRV head benchmark on its head, a post-hoc
# `gridnerf distill` and the benchmark again (issue 7). PARTS picks (default "bench tests nerv"), so the
# burst can be split over two calls; each part has its own time limit, so a cut-off call still returns
# what ran. BENCH_ARGS adds arguments to the bench (e.g. "--set train.cuda_graph=true"). Two more parts on
# request: "graph" (time-to-PSNR at 30/60 s and a step profile, eager against train.cuda_graph=true, or the
# space-separated NAME:K=V;K=V variants of SWEEP_VARIANTS; PROFILE_STEPS=0 skips the profile) and
# "profile" (benchmarks/profile_render.py on the nerv part's run, or on PROFILE_RUN), "render" (`gridnerf
# bench --run` on that run: accelerated against dense rendering, no training), "probe" (benchmarks/graph_probe.py:
# which part of the step breaks a CUDA-graph capture, and where), "run" (a plain 40 s lego run into
# /tmp/run_vis for render/profile, when the nerv part is not run). PACK=1 tars $OUT into one file.
# EVAL_VIEWS (test views a budget point scores; 0 or 200 = the whole lego test set) and SWEEP_BUDGETS set the
# graph sweep; BENCH_BEST=1 adds the winner of an earlier call's graph sweep (/tmp/last_sweep.json) to the
# bench (the bench part runs before the graph part within one call). "termination" runs
# benchmarks/train_termination.py on the run part's run (or PROFILE_RUN).
set -uo pipefail
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 NCCL_NVLS_ENABLE=0 PYTHONSAFEPATH=1
OUT=${OUT:-/tmp/out}
PARTS=${PARTS:-bench tests nerv}
mkdir -p "$OUT"
for part in lego_c lego_t; do if [ -d .gpu/$part ]; then cp -r .gpu/$part/. /tmp/lego_400/; fi; done
rm -f /tmp/lego_400/transforms_val.json  # the carried json has no val images
python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . 2>&1 | tail -2
if [[ " $PARTS " == *" bench "* ]]; then
  if [ -n "${BENCH_BEST:-}" ]; then  # the winner (at its last budget) of an earlier call's graph sweep
    if [ -f /tmp/last_sweep.json ] && BEST_SETS=$(python3 -P benchmarks/sweep.py --best /tmp/last_sweep.json); then
      echo "bench with the sweep's best: $BEST_SETS"
    else
      echo "BENCH_BEST: no graph sweep result in /tmp/last_sweep.json (run PARTS=graph in an earlier call); not benching"
      PARTS=${PARTS/bench/}
    fi
  fi
fi
if [[ " $PARTS " == *" bench "* ]]; then
  set -f  # list values such as field.upsample_steps=[1000,2000] are not globs
  BUDGETS=${BUDGETS:-10,30,60,120} EVAL_VIEWS=${EVAL_VIEWS:-10} DENSE_VIEWS=${DENSE_VIEWS:-8} \
    timeout "${BENCH_S:-400}" bash benchmarks/gpu_bench.sh lego ${BENCH_ARGS:-} ${BEST_SETS:-}
  set +f
fi
if [[ " $PARTS " == *" probe "* ]]; then  # why a CUDA-graph capture of the step fails (benchmarks/graph_probe.py)
  timeout "${PROBE_S:-120}" python3 -P benchmarks/graph_probe.py --out "$OUT/graph_probe.json" 2>&1 \
    | grep -v Warning | cut -c1-1500 | tail -20
fi
if [[ " $PARTS " == *" tests "* ]]; then
  timeout "${TEST_S:-150}" bash benchmarks/gpu_bench.sh tests
fi
if [[ " $PARTS " == *" nerv "* ]]; then
  timeout "${NERV_S:-240}" sh -c "python3 -P -m gridnerf train --config lego --data /tmp/lego_400 --device cuda \
    --max-seconds ${NERV_TRAIN_S:-40} --set visibility.enabled=true ${NERV_SET:-} --no-progress --out /tmp/run_vis \
    > $OUT/train_vis.log 2>&1; tail -3 $OUT/train_vis.log; \
    python3 -P benchmarks/bench_visibility.py --run /tmp/run_vis --pairs 1000000 --out $OUT/visibility_joint.json \
    2>&1 | tail -3; python3 -P -m gridnerf distill /tmp/run_vis --steps ${DISTILL_STEPS:-4000} --device cuda \
    > $OUT/distill.log 2>&1; tail -2 $OUT/distill.log; python3 -P benchmarks/bench_visibility.py --run /tmp/run_vis \
    --pairs 1000000 --out $OUT/visibility_distill.json 2>&1 | tail -3"
fi
if [[ " $PARTS " == *" graph "* ]]; then
  variants=()
  set -f  # no globbing of list values such as field.upsample_steps=[1350,2700]
  for v in ${SWEEP_VARIANTS:-eager: graph:train.cuda_graph=true}; do variants+=(--variant "$v"); done
  set +f
  rm -f /tmp/last_sweep.json  # a sweep cut off before its first variant leaves no stale winner behind
  timeout "${GRAPH_S:-240}" python3 -P benchmarks/sweep.py --data /tmp/lego_400 --config lego \
    --budgets "${SWEEP_BUDGETS:-30,60}" --eval-views "${EVAL_VIEWS:-10}" --profile "${PROFILE_STEPS:-20}" \
    "${variants[@]}" --out "$OUT/graph_sweep.json" 2>&1 | tee "$OUT/graph_sweep.log" | grep -v Warning \
    | grep "^\[" | cut -c1-400
  cp "$OUT/graph_sweep.json" /tmp/last_sweep.json 2>/dev/null  # for a later call's BENCH_BEST=1
fi
if [[ " $PARTS " == *" run "* ]]; then  # a plain lego run for the render and profile parts (no head)
  timeout "${RUN_S:-90}" python3 -P -m gridnerf train --config lego --data /tmp/lego_400 --device cuda \
    --max-seconds "${RUN_TRAIN_S:-40}" --no-progress --out /tmp/run_vis ${RUN_SET:-} > "$OUT/train_run.log" 2>&1
  tail -2 "$OUT/train_run.log"
fi
if [[ " $PARTS " == *" render "* ]]; then  # accelerated vs dense rendering of the nerv part's run (no training)
  timeout "${RENDER_S:-90}" python3 -P -m gridnerf bench --run "${PROFILE_RUN:-/tmp/run_vis}" --compare-dense \
    --render-views 10 --dense-views "${DENSE_VIEWS:-4}" --compare-views 2 --budgets 1 --out "$OUT/render" 2>&1 | tail -3
fi
if [[ " $PARTS " == *" termination "* ]]; then  # would early termination pay in training? (on the run part's run)
  timeout "${TERM_S:-90}" python3 -P benchmarks/train_termination.py --run "${PROFILE_RUN:-/tmp/run_vis}" \
    --out "$OUT/train_termination.json" 2>&1 | grep -v Warning | tail -2
fi
if [[ " $PARTS " == *" profile "* ]]; then
  timeout "${PROFILE_S:-90}" python3 -P benchmarks/profile_render.py --run "${PROFILE_RUN:-/tmp/run_vis}" --views 3 \
    --variant fp32:mlp_dtype=float32 --variant fp16:mlp_dtype=float16 --variant rounds16:round_samples=16 \
    --variant bf16:mlp_dtype=bfloat16 --out "$OUT/render_profile.json" 2>&1 \
    | grep -v Warning | grep -v "^-\|^ " | head -12
fi
if [ -n "${PACK:-}" ]; then  # one archive: a call brings back at most 8 files
  tar czf /tmp/gpu_out.tgz -C "$OUT" . && find "$OUT" -mindepth 1 -delete && mv /tmp/gpu_out.tgz "$OUT/"
fi
