#!/usr/bin/env bash
# The GPU runs behind docs/RESULTS.md and docs/BENCHMARKS.md, as run on the device machine (bundle installed,
# see ../shared/gpu/README.md). Resumable: call it again on the same machine and every run continues.
#   scripts/gpu_evidence.sh SECONDS [bench]
# - the vanilla quadruped run (1024 envs, runs/q_vanilla), for at most SECONDS;
# - with "bench": apps.bench_quadruped at 1024 and 4096 envs first, alone on the GPU;
# - the drone grid (6 methods x 2 seeds, 100 envs each) on the machine's CPU cores beside it.
# Results go to $OUT (logs, metrics, bench JSON, a tarball of the grid's metrics).
set -u
budget=${1:-540}
out=${OUT:-/tmp/out}
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
nvidia-smi -L > "$out/gpu.txt"; nproc >> "$out/gpu.txt"
start=$SECONDS
if [ "${2:-}" = bench ]; then
  python -m apps.bench_quadruped --device cuda:0 --sizes 1024 4096 --out "$out/bench_quadruped.json" > "$out/bench.log" 2>&1
fi
left=$((budget - (SECONDS - start)))
q=runs/q_vanilla
if [ -f $q/checkpoint.pt ]; then args="--resume $q"; else args="--out $q --save-every 25"; fi
timeout $left python -m apps.train_quadruped --device cuda:0 --iterations 2000 --no-progress $args >> "$out/train.log" 2>&1 &
( python -m apps.train_drone --device cpu --num-envs 8 --iterations 1 --eval-every 0 --out runs/drone_warmup > "$out/drone_warmup.log" 2>&1 \
  && timeout $((left - 90)) python -m apps.experiment --task drone --methods none random obs cl terminal value --seeds 0 1 \
     --parallel 12 --iterations 2000 --out runs/grid_drone -- --device cpu --eval-every 50 --save-every 50 >> "$out/grid.log" 2>&1 ) &
wait
cp $q/metrics.jsonl "$out/q_metrics.jsonl"
tar czf "$out/grid_drone.tgz" runs/grid_drone/*/metrics.jsonl runs/grid_drone/*/config.json 2>/dev/null
tail -3 "$out/train.log"; tail -3 $q/metrics.jsonl | cut -c1-400
