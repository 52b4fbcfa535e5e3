#!/usr/bin/env bash
# Issue 19's remaining GPU measurements as one 30-minute device session (BENCHMARKS.md, "Not measured yet"),
# one device call per step, issued back to back (an idle machine goes back after 30 s). Before the session:
# `bash benchmarks/gpu_pack.sh` (makes .gpu/), a clean working tree, `git rev-parse --short HEAD > .gpu/commit.txt`
# (the device gets the working tree without .git; bench.json reads the commit from it).
#
#   call  carry                                                       what (H100 minutes, 2026-12-25)
#   1     .gpu/warp.part1 .gpu/lego_a                                  stage1: warp's first half, lego's train set (~1)
#   2     .gpu/warp.part2 .gpu/install-warp.sh .gpu/lego_b .gpu/pylib  install; the hash grid backward over runs
#         .gpu/commit.txt                                              1-16 (PARTS=hashgrid); the cuda tests of the
#                                                                      kernels changed since the full cuda run (~3)
#   3     .gpu/lego_c .gpu/commit.txt                                  both encodings, 10/20/60/180 s on all 200 test
#                                                                      views: issue 19's proof command (~6)
#   4     .gpu/commit.txt                                              lego_quality at 10/20/60/180 s (~4)
#   5     .gpu/peer .gpu/commit.txt                                    torch-ngp mended (peer_patch.sh), built (150 s on
#                                                                      an H200) and run beside, 10/20/60/180 s (~8)
#   6     .gpu/commit.txt                                              the occupancy warm-up sweep on lego (hash grid) (~3)
#
#   bash benchmarks/gpu_issue19.sh N     (on the device, in the repository root; results under $OUT)
# Name kind nvidia-h100-x1 to compare with the H100 rows of BENCHMARKS.md.
set -uo pipefail
call=${1:?call number 1-6}
export OUT=${OUT:-/tmp/out}
if [ -f .gpu/commit.txt ]; then GRIDNERF_COMMIT=$(cat .gpu/commit.txt); export GRIDNERF_COMMIT; fi
case "$call" in
  1) bash benchmarks/gpu_session.sh stage1 ;;
  2) bash benchmarks/gpu_session.sh stage2 2>&1 | tail -3
     PARTS=hashgrid PART_S=100 bash benchmarks/gpu_encodings.sh
     TEST_FILES="tests/test_hashgrid.py tests/test_hashgrid_half.py tests/test_march.py" \
       PARTS=tests PART_S=200 bash benchmarks/gpu_encodings.sh ;;
  3) PARTS="multires dense" BUDGETS=10,20,60,180 REPEATS=1 PART_S=270 bash benchmarks/gpu_encodings.sh ;;
  4) PARTS=quality BUDGETS=10,20,60,180 REPEATS=1 PART_S=270 bash benchmarks/gpu_encodings.sh ;;
  5) bash benchmarks/peer_patch.sh .gpu/peer
     PARTS=peerbuild PART_S=280 bash benchmarks/gpu_encodings.sh
     PARTS=peer BUDGETS=10,20,60,180 PART_S=300 bash benchmarks/gpu_encodings.sh ;;
  6) PARTS=tune TUNE_VARIANTS="base: w64:occupancy.warmup_steps=64 w128:occupancy.warmup_steps=128" \
       TUNE_BUDGETS=10,20 TUNE_VIEWS=200 TUNE_PROFILE=0 PART_S=260 bash benchmarks/gpu_encodings.sh ;;
  *) echo "gpu_issue19.sh: call 1-6, not $call" >&2; exit 2 ;;
esac
