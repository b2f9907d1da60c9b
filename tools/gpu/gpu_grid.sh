#!/usr/bin/env bash
# The paper's grid (issue 15) on the GPU machine, a part of it per lease: apps.experiment trains GRID_METHODS x
# GRID_SEEDS of GRID_TASK side by side (under one CUDA MPS daemon where the machine has one) for at most SECONDS;
# at the limit every run finishes its iteration and checkpoints (SIGTERM, learn.stop), so calling it again on
# the same warm machine resumes them with nothing lost (a finished run is skipped).
#   [GRID_TASK=quadruped] [GRID_METHODS="none random obs cl"] [GRID_SEEDS="0"] [GRID_RUNS="random_s0 none_s1" (these
#   runs instead of methods x seeds)] [GRID_PARALLEL=#runs]
#   [GRID_GPUS="0 1" (spread the processes over these GPUs; default with GRID_DEVICE=cuda:0: every GPU, where there
#   are several: those of CUDA_VISIBLE_DEVICES, else nvidia-smi's)]
#   [GRID_PACK=1 (runs per process, apps.train_pack)] [GRID_ITERATIONS=2000]
#   [GRID_ARGS="--eval-every 250 --save-every 100" (empty: no flags)] [GRID_OUT=runs/grid_quadruped] [GRID_CACHE_OUT=1]
#   [GRID_EXPERIMENT_ARGS="--no-interleave-updates" (more apps.experiment flags)]
#   [GRID_MPS_OF=OTHER_GRID_OUT (join that detached grid's MPS daemon, below)]
#   [GRID_STOP=1 (stop the detached grid now)] [GRID_ISB_OUT=1 (the runs' ISB snapshots back: grid_isb.tgz)]
#   [GPU_CACHE_DIR=DIR] [GRID_FERRY_IN=DIR] [GRID_FERRY_OUT=1] [GRID_FERRY_WORK=/tmp/gpu/ferry]
#   tools/gpu/gpu_grid.sh SECONDS
# To the next machine (tools/ferry.py): GRID_FERRY_OUT=1 sends the unfinished runs' checkpoints back as
# ferry_*.tar parts of 15 MiB, as many as this call can still bring back (a quadruped pack of 4 is ~14 parts: the
# rest follow with `python -m tools.ferry out GRID $OUT` in short calls, 4 each); GRID_FERRY_IN=DIR
# unpacks parts carried there (tools/ferry.py sort, then one call per folder).
# Device calls: tools/gpu/gpu_bundle.sh prints the bundle's calls (the cache, .gpu/cache from
# tools/gpu/warp_aot_cache.py, travels with the first); the last one sources the install, then e.g.
#    GPU_CACHE_DIR=/tmp/gpu/cache GRID_SEEDS=0 GRID_PACK=4 tools/gpu/gpu_grid.sh 520     then the same on the warm
# machine, without the install.
# GRID_DETACH=TOTAL: the grid runs on between calls, in a process session of its own (setsid: the device tool
# ends a call's processes when it returns, except those), for at most TOTAL seconds from its start; each call
# waits for it up to SECONDS, prints what it logged since the last call and brings back what it wrote so far. The
# same command again attaches to it (state in GRID_OUT.detached/); make that call at once: the device tool gives
# an idle machine back ~30 s after a call ends, and the detached grid ends with it (2026-12-23: a pack of 5 lost
# at iteration 643 of 2000 while its numbers were read between two calls; read them during the next call). So a
# lease starts the grid once, instead of once per call (~40 s each for a quadruped pack), and a run never stops
# between calls. A grid that ended is not started again by a later call with GRID_DETACH (remove
# GRID_OUT.detached/ for a new one); one that vanished without its exit status (the machine ended it) is started
# again and resumes from its checkpoints. A call whose
# grid command (runs, flags, GRID_DETACH) differs from the detached grid's is refused, as is a plain call while
# it runs; its leader's pid counts as alive only with the start time recorded for it (a reused pid does not).
# GRID_STOP=1, with the detached grid's command: stop it now instead of at its GRID_DETACH limit (SIGTERM to the
# grid, which every run answers by finishing its iteration and checkpointing), wait for its end, then bring back as
# usual; with GRID_FERRY_OUT=1 the stopped runs' checkpoints come back for the next machine. It never starts one.
# GRID_MPS_OF=OTHER: two grids side by side on one GPU (a quadruped run and the drone grid): this grid's runs start
# as clients of the MPS daemon of the detached grid whose GRID_OUT is OTHER (the pipe directory its log names),
# instead of a daemon of their own (two daemons' servers would take turns on the GPU). Start OTHER first; its
# daemon quits only after every client, these runs included, so OTHER's exit status waits for this grid's end.
# Back in $OUT: grid_runs.tgz (config.json, metrics.jsonl and provenance.jsonl of every run; `python -m
# tools.keep_runs grid_runs.tgz docs/data/GRID` keeps the finished ones, then python -m apps.report on that folder;
# WARP_ISB_COMMIT=SHA in the call's environment names the carried tree's commit in provenance.jsonl), grid_logs.tgz
# (the runs' train.log), the experiment's stdout below;
# with GRID_POLICIES_OUT=1 also grid_policies.tgz.partNN, every run's policy alone (tools.policies: ~2 MB a
# quadruped run; here `cat grid_policies.tgz.part* | tar xz -C .gpu/policies` gives runs that apps.play,
# apps.export and apps.probe.quadruped --policy take).
set -u
budget=${1:-450}
source "$(dirname "$0")/gpu_env.sh"
task=${GRID_TASK:-quadruped}
methods=${GRID_METHODS:-none random obs cl}
seeds=${GRID_SEEDS:-0}
grid=${GRID_OUT:-runs/grid_$task}
if [ -n "${GRID_RUNS:-}" ]; then
  selection="--runs $GRID_RUNS"; n_runs=$(wc -w <<< "$GRID_RUNS"); methods="named runs"; seeds=$GRID_RUNS
else
  selection="--methods $methods --seeds $seeds"; n_runs=$(( $(wc -w <<< "$methods") * $(wc -w <<< "$seeds") ))
fi
state=$grid.detached
# a machine of several GPUs: the processes (packs) spread over all of them (those CUDA_VISIBLE_DEVICES names, where
# set), as nvidia-smi numbers them; a detached grid keeps the GPUs it was started with (its command names them)
if [ -z "${GRID_GPUS+set}" ] && [ "${GRID_DEVICE:-cuda:0}" = cuda:0 ]; then
  if [ -n "${GRID_DETACH:-}" ] && [ -f "$state/gpus" ]; then
    GRID_GPUS=$(cat "$state/gpus")
  elif [ -n "${CUDA_VISIBLE_DEVICES:-}" ]; then
    visible=$(tr ',' ' ' <<< "$CUDA_VISIBLE_DEVICES")
    if [ "$(wc -w <<< "$visible")" -gt 1 ]; then GRID_GPUS=$visible; fi
  else
    n_gpus=$(nvidia-smi -L 2> /dev/null | grep -c '^GPU')
    if [ "$n_gpus" -gt 1 ]; then GRID_GPUS=$(seq -s ' ' 0 $((n_gpus - 1))); fi
  fi
fi
mps=--mps
command -v nvidia-cuda-mps-control > /dev/null || { mps=; echo "MPS: no nvidia-cuda-mps-control, runs take turns"; }
if [ -n "${GRID_MPS_OF:-}" ]; then mps=; fi  # the runs join that grid's daemon (join_mps, where they start)
join_mps() {  # GRID_MPS_OF's daemon for the runs this call starts; none running: a one-line error
  [ -n "${GRID_MPS_OF:-}" ] || return 0
  local pipe
  pipe=$(sed -n 's/^MPS daemon: pipe directory \([^ ]*\)$/\1/p' "$GRID_MPS_OF.detached/log" 2> /dev/null | tail -1)
  if [ -z "$pipe" ] || [ ! -d "$pipe" ]; then
    echo "grid: GRID_MPS_OF=$GRID_MPS_OF: no MPS daemon of that detached grid runs (start it first)"; exit 1
  fi
  export CUDA_MPS_PIPE_DIRECTORY=$pipe
  echo "grid: the runs join the MPS daemon of $GRID_MPS_OF ($pipe)"
}
echo "grid: $task, methods [$methods], seeds [$seeds], ${GRID_PARALLEL:-$n_runs} at a time" \
  "${GRID_GPUS:+on GPUs [$GRID_GPUS] }${budget}s, into $grid"
# shellcheck disable=SC2086  # word lists
experiment=(python -m apps.experiment --task "$task" $selection --iterations "${GRID_ITERATIONS:-2000}"
  --parallel "${GRID_PARALLEL:-$n_runs}" --pack "${GRID_PACK:-1}" ${GRID_GPUS:+--gpus $GRID_GPUS} $mps
  ${GRID_EXPERIMENT_ARGS:-} --out "$grid" --
  --device "${GRID_DEVICE:-cuda:0}" --no-progress ${GRID_ARGS---eval-every 250 --save-every 100})
detached_command="${experiment[*]} ${GRID_DETACH:-}"  # what a detached grid is started with and attached by
started_at() { sed 's/.*) //' "/proc/$1/stat" 2> /dev/null | cut -d' ' -f20; }  # its start, ticks after boot
# alive: the leader of the detached grid runs, and its pid was not reused (the start time recorded beside it)
alive() {
  [ ! -f "$state/rc" ] && [ -s "$state/pid" ] && kill -0 "$(cat "$state/pid")" 2> /dev/null &&
    { [ ! -s "$state/pid_start" ] || [ "$(started_at "$(cat "$state/pid")")" = "$(cat "$state/pid_start")" ]; }
}
if [ "${GRID_STOP:-0}" = 1 ] && [ -z "${GRID_DETACH:-}" ]; then
  echo "grid: GRID_STOP=1 stops a detached grid: call it with that grid's command and GRID_DETACH"; exit 1
fi
if [ -n "${GRID_FERRY_IN:-}" ] && ! alive; then python -m tools.ferry in "$grid" "$GRID_FERRY_IN" || exit 1; fi
if [ -z "${GRID_DETACH:-}" ] && alive; then
  echo "grid: a detached grid trains into $grid (pid $(cat "$state/pid")); call with GRID_DETACH to attach"
  exit 1
elif [ -z "${GRID_DETACH:-}" ]; then
  join_mps
  timeout -k 40 "$budget" "${experiment[@]}"
  rc=$?
elif alive || [ -f "$state/rc" ]; then
  if [ "$(cat "$state/command" 2> /dev/null)" != "$detached_command" ]; then
    echo "grid: the detached grid in $state was started with another command: $(cat "$state/command" 2> /dev/null)"
    exit 1
  fi
  echo "grid: detached grid of $(cat "$state/started") found, waiting up to ${budget}s"
elif [ "${GRID_STOP:-0}" = 1 ]; then
  echo "grid: GRID_STOP=1: no detached grid trains into $grid; nothing started"
else
  join_mps
  if [ -f "$state/pid" ]; then echo "grid: the detached grid vanished without an exit status; starting it again"; fi
  mkdir -p "$state" && rm -f "$state/rc" "$state/pid" "$state/pid_start" && touch "$state/log" &&
    date -u +%T > "$state/started" && echo "$detached_command" > "$state/command" &&
    echo "${GRID_GPUS:-}" > "$state/gpus"
  [ -f "$state/printed" ] || echo 0 > "$state/printed"  # a restarted grid's log goes on after the vanished one's
  # the session's leader writes its pid, and the grid's exit status where a later call finds them
  setsid bash -c 'echo $$ > "$1/pid"; "${@:2}"; echo $? > "$1/rc"' _ "$state" timeout -k 40 "$GRID_DETACH" \
    "${experiment[@]}" >> "$state/log" 2>&1 < /dev/null &
  for _ in $(seq 100); do [ -s "$state/pid" ] && break; sleep 0.1; done
  started_at "$(cat "$state/pid" 2> /dev/null)" > "$state/pid_start"
  echo "grid: detached (pid $(cat "$state/pid" 2> /dev/null)), at most ${GRID_DETACH}s; waiting up to ${budget}s"
fi
if [ -n "${GRID_DETACH:-}" ]; then
  if [ "${GRID_STOP:-0}" = 1 ] && alive; then  # the leader's child is timeout, which hands SIGTERM to the grid
    echo "grid: stopping the detached grid (SIGTERM: every run checkpoints)"
    pkill -TERM -P "$(cat "$state/pid")"
  fi
  while alive && [ "$SECONDS" -lt "$budget" ]; do sleep 2; done
  if [ -f "$state/log" ]; then  # (none: a GRID_STOP call found no grid)
    printed=$(cat "$state/printed") lines=$(wc -l < "$state/log")  # the log's whole lines since the last call
    if [ "$lines" -gt "$printed" ]; then sed -n "$((printed + 1)),${lines}p" "$state/log"; fi
    echo "$lines" > "$state/printed"
  fi
  if alive; then rc=running; else rc=$(cat "$state/rc" 2> /dev/null || echo lost); fi
fi
case $rc in 0) echo "grid: every run finished" ;; 124|137) echo "grid: stopped at the time limit" ;;
  143) echo "grid: stopped by SIGTERM (GRID_STOP, or another SIGTERM to the grid)" ;;
  running) echo "grid: still running (detached), $SECONDS s into this call; call again at once (an idle machine goes" \
    "back ~30 s after a call, the grid with it)" ;; *) echo "grid: rc $rc" ;; esac
python - "$grid" <<'PY'
import sys
from pathlib import Path
from learn.io import read_metrics
from statistics import median
for run in sorted(p.parent for p in Path(sys.argv[1]).glob("*/config.json")):
    recs = read_metrics(run / "metrics.jsonl")
    ev = [r for r in recs if "eval/return" in r]
    last = f" eval@{ev[-1]['iteration']} {ev[-1]['eval/return']:.2f}" if ev else ""
    tail = recs[-50:]  # the last 50 iterations' medians (in a pack the rollout is the whole pack's)
    keys = ("time/rollout_s", "time/collect_s", "time/update_s", "buffer/select_s", "buffer/kmeans_iterations")
    logged = {k: [r[k] for r in tail if k in r] for k in keys}  # (a run logs kmeans_iterations once it selects)
    times = "".join(f" {k.split('/')[1]} {median(v):.3g}" for k, v in logged.items() if v)
    print(f"{run.name}: iteration {recs[-1]['iteration'] if recs else 0}{last}{times}")
PY
bring_back() {  # tarball $1 of the files under the grid folder matching the patterns $2...; none: no tarball
  local name=$1; shift
  local files; files=$(cd "$(dirname "$grid")" 2>/dev/null && for p in "$@"; do ls -d "$(basename "$grid")"/$p 2>/dev/null; done)
  if [ -z "$files" ]; then echo "$name: nothing to bring back"; return; fi
  # shellcheck disable=SC2086  # a word list of paths without spaces (run names)
  tar czf "$out/$name" -C "$(dirname "$grid")" $files
}
bring_back grid_runs.tgz "*/config.json" "*/metrics.jsonl" "*/provenance.jsonl"
bring_back grid_logs.tgz "*/train.log" packs
if [ "${GRID_ISB_OUT:-0}" = 1 ]; then bring_back grid_isb.tgz "*/isb/iter_*.npz"; fi  # for apps.report --maps
if [ "${GRID_CACHE_OUT:-0}" = 1 ]; then gpu_cache_out; fi
if [ "${GRID_POLICIES_OUT:-0}" = 1 ]; then  # every run's policy alone (tools.policies), in parts of <= 15 MiB
  mkdir -p /tmp/gpu && python -m tools.policies "$grid" /tmp/gpu/grid_policies.tgz &&
    split -b 15M -d /tmp/gpu/grid_policies.tgz "$out/grid_policies.tgz.part"
fi
if [ "${GRID_FERRY_OUT:-0}" = 1 ] && [ "$rc" = running ]; then
  echo "ferry: not while the detached grid writes its checkpoints; in a call after it ended"
elif [ "${GRID_FERRY_OUT:-0}" = 1 ]; then  # as many parts as fit beside $out's files; the rest in later calls
  python -m tools.ferry out "$grid" "$out" --work "${GRID_FERRY_WORK:-/tmp/gpu/ferry}"
fi
echo "gpu_grid done after $SECONDS s"
