#!/usr/bin/env bash
# The quadruped ladder, three 1024-env training runs side by side on one GPU, from easy to the paper's task:
#   a  runs/ladder_a_flat          flat ground only (--env.terrain.types flat), 300 iterations, validation every 100
#   b  runs/ladder_b_curriculum    the full terrain with --env.spawn curriculum, 1000 iterations, validation every 250
#   c  runs/ladder_c_paper         the paper's protocol (defaults), 2000 iterations, validation every 250
#   s  runs/ladder_s_flat_std05    rung a with --ppo.init-std 0.5 (on the CPU the deviation that learns), 300
# then the stand-still reference on rung a's task (apps.play --stand-still; once per run dir, cached there).
# Run on the device machine after the bundle is installed (../shared/gpu/README.md); resumable: call it again on
# the same machine and every run continues from its checkpoint (a finished rung is skipped).
#   [LADDER_RUNGS="a b c s"] [LADDER_ARGS="..."] [QUAD_DEVICE=cuda:0] tools/gpu/gpu_ladder.sh SECONDS
# Device calls (after tools/gpu/gpu_bundle.sh and tools/gpu/warp_aot_cache.py here, see below):
# 1. carry [".gpu/a", ".gpu/cache"]: mkdir -p /tmp/gpu && cp .gpu/a/part* /tmp/gpu/ && cp -r .gpu/cache /tmp/gpu/
# 2. at once, the bundle's middle parts as gpu_bundle.sh prints them (carry [".gpu/b"]: cp .gpu/b/part* /tmp/gpu/)
# 3. at once, carry [".gpu/c"] (its last part): source .gpu/c/install.sh &&
#    LADDER_CACHE_DIR=/tmp/gpu/cache LADDER_CACHE_OUT=1 LADDER_MPS=1 tools/gpu/gpu_ladder.sh 450
# 4+. same warm machine, carry [] (or [".gpu/seed"]): LADDER_MPS=1 tools/gpu/gpu_ladder.sh 480
# (tools/gpu/gpu_env.sh, sourced below, puts the bundle on PYTHONPATH and copies the carried URDF to /tmp/gpu.)
# LADDER_ARGS: extra train_quadruped flags for every rung; QUAD_DEVICE: e.g. cpu for a local smoke test.
# Runs stop after SECONDS; the whole script ends within SECONDS + 100 s (the stand-still run is most of the 100).
# Results go to $OUT (a device call brings back 8 files: run at most two rungs per call when checkpoints come back;
# stdout is short): <rung>_metrics.jsonl, <rung>_checkpoint.pt (the rungs in LADDER_RUNGS), ladder_logs.tgz
# (runs/<rung>.log, appended per call), ladder_configs.json ({rung: config}), ladder_a_standstill.txt.
# LADDER_KEEP="b c": the rungs whose checkpoints come back (default LADDER_RUNGS).
# LADDER_MPS=1 runs the rungs under a CUDA MPS daemon (H100: two runs ~133k env-steps/s together, one ~74k).
# LADDER_SEED_DIR=DIR starts a rung that has no run directory from DIR/<rung>_checkpoint.pt,
# DIR/<rung>_metrics.jsonl and DIR/<rung>_config.json (from ladder_configs.json): what an earlier session brought
# back. Keep them in .gpu/seed/ here (ignored) and carry [".gpu/seed"] in call 3 with LADDER_SEED_DIR=.gpu/seed
# (with a bundle part the working tree would pass the 64 MiB a call may carry).
# LADDER_CACHE_OUT=1 brings Warp's kernel cache back as warp_cache.txz.partNN (two of the 8 files); a later machine
# restores it with LADDER_CACHE_DIR=DIR and skips most of the first compile. tools/gpu/warp_aot_cache.py builds such
# a cache on the CPU (~1.5 MB, into .gpu/cache/warp_cache.txz.part00: small enough to travel with .gpu/a).
set -u
budget=${1:-240}
deadline=$((SECONDS + budget + 100))
mkdir -p runs
source "$(dirname "$0")/gpu_env.sh"  # out, WARP_CACHE_PATH, PYTHONPATH, the URDF, LADDER_CACHE_DIR in
echo "budget ${budget}s, WARP_ISB_ANYMAL_URDF=${WARP_ISB_ANYMAL_URDF:-<package>}, LADDER_ARGS=${LADDER_ARGS:-}"

names=(ladder_a_flat ladder_b_curriculum ladder_c_paper ladder_s_flat_std05)
iters=(300 1000 2000 300)
# validation (240 robots x 1000 steps) costs ~40 training iterations: every 100 on the short rung, 250 on the long
flags=("--env.terrain.types flat --eval-every 100" "--env.spawn curriculum --eval-every 250" "--eval-every 250"
       "--env.terrain.types flat --eval-every 100 --ppo.init-std 0.5")

last_iteration() {  # iteration of the last complete record of $1/metrics.jsonl (0 when none)
  python - "$1/metrics.jsonl" <<'EOF' 2>/dev/null || echo 0
import json, sys
it = 0
try:
    for line in open(sys.argv[1]):
        try:
            it = json.loads(line).get("iteration", it)
        except ValueError:
            pass
except OSError:
    pass
print(it)
EOF
}

if [ "${LADDER_MPS:-0}" = 1 ]; then  # the runs under one CUDA MPS daemon (kept running while the machine stays warm)
  export CUDA_MPS_PIPE_DIRECTORY=/tmp/gpu/mps/pipe CUDA_MPS_LOG_DIRECTORY=/tmp/gpu/mps/log
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  if [ -S "$CUDA_MPS_PIPE_DIRECTORY/control" ]; then echo "MPS: daemon already running"
  elif nvidia-cuda-mps-control -d; then echo "MPS: daemon started"
  else echo "MPS: daemon did not start, running without"; unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
  fi
  # a Warp kernel captured in a CUDA graph and replayed under the daemon, before minutes of compile depend on it
  # (from a file: Warp reads a kernel's source)
  cat > /tmp/gpu/mps_check.py <<'EOF'
import warp as wp
@wp.kernel
def add_one(a: wp.array(dtype=float)):
    a[wp.tid()] += 1.0
wp.init()
a = wp.zeros(1024, device="cuda:0")
with wp.ScopedCapture(device="cuda:0") as capture:
    wp.launch(add_one, dim=1024, inputs=[a], device="cuda:0")
wp.capture_launch(capture.graph)
wp.synchronize()
assert float(a.numpy().sum()) == 1024.0
print("MPS: Warp graph replay ok")
EOF
  if [ -n "${CUDA_MPS_PIPE_DIRECTORY:-}" ] && ! timeout 120 python /tmp/gpu/mps_check.py; then
    echo "MPS: Warp check failed, running without"; echo quit | nvidia-cuda-mps-control
    unset CUDA_MPS_PIPE_DIRECTORY CUDA_MPS_LOG_DIRECTORY
  fi
fi
if [ -n "${LADDER_SEED_DIR:-}" ]; then  # carried checkpoints of an earlier session: <name>_checkpoint.pt, _metrics.jsonl
  for name in "${names[@]}"; do
    if [ ! -f "runs/$name/checkpoint.pt" ] && [ -f "$LADDER_SEED_DIR/${name}_checkpoint.pt" ]; then
      mkdir -p "runs/$name"
      cp "$LADDER_SEED_DIR/${name}_checkpoint.pt" "runs/$name/checkpoint.pt"
      cp "$LADDER_SEED_DIR/${name}_metrics.jsonl" "runs/$name/metrics.jsonl" 2>/dev/null
      cp "$LADDER_SEED_DIR/${name}_config.json" "runs/$name/config.json" 2>/dev/null  # --resume reads it
      echo "$name: seeded from $LADDER_SEED_DIR"
    fi
  done
fi

declare -A pids=()
for i in "${!names[@]}"; do
  name=${names[$i]} dir=runs/${names[$i]}
  case " ${LADDER_RUNGS:-a b c s} " in *" ${name:7:1} "*) ;; *) echo "$name: not in LADDER_RUNGS, skipped"; continue ;; esac
  done_it=$(last_iteration "$dir")
  if [ -f "$dir/checkpoint.pt" ] && [ "$done_it" -ge "${iters[$i]}" ]; then
    echo "$name: finished ($done_it/${iters[$i]} iterations), skipped"; continue
  fi
  echo "$name: $([ -f "$dir/checkpoint.pt" ] && echo "resuming from its checkpoint (metrics reach iteration $done_it)" || echo starting) (${iters[$i]} iterations)"
  echo "=== $(date -u +%FT%TZ) ${budget}s: ${flags[$i]} ${LADDER_ARGS:-}" >> "runs/$name.log"
  # shellcheck disable=SC2086  # the flags are word lists
  ITERATIONS=${iters[$i]} SAVE_EVERY=10 tools/gpu/quadruped_gpu_run.sh "$budget" "$dir" ${flags[$i]} ${LADDER_ARGS:-} \
    >> "runs/$name.log" 2>&1 &
  pids[$name]=$!
done
for name in "${names[@]}"; do
  [ -n "${pids[$name]:-}" ] || continue
  wait "${pids[$name]}"; rc=$?
  case $rc in
    0) echo "$name: finished (rc 0)" ;;
    124|137) echo "$name: stopped at the time limit (rc $rc)" ;;
    *) echo "$name: FAILED (rc $rc); its log ends:"; tail -8 "runs/$name.log" | cut -c1-300 ;;
  esac
done
echo "runs over after $SECONDS s"

for name in "${names[@]}"; do
  dir=runs/$name
  cp "$dir/metrics.jsonl" "$out/${name}_metrics.jsonl" 2>/dev/null
  echo "$name last: $(tail -1 "$dir/metrics.jsonl" 2>/dev/null | cut -c1-300)"
  python - "$dir/metrics.jsonl" <<'EOF'
import json, sys
recs = []
try:
    for line in open(sys.argv[1]):
        try:
            recs.append(json.loads(line))
        except ValueError:
            pass
except OSError:
    pass
if not recs:
    print("  (no metrics)")
    sys.exit()
last = recs[-1]
def f(key):  # the newest value of key (not every iteration ends an episode), @iteration when older
    r = next((r for r in reversed(recs) if isinstance(r.get(key), (int, float))), None)
    if r is None:
        return "-"
    return f"{r[key]:.4g}" + ("" if r is last else f"@{r.get('iteration')}")
ev = next((r for r in reversed(recs) if "eval/return" in r), {})
parts = [f"iteration={last.get('iteration')}", f"env_steps={last.get('env_steps')}",
         f"ep_len={f('train/episode_length')}", f"ep_return={f('train/episode_return')}",
         f"steps/s={f('time/steps_per_s')}"]
if any("env/terrain_level" in r for r in recs):
    parts.append(f"terrain_level={f('env/terrain_level')}")
if ev:
    g = lambda r, k: f"{r[k]:.4g}" if isinstance(r.get(k), (int, float)) else "-"
    parts.append(f"eval@{ev.get('iteration')}: return={g(ev, 'eval/return')} easy={g(ev, 'eval/return_easy')} "
                 f"hard={g(ev, 'eval/return_hard')} ep_len={g(ev, 'eval/episode_length')}")
print("  " + " ".join(parts))
EOF
done

# the checkpoints of the rungs that ran (a later session resumes them: LADDER_SEED_DIR)
for name in "${names[@]}"; do
  case " ${LADDER_KEEP:-${LADDER_RUNGS:-a b c s}} " in *" ${name:7:1} "*) ;; *) continue ;; esac
  cp "runs/$name/checkpoint.pt" "$out/${name}_checkpoint.pt" 2>/dev/null
done

# the logs in one tarball and the configs in one file (a call brings back at most 8 files from $OUT)
tar czf "$out/ladder_logs.tgz" runs/ladder_*.log 2>/dev/null

python - "$out/ladder_configs.json" "${names[@]}" <<'EOF'
import json, sys
configs = {}
for name in sys.argv[2:]:
    try:
        configs[name] = json.load(open(f"runs/{name}/config.json"))
    except (OSError, ValueError):
        pass
json.dump(configs, open(sys.argv[1], "w"), indent=1)
EOF

# the stand-still reference on rung a's task (zero actions: depends on the task only, so once per run dir)
a=runs/ladder_a_flat
if [ -s "$a/standstill.txt" ]; then
  cp "$a/standstill.txt" "$out/ladder_a_standstill.txt"; echo "stand-still (cached): $(tail -1 "$a/standstill.txt")"
elif [ -f "$a/checkpoint.pt" ] || [ -f "$a/checkpoint.prev.pt" ]; then
  left=$((deadline - SECONDS - 5)); [ "$left" -gt 90 ] && left=90
  if [ "$left" -ge 20 ]; then
    timeout -k 5 "$left" python -m apps.play "$a" --episodes 60 --stand-still --device "${QUAD_DEVICE:-cuda:0}" \
      > "$out/ladder_a_standstill.txt" 2>&1; rc=$?
    echo "stand-still (rc $rc, ${left}s limit): $(tail -1 "$out/ladder_a_standstill.txt" | cut -c1-300)"
    if [ $rc -eq 0 ]; then grep -E '^return=' "$out/ladder_a_standstill.txt" > "$a/standstill.txt"; fi
  else
    echo "stand-still: skipped, only ${left}s left"
  fi
else
  echo "stand-still: skipped, $a has no checkpoint yet"
fi
if [ "${LADDER_CACHE_OUT:-0}" = 1 ]; then gpu_cache_out; fi  # the kernel cache back (LADDER_CACHE_DIR next time)
echo "ladder done after $SECONDS s"
