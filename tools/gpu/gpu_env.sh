# Sourced by the device scripts (gpu_ladder.sh, gpu_grid.sh, gpu_grid_bench.sh) on the GPU machine, after the
# bundle's install (../shared/gpu/README.md): the environment every run needs, and the kernel cache in and out.
#   out            where results go ($OUT of the device call, /tmp/out elsewhere)
#   WARP_CACHE_PATH  Warp's kernel cache in /tmp/gpu/warp-cache (it outlives a call while the machine stays warm)
#   PYTHONPATH     the bundle's /tmp/gpu/gpusite, also when a later call forgot it
#   WARP_ISB_ANYMAL_URDF  the carried URDF without <visual> (it travels with the bundle's last part only)
# GPU_CACHE_DIR=DIR (or LADDER_CACHE_DIR) restores DIR/warp_cache.txz.part* first: an earlier machine's cache
# (gpu_cache_out below) or one built on a CPU (tools/gpu/warp_aot_cache.py); it skips minutes of first compile.
out=${OUT:-/tmp/out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/gpu/warp-cache}
mkdir -p "$WARP_CACHE_PATH"
if [ -d /tmp/gpu/gpusite ]; then
  case ":${PYTHONPATH:-}:" in *:/tmp/gpu/gpusite:*) ;; *) export PYTHONPATH=/tmp/gpu/gpusite${PYTHONPATH:+:$PYTHONPATH} ;; esac
fi
if [ -z "${WARP_ISB_ANYMAL_URDF:-}" ]; then
  for f in .gpu/?/anymal.urdf; do [ -f "$f" ] && mkdir -p /tmp/gpu && cp "$f" /tmp/gpu/anymal.urdf; done
  if [ -f /tmp/gpu/anymal.urdf ]; then export WARP_ISB_ANYMAL_URDF=/tmp/gpu/anymal.urdf; fi
fi
cache_in=${GPU_CACHE_DIR:-${LADDER_CACHE_DIR:-}}
if [ -n "$cache_in" ] && ls "$cache_in"/warp_cache.txz.part* >/dev/null 2>&1; then
  cat "$cache_in"/warp_cache.txz.part* | tar xJ -C "$WARP_CACHE_PATH" &&
    echo "warp cache: restored $(du -sh "$WARP_CACHE_PATH" | cut -f1) from $cache_in"
fi
nvidia-smi -L 2>/dev/null || echo "nvidia-smi: no GPU"

gpu_cache_out() {  # Warp's kernel cache into $out as warp_cache.txz.part* (<= 2 parts of 15 MB: 2 of a call's 8 files)
  mkdir -p /tmp/gpu && rm -f /tmp/gpu/warp_cache.txz
  if ! tar cJf /tmp/gpu/warp_cache.txz -C "$WARP_CACHE_PATH" --exclude='*.cu' --exclude='*.o' .; then
    echo "warp cache: packing failed, nothing brought back"; return
  fi
  local size; size=$(stat -c %s /tmp/gpu/warp_cache.txz)
  if [ "$size" -le 31457280 ]; then
    split -b 15M -d /tmp/gpu/warp_cache.txz "$out/warp_cache.txz.part" && echo "warp cache: $size bytes back in $out"
  else echo "warp cache: $size bytes, too big to bring back"
  fi
}
