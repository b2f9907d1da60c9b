#!/usr/bin/env bash
# One resumable quadruped GPU run (1024 envs, 2000 iterations, validation every 50, checkpoint every 25) for at most
# SECONDS: starts DIR, or resumes it when it holds a checkpoint. Used by gpu_evidence.sh, gpu_quadruped_variants.sh
# and gpu_ladder.sh.
#   [ITERATIONS=2000] [SAVE_EVERY=25] [QUAD_DEVICE=cuda:0] tools/gpu/quadruped_gpu_run.sh SECONDS DIR [extra train_quadruped flags...]
# (ITERATIONS is the run's total, also on resume; QUAD_DEVICE e.g. cpu for a local smoke test)
set -u
budget=$1 dir=$2
shift 2
if [ -f "$dir/checkpoint.pt" ] || [ -f "$dir/checkpoint.prev.pt" ]; then where=(--resume "$dir")
else where=(--out "$dir"); rm -f "$dir/metrics.jsonl"  # records of a start that died before its first checkpoint
fi
exec timeout -k 10 "$budget" python -m apps.train_quadruped --device "${QUAD_DEVICE:-cuda:0}" \
  --iterations "${ITERATIONS:-2000}" --eval-every 50 --save-every ${SAVE_EVERY:-25} --no-progress "$@" "${where[@]}"
