#!/usr/bin/env bash
# Issue 15's measurement on one GPU (bundle installed, ../shared/gpu/README.md): many runs at once, as K processes
# (design a, with and without CUDA MPS when the machine has it) and as one pack (design b, apps.train_pack), for
#   quadruped: K = 1 4 8 of 1024 envs (processes), K = 4 8 20 (pack); drone: K = 40 of 100 envs (pack and processes).
# Every measurement trains --iterations ITER (first WARMUP left out) and measures the physics floor in the same
# process first. Each JSON goes to $OUT; the table lines to stdout. Stops starting new measurements after SECONDS.
#   [BENCH_ITER=15] [BENCH_WARMUP=5] [BENCH_PARTS="qproc qmps qpack dpack dproc"] [BENCH_QPACK="4 8 20"]
#   [BENCH_QMPS="4 8"] [BENCH_TRAIN_ARGS="--ppo.cuda-graph" (train flags for every run)] [BENCH_TAG=_graph (JSON name suffix)]
#   scripts/gpu_grid_bench.sh SECONDS
# Device calls: as in scripts/gpu_ladder.sh's header, with this script in place of the ladder.
set -u
budget=${1:-500}
iter=${BENCH_ITER:-15}
warm=${BENCH_WARMUP:-5}
source "$(dirname "$0")/gpu_env.sh"  # out, WARP_CACHE_PATH, PYTHONPATH, the URDF, GPU_CACHE_DIR in
start=$SECONDS

part() {  # name, then apps.bench_grid arguments
  local name=$1; shift
  if [ $((SECONDS - start)) -ge "$budget" ]; then echo "$name: skipped (budget spent)"; return; fi
  case " ${BENCH_PARTS:-qproc qmps qpack dpack dproc} " in *" $name "*) ;; *) return ;; esac
  local train=()  # BENCH_TRAIN_ARGS after the part's own train flags (after its "--", or a new one)
  if [ -n "${BENCH_TRAIN_ARGS:-}" ]; then
    case " $* " in *" -- "*) ;; *) train=(--) ;; esac
    read -r -a more <<< "$BENCH_TRAIN_ARGS"; train+=("${more[@]}")
  fi
  echo "== $name: $* ${train[*]}"
  timeout -k 10 $((budget - (SECONDS - start) + 60)) python -m apps.bench_grid --iterations "$iter" --warmup "$warm" \
    --out "$out/grid_$name${BENCH_TAG:-}.json" "$@" "${train[@]}" 2>&1 | grep -v "^Module\|^Warning\|^To disable" | tail -6
}

part qproc --task quadruped --runs 1 4 8
if command -v nvidia-cuda-mps-control > /dev/null; then
  part qmps --task quadruped --runs ${BENCH_QMPS:-4 8} --mps
else
  echo "qmps: no nvidia-cuda-mps-control on this machine"
fi
part qpack --task quadruped --runs ${BENCH_QPACK:-4 8 20} --pack
part dpack --task drone --runs 40 --pack -- --track split_s
part dproc --task drone --runs 40 -- --track split_s
echo "done after $((SECONDS - start)) s"
