#!/usr/bin/env bash
# The GPU runs behind docs/RESULTS.md and docs/BENCHMARKS.md, as run on the device machine (bundle installed,
# see ../shared/gpu/README.md). Resumable: call it again on the same machine and every run continues.
#   [GRID_PARALLEL=N] [QUAD_RUN=DIR] [QUAD_ARGS="..."] tools/gpu/gpu_evidence.sh TRAIN_SECONDS [BENCH_SIZES]
#   (GRID_PARALLEL=0: no drone grid; QUAD_RUN: the quadruped run directory, default runs/q_vanilla; QUAD_ARGS:
#   extra flags of that run, e.g. "--env.actuator dc_motor --env.kp 40 --env.kd 5")
# - the vanilla quadruped run (1024 envs, runs/q_vanilla) for at most TRAIN_SECONDS, and beside it on the
#   machine's CPU cores (niced, so the GPU job's launching core stays free) the drone grid
#   (none/random/obs/cl x 5 seeds, 100 envs each); if the quadruped run fails, the grid is stopped at once;
# - then, alone on the GPU, apps.bench.quadruped at BENCH_SIZES (e.g. "1024 4096"; empty: skipped).
# Results go to $OUT (logs, metrics, bench JSON, a tarball of the grid's metrics).
set -u
budget=${1:-540}
sizes=${2:-}
out=${OUT:-/tmp/out}
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
nvidia-smi -L; echo "cpus: $(nproc)"
q=${QUAD_RUN:-runs/q_vanilla}
tools/gpu/quadruped_gpu_run.sh "$budget" $q ${QUAD_ARGS:-} >> "$out/train.log" 2>&1 &
qpid=$!
parallel=${GRID_PARALLEL:-$(( $(nproc) - 2 ))}
[ "$parallel" -gt 0 ] && ( nice -n 10 python -m apps.train_drone --device cpu --num-envs 8 --iterations 1 --eval-every 0 --out runs/drone_warmup > "$out/grid.log" 2>&1 \
  && timeout $((budget - 60)) nice -n 10 python -m apps.experiment --task drone --methods none random obs cl \
     --seeds 0 1 2 3 4 --parallel $parallel --iterations 2000 --out runs/grid_drone -- --device cpu --eval-every 50 --save-every 50 >> "$out/grid.log" 2>&1 ) &
wait $qpid; qrc=$?
if [ $qrc -ne 0 ] && [ $qrc -ne 124 ]; then
  echo "quadruped run failed (rc $qrc); stopping the grid"
  pkill -TERM -f apps.experiment; pkill -TERM -f apps.train_drone; sleep 5; tail -40 "$out/train.log"; exit $qrc
fi
cp $q/metrics.jsonl "$out/q_metrics.jsonl"
if [ -n "$sizes" ]; then
  python -m apps.bench.quadruped --device cuda:0 --sizes $sizes --min-time-s 1 --iterations 3 --out "$out/bench_quadruped.json" > "$out/bench.log" 2>&1
  tail -4 "$out/bench.log"
fi
wait
tar czf "$out/grid_drone.tgz" runs/grid_drone/*/metrics.jsonl runs/grid_drone/*/config.json 2>/dev/null
cp $q/checkpoint.pt $q/config.json "$out/" 2>/dev/null  # for play / a Rerun recording on the CPU afterwards
tail -3 "$out/train.log"; tail -2 $q/metrics.jsonl | cut -c1-400
