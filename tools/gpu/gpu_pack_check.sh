#!/usr/bin/env bash
# Issue 15's GPU checks of a pack (learn.pack) that must not change the numbers of training: one pack trained
# in several ways side by side must log the same numbers (tools.same_runs).
#   PACK_CHECK=updates (default): interleaved updates against one after another (--no-interleave-updates); on
#     CUDA the runs' update graphs then replay at once, each on its own stream. When they differ, train packs
#     with --no-interleave-updates (tools/gpu/gpu_grid.sh: GRID_EXPERIMENT_ARGS="--no-interleave-updates").
#   PACK_CHECK=rollout-graph: the eager rollout twice (whether the GPU gives one run the same numbers twice at
#     all: atomics in the physics need not) and the rollout as one CUDA graph (--rollout-graph): the graph
#     must give the eager numbers before a grid may train with it (tools/gpu/gpu_grid.sh: GRID_ARGS). A quadruped
#     pack did not repeat on an H200 (2026-12-23, docs/BENCHMARKS.md): there the second pair says nothing.
#   [PACK_CHECK_TASK=drone] [PACK_CHECK_RUNS="none_s0 random_s1 cl_s2"] [PACK_CHECK_DEVICE=cuda:0]
#   [PACK_CHECK_ITERATIONS=6] [PACK_CHECK_ARGS="--track split_s --eval-every 0" (the drone's; the quadruped's
#   "--eval-every 0")] [PACK_CHECK_WORK=/tmp/gpu/pack_check] tools/gpu/gpu_pack_check.sh
# The variants train at once, one process each. Exit 0 when every comparison agrees, 1 when one does not.
set -u
source "$(dirname "$0")/gpu_env.sh"
work=${PACK_CHECK_WORK:-/tmp/gpu/pack_check}
task=${PACK_CHECK_TASK:-drone}
if [ "$task" = drone ]; then default_args="--track split_s --eval-every 0"; else default_args="--eval-every 0"; fi
case ${PACK_CHECK:-updates} in
  # variant name, then apps.train_pack flags | run flags
  updates) variants=("interleaved|" "serial|--no-interleave-updates"); pairs=("interleaved serial") ;;
  rollout-graph) variants=("eager|" "eager_again|" "graph||--rollout-graph")
    pairs=("eager eager_again" "eager graph") ;;
  *) echo "pack check: PACK_CHECK must be updates or rollout-graph, got ${PACK_CHECK}"; exit 2 ;;
esac
rm -rf "$work" && mkdir -p "$work"
for variant in "${variants[@]}"; do
  IFS='|' read -r name pack_flags run_flags <<< "$variant"
  # shellcheck disable=SC2086  # word lists of flags
  python -m apps.train_pack --task "$task" --runs ${PACK_CHECK_RUNS:-none_s0 random_s1 cl_s2} --out "$work/$name" \
    --iterations "${PACK_CHECK_ITERATIONS:-6}" --device "${PACK_CHECK_DEVICE:-cuda:0}" --no-progress $pack_flags \
    -- ${PACK_CHECK_ARGS:-$default_args} $run_flags > "$work/$name.log" 2>&1 &
done
wait
for variant in "${variants[@]}"; do
  name=${variant%%|*}
  # its notes (a rollout that stays eager says so) and its last lines
  echo "--- $name"; grep "^note:" "$work/$name.log"
  grep -v "^Module\|^Warning\|^To disable\|^note:" "$work/$name.log" | tail -4
done
rc=0
for pair in "${pairs[@]}"; do
  read -r a b <<< "$pair"
  python -m tools.same_runs "$work/$a" "$work/$b"
  got=$?
  echo "pack check: $a $([ $got -eq 0 ] && echo "==" || echo "DIFFERENT from (rc $got)") $b"
  [ $got -eq 0 ] || rc=1
done
exit $rc
