#!/usr/bin/env bash
# Issue 15's GPU check of a pack's interleaved updates (learn.pack): one drone pack of Vanilla, Random and CL
# runs trained twice, interleaved and one after another (--no-interleave-updates), must log the same numbers
# (apps.same_runs); on CUDA the runs' update graphs then replay at once, each on its own stream.
#   [PACK_CHECK_DEVICE=cuda:0] [PACK_CHECK_ITERATIONS=6] [PACK_CHECK_ARGS="--track split_s --eval-every 0"]
#   [PACK_CHECK_WORK=/tmp/gpu/pack_check] scripts/gpu_pack_check.sh
# Exit 0 when they agree; 1 when not: then train packs with --no-interleave-updates
# (scripts/gpu_grid.sh: GRID_EXPERIMENT_ARGS="--no-interleave-updates") until the streams are fixed.
set -u
source "$(dirname "$0")/gpu_env.sh"
work=${PACK_CHECK_WORK:-/tmp/gpu/pack_check}
rm -rf "$work"
for order in interleaved serial; do
  flag=()
  [ "$order" = serial ] && flag=(--no-interleave-updates)
  # shellcheck disable=SC2086  # a word list of train flags
  python -m apps.train_pack --task drone --runs none_s0 random_s1 cl_s2 --out "$work/$order" \
    --iterations "${PACK_CHECK_ITERATIONS:-6}" --device "${PACK_CHECK_DEVICE:-cuda:0}" --no-progress "${flag[@]}" \
    -- ${PACK_CHECK_ARGS:---track split_s --eval-every 0} 2>&1 | grep -v "^Module\|^Warning\|^To disable" | tail -4
done
python -m apps.same_runs "$work/interleaved" "$work/serial"
rc=$?
echo "pack check: $([ $rc -eq 0 ] && echo "interleaved == one after another" || echo "DIFFERENT (rc $rc)")"
exit $rc
