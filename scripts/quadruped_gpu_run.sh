#!/usr/bin/env bash
# One resumable quadruped GPU run (1024 envs, 2000 iterations, validation every 50, checkpoint every 25) for at most
# SECONDS: starts DIR, or resumes it when it holds a checkpoint. Used by gpu_evidence.sh and gpu_quadruped_variants.sh.
#   scripts/quadruped_gpu_run.sh SECONDS DIR [extra train_quadruped flags...]
set -u
budget=$1 dir=$2
shift 2
if [ -f "$dir/checkpoint.pt" ]; then where=(--resume "$dir"); else where=(--out "$dir"); fi
exec timeout "$budget" python -m apps.train_quadruped --device cuda:0 --iterations 2000 --eval-every 50 \
  --save-every 25 --no-progress "$@" "${where[@]}"
