#!/usr/bin/env bash
# Issue 19's remaining GPU measurements as one 30-minute device session (BENCHMARKS.md, "Not measured yet"),
# one device call per step, issued back to back (an idle machine goes back after 30 s), calls 1-3 first and
# in order (call 3 carries the second half of the test views). Before the session:
# `bash benchmarks/gpu_pack.sh` (makes .gpu/), a clean working tree, `git rev-parse --short HEAD > .gpu/commit.txt`
# (the device gets the working tree without .git; bench.json reads the commit from it).
#
#   call  carry                                                       what (H200 minutes, 2026-12-25)
#   1     .gpu/warp.part1 .gpu/lego_a                                  stage1: warp's first half, lego's train set (~0.5)
#   2     .gpu/warp.part2 .gpu/install-warp.sh .gpu/lego_b .gpu/pylib  install; torch-ngp mended (peer_patch.sh) and
#         .gpu/peer .gpu/commit.txt                                    its extensions built (151 s) (~4)
#   3     .gpu/lego_c .gpu/commit.txt                                  `lego` (hash grid) at 10/20/60 s, seeds 0-2, all 200
#                                                                      test views: issue 19's median; seed 0 also renders
#                                                                      8 views with the dense reference (~6)
#   4     .gpu/peer .gpu/commit.txt                                    torch-ngp at 10/20/60/180 s beside it (~6)
#   5     .gpu/commit.txt                                              what is left of the ceiling past `lego`'s jitter,
#                                                                      random background and exp: the training step as fine
#                                                                      as the evaluation's, a 128-wide decoder, a lower
#                                                                      learning-rate floor; the step profile (~8). The
#                                                                      sweep of 0e56a48 that found the three is [E9]:
#                                                                      base: fine: jit: rbg: ngp: (all with exp)
#   6     .gpu/commit.txt                                              peak memory with 2^22-sample evaluation chunks; the
#                                                                      float16 table (~3)
#   7     .gpu/commit.txt                                              `lego_quality` at 10/20/60/180 s (its finer training
#                                                                      step is not measured there yet; ~5)
# torch-ngp (call 4) was measured on 2026-12-25 ([E10]); calls 3, 7, 5, 6 are the order of need after 1 and 2.
# Calls 2-7 measure the tree of .gpu/commit.txt (the hash grid backward in runs of 8 on CUDA since b0d07ef).
# The calls of 2026-12-25 (stage1 and install, the hashgrid part, the proof command for both encodings,
# lego_quality, the warm-up sweep) are BENCHMARKS.md "Encodings" [E6]-[E8].
#
#   bash benchmarks/gpu_issue19.sh N     (on the device, in the repository root; results under $OUT)
# Name kind nvidia-h100-x1 to compare with the H100 rows of BENCHMARKS.md.
set -uo pipefail
call=${1:?call number 1-7}
export OUT=${OUT:-/tmp/out}
if [ -f .gpu/commit.txt ]; then GRIDNERF_COMMIT=$(cat .gpu/commit.txt); export GRIDNERF_COMMIT; fi
if [ "$call" -ge 4 ] 2>/dev/null && [ "$call" -le 7 ] && [ "$(ls /tmp/lego_400/test 2>/dev/null | grep -c '^r_[0-9]*\.png$')" -lt 200 ]; then
  echo "gpu_issue19.sh: call $call evaluates all 200 test views; run calls 1-3 first (call 3 carries lego_c)" >&2; exit 2
fi
case "$call" in
  1) bash benchmarks/gpu_session.sh stage1 ;;
  2) bash benchmarks/gpu_session.sh stage2 2>&1 | tail -3
     bash benchmarks/peer_patch.sh .gpu/peer
     PARTS=peerbuild PART_S=280 bash benchmarks/gpu_encodings.sh ;;
  3) for seed in 0 1 2; do  # bench's --repeats times render passes; seeds are separate runs
       BENCH_ARGS=$([ $seed = 0 ] && echo "--render-dense --dense-views 8") OUT=$OUT/seed$seed \
         MULTIRES_SETS="train.seed=$seed" PARTS=multires BUDGETS=10,20,60 REPEATS=1 PART_S=170 bash benchmarks/gpu_encodings.sh
     done ;;
  4) bash benchmarks/peer_patch.sh .gpu/peer
     PARTS=peer BUDGETS=10,20,60,180 PART_S=400 bash benchmarks/gpu_encodings.sh ;;
  5) PARTS=tune TUNE_VARIANTS="base: fine:render.train_step_divisions=1024 wide:field.hidden=128 \
       decay:train.lr_decay=0.03" \
       TUNE_BUDGETS=20,60 TUNE_VIEWS=200 TUNE_PROFILE=20 \
       PART_S=540 bash benchmarks/gpu_encodings.sh ;;
  6) PARTS=tune TUNE_VARIANTS="base: mem:render.chunk_samples=4194304 half:field.table_dtype=float16" \
       TUNE_BUDGETS=20 TUNE_VIEWS=200 TUNE_PROFILE=0 PART_S=260 bash benchmarks/gpu_encodings.sh ;;
  7) PARTS=quality BUDGETS=10,20,60,180 REPEATS=1 PART_S=420 bash benchmarks/gpu_encodings.sh ;;
  *) echo "gpu_issue19.sh: call 1-7, not $call" >&2; exit 2 ;;
esac
