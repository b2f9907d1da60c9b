#!/usr/bin/env bash
# A grid on a Slurm cluster without Ray: one array task per run, each an `apps.experiment --runs NAME` of its own,
# so a run's directory, its skip-when-finished and resume-from-checkpoint rules are the ones of a grid on one host.
# Submit (here 4 methods x 5 seeds = 20 tasks; the array's size must be methods x seeds):
#   sbatch --array=0-19 examples/slurm_grid.sbatch
# Resubmitting the same array finishes what a preemption or a time limit stopped (Slurm sends SIGTERM first: the run
# checkpoints, see learn/stop.py). Settings come from the environment (sbatch --export or the lines below):
#   GRID_TASK (quadruped | drone), GRID_METHODS, GRID_SEEDS, GRID_ITERATIONS, GRID_OUT (a shared filesystem),
#   GRID_ARGS (flags for every run), GRID_DRY_RUN=1 (print the run's plan and command, train nothing).
#SBATCH --job-name=warp-isb-grid
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=4
#SBATCH --time=02:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=slurm-%A_%a.out
set -euo pipefail
task=${GRID_TASK:-quadruped}
read -r -a methods <<< "${GRID_METHODS:-none random obs cl}"
read -r -a seeds <<< "${GRID_SEEDS:-0 1 2 3 4}"
index=${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-N}
total=$(( ${#methods[@]} * ${#seeds[@]} ))
if [ "$index" -ge "$total" ]; then
  echo "array index $index: only $total runs (${#methods[@]} methods x ${#seeds[@]} seeds)" >&2; exit 1
fi
run="${methods[index / ${#seeds[@]}]}_s${seeds[index % ${#seeds[@]}]}"
# shellcheck disable=SC2086  # GRID_ARGS is a word list of flags
exec python -m apps.experiment --task "$task" --runs "$run" --iterations "${GRID_ITERATIONS:-2000}" \
  --out "${GRID_OUT:-runs/grid_$task}" ${GRID_DRY_RUN:+--dry-run} -- --device cuda:0 ${GRID_ARGS:-}
