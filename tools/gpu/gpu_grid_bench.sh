#!/usr/bin/env bash
# Issue 15's measurement on one GPU (bundle installed, ../shared/gpu/README.md): many runs at once, as K processes
# (design a, with and without CUDA MPS when the machine has it) and as one pack (design b, apps.train_pack), for
#   quadruped: K = 1 4 8 of 1024 envs (processes), K = 4 8 20 (pack); drone: K = 40 of 100 envs (pack, processes
#   and, where the machine has MPS, processes under MPS, also with --blocking-sync: part dmpsb); the drone grid's
#   layouts (Vanilla / Random / CL x 5 seeds, --rollout-graph): 5 packs of 3 and 3 of 5 under MPS, one pack of 15
#   (parts dmix3 dmix5 dmix15; dmix3t: 5 packs of 3 with --tf32);
# and one run's throughput (part "drollout": apps.bench.rollout, one drone run's rollout eager and as a CUDA graph,
# and the stacked rollout of a pack of BENCH_PACK_RUNS=15 drone runs of BENCH_PACK_METHODS="none random cl",
# with the lines of any host sync that keeps its graph from recording;
# part "dbuffer": apps.bench.buffer at the drone grid's batch, 100 envs x 250 steps, every strategy, profiled;
# part "single": apps.bench.quadruped at 1024 and 4096 envs, the update and the rollout eager and as CUDA graphs;
# part "base": the same at 1024 envs from an older checkout in BENCH_BASE_DIR, for a side-by-side; part "dbase":
# that checkout's drone rollout, beside "drollout").
# Every grid measurement trains --iterations ITER (first WARMUP left out) and measures the physics floor in the
# same process first. Each JSON goes to $OUT; the table lines to stdout. Stops starting new measurements after
# SECONDS. A part measured by an earlier call on the same warm machine is skipped (its JSON is kept in
# /tmp/gpu/bench_done), so every call can be the same command: it goes on where the last one stopped.
#   [BENCH_ITER=15] [BENCH_WARMUP=5] [BENCH_PARTS="drollout dbuffer single base dbase qproc qmps qpack qpacks dpack dmix3 dmix3t dmix5 dmix15 dmix15s dproc dmps dmpsb"]
#   [BENCH_SIZES="1024 4096" (part single)] [BENCH_QPACK="4 8 20"] [BENCH_QPACK_METHODS="none random obs cl" (dealt to the pack; default Vanilla)] [BENCH_QMPS="4 8"] [BENCH_TRAIN_ARGS="--ppo.cuda-graph --rollout-graph" (train flags for every run)]
#   [BENCH_TAG=_graph (JSON name suffix)] [BENCH_BASE_DIR=DIR (parts "base", "dbase")] tools/gpu/gpu_grid_bench.sh SECONDS
# Device calls: as in tools/gpu/gpu_ladder.sh's header, with this script in place of the ladder.
set -u
budget=${1:-500}
iter=${BENCH_ITER:-15}
warm=${BENCH_WARMUP:-5}
source "$(dirname "$0")/gpu_env.sh"  # out, WARP_CACHE_PATH, PYTHONPATH, the URDF, GPU_CACHE_DIR in
start=$SECONDS

done_dir=${BENCH_DONE_DIR:-/tmp/gpu/bench_done}
mkdir -p "$done_dir"

wanted() {  # name, json: 0 when the part is to run now (listed, budget left, not measured before)
  case " ${BENCH_PARTS:-drollout dbuffer single base dbase qproc qmps qpack qpacks dpack dmix3 dmix3t dmix5 dmix15 dmix15s dproc dmps dmpsb} " in *" $1 "*) ;; *) return 1 ;; esac
  if [ -f "$done_dir/$2" ]; then echo "$1: measured by an earlier call ($2)"; return 1; fi
  if [ $((SECONDS - start)) -ge "$budget" ]; then echo "$1: skipped (budget spent)"; return 1; fi
}

finish() {  # json: keep it for later calls when the part wrote it
  if [ -s "$out/$1" ]; then cp "$out/$1" "$done_dir/$1"; else echo "$1: not written"; fi
}

left() { echo $((budget - (SECONDS - start) + 60)); }

single() {  # name, json, bench app (apps.bench.<app>; an older checkout's apps.bench_<app>), then its arguments
  local name=$1 json=$2 app=$3 module; shift 3
  wanted "$name" "$json" || return
  module=apps.bench.$app
  [ -f "apps/bench/$app.py" ] || [ ! -f "apps/bench_$app.py" ] || module=apps.bench_$app
  echo "== $name: $module $*"
  timeout -k 10 "$(left)" python -m "$module" --out "$out/$json" "$@" 2>&1 | grep -v "^Module\|^Warning\|^To disable" | tail -16
  finish "$json"
}

part() {  # name, then apps.bench.grid arguments
  local name=$1; shift
  local json="grid_$name${BENCH_TAG:-}.json"
  wanted "$name" "$json" || return
  local train=()  # BENCH_TRAIN_ARGS after the part's own train flags (after its "--", or a new one)
  if [ -n "${BENCH_TRAIN_ARGS:-}" ]; then
    case " $* " in *" -- "*) ;; *) train=(--) ;; esac
    read -r -a more <<< "$BENCH_TRAIN_ARGS"; train+=("${more[@]}")
  fi
  echo "== $name: $* ${train[*]}"
  timeout -k 10 "$(left)" python -m apps.bench.grid --iterations "$iter" --warmup "$warm" \
    --out "$out/$json" "$@" "${train[@]}" 2>&1 | grep -v "^Module\|^Warning\|^To disable" | tail -6
  finish "$json"
}

single drollout bench_rollout_drone.json rollout --task drone --pack-runs "${BENCH_PACK_RUNS:-15}" \
  --pack-methods ${BENCH_PACK_METHODS:-none random cl}
single dbuffer bench_buffer_drone.json buffer --num-envs 100 --num-steps-per-env 250 --iterations 8 \
  --warmup 3 --strategies none random obs cl --rollout-graph --profile /tmp/gpu/prof_buffer
if [ -d /tmp/gpu/prof_buffer ]; then tar czf "$out/profiles_buffer.tgz" --exclude='*.gz' -C /tmp/gpu/prof_buffer .; fi
single single bench_quadruped.json quadruped --sizes ${BENCH_SIZES:-1024 4096}
if [ -n "${BENCH_BASE_DIR:-}" ]; then  # the older checkout's own apps, sim and learn come first on the path
  (cd "$BENCH_BASE_DIR" && export PYTHONPATH="$PWD:${PYTHONPATH:-}" &&
    single base bench_quadruped_base.json quadruped --sizes 1024;
    single dbase bench_rollout_drone_base.json rollout --task drone)
fi

part qproc --task quadruped --runs 1 4 8
if command -v nvidia-cuda-mps-control > /dev/null; then
  part qmps --task quadruped --runs ${BENCH_QMPS:-4 8} --mps
else
  echo "qmps: no nvidia-cuda-mps-control on this machine"
fi
# shellcheck disable=SC2086  # word lists
part qpack --task quadruped --runs ${BENCH_QPACK:-4 8 20} --pack ${BENCH_QPACK_METHODS:+--methods $BENCH_QPACK_METHODS}
# the same packs with their runs' updates one after another (qpack, dmix15 interleave them: learn.pack)
# shellcheck disable=SC2086  # word lists
part qpacks --task quadruped --runs ${BENCH_QPACK:-4 8 20} --pack --no-interleave-updates ${BENCH_QPACK_METHODS:+--methods $BENCH_QPACK_METHODS}
part dpack --task drone --runs 40 --pack -- --track split_s
# the drone grid's layouts: Vanilla / Random / CL x 5 seeds as 5 packs of 3, 3 of 5 (under MPS) and one of 15
mix=(--task drone --runs 15 --methods none random cl --pack)
graph=(-- --track split_s --rollout-graph)
if command -v nvidia-cuda-mps-control > /dev/null; then
  part dmix3 "${mix[@]}" --pack-size 3 --mps "${graph[@]}"
  part dmix3t "${mix[@]}" --pack-size 3 --mps "${graph[@]}" --tf32  # the same in TF32
  part dmix5 "${mix[@]}" --pack-size 5 --mps "${graph[@]}"
fi
part dmix15 "${mix[@]}" "${graph[@]}"
part dmix15s "${mix[@]}" --no-interleave-updates "${graph[@]}"
part dproc --task drone --runs 40 -- --track split_s
if command -v nvidia-cuda-mps-control > /dev/null; then  # the drone's 100-env kernels only overlap under MPS
  part dmps --task drone --runs 40 --mps -- --track split_s
  part dmpsb --task drone --runs 40 --mps -- --track split_s --blocking-sync  # 40 processes, 16 cores: no spinning
fi
echo "done after $((SECONDS - start)) s"
