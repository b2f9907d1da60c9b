#!/usr/bin/env bash
# The quadruped settings in question (docs/RESULTS.md), side by side on one GPU: Vanilla with the default PD drive,
# with --ppo.init-std 0.5, and with the DC-motor drive; 1024 envs each, validation every 50 iterations.
# Run on the device machine after the bundle is installed (../shared/gpu/README.md); resumable: call it again on
# the same machine and every run continues from its last checkpoint.
#   tools/gpu/gpu_quadruped_variants.sh TRAIN_SECONDS
# Results go to $OUT: <variant>.log and <variant>_metrics.jsonl.
set -u
budget=${1:-480}
out=${OUT:-/tmp/out}
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
nvidia-smi -L
declare -A variants=(
  [q_pd]=""
  [q_pd_std05]="--ppo.init-std 0.5"
  [q_dc]="--env.actuator dc_motor --env.kp 40 --env.kd 5"
)
for name in "${!variants[@]}"; do
  tools/gpu/quadruped_gpu_run.sh "$budget" runs/$name ${variants[$name]} >> "$out/$name.log" 2>&1 &
done
wait
for name in "${!variants[@]}"; do
  cp runs/$name/metrics.jsonl "$out/${name}_metrics.jsonl" 2>/dev/null
  echo "$name: $(tail -1 runs/$name/metrics.jsonl 2>/dev/null | cut -c1-160)"
done
