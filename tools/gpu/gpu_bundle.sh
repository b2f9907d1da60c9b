#!/usr/bin/env bash
# Builds what the GPU machine needs carried (../shared/gpu/README.md), in the ignored folder .gpu/:
# - the package bundle: Warp, Newton, MuJoCo (Warp) plus the train apps' pure-Python dependencies the machine
#   lacks (tyro and what it needs; the machine's own typing_extensions may be older than typeguard's >= 4.14);
# - anymal.urdf beside the bundle's last part: example-robot-data's ANYmal C without <visual>
#   (sim/quadruped/anymal.py, via $WARP_ISB_ANYMAL_URDF).
# make-bundle.sh reuses an unchanged bundle and deletes .gpu/ when it rebuilds, so the URDF is written after it.
# A device call carries 64 MiB including the working tree: once docs/data grew, the tree (~21 MiB in 2026-12) and
# one of make-bundle's halves (~54 MiB) no longer fit together, so the bundle (~108 MiB) is cut again into parts
# that fit beside the tree and the call's other files (6 MiB: the Warp cache of .gpu/cache, 1.5 MiB, travels with
# the first part): .gpu/a/part00, .gpu/b/part01, ... (one call each: cp .gpu/?/part* /tmp/gpu/), the last folder
# also holding install.sh (source it in the last part's call: it joins /tmp/gpu/part* in order) and anymal.urdf.
# Re-run it whenever the tree grew: a call whose tree and carry pass 64 MiB is refused before any machine starts.
#   tools/gpu/gpu_bundle.sh        (then tools/gpu/gpu_grid.sh on the device; its header has the calls)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
if [ -d .gpu/orig ]; then  # make-bundle.sh's own halves, kept from the last cut: it then finds them up to date
  rm -rf .gpu/a .gpu/b .gpu/c .gpu/d .gpu/e && mkdir -p .gpu/a .gpu/b
  cp .gpu/orig/part00 .gpu/a/ && cp .gpu/orig/part01 .gpu/b/
fi
../shared/gpu/make-bundle.sh tyro==1.0.17 docstring_parser==0.18.0 typeguard==4.7.0 typing_extensions==4.16.0
# re-cut the bundle into parts that fit a call beside the tree (6 MiB spare for the call's other files)
tree=$(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1)
room=$(( 64 * 1048576 - tree - 6 * 1048576 ))
[ "$room" -gt 1048576 ] || { echo "the tree ($tree bytes) leaves no room for the bundle in a call"; exit 1; }
rm -rf .gpu/parts .gpu/orig && mkdir .gpu/parts .gpu/orig
cp .gpu/a/part00 .gpu/b/part01 .gpu/orig/
# as few parts as fit, of even size (no small last part costing a call of its own)
bundle=$(cat .gpu/orig/part00 .gpu/orig/part01 | wc -c)
n_parts=$(( (bundle + room - 1) / room ))
part=$(( (bundle + n_parts - 1) / n_parts ))
cat .gpu/orig/part00 .gpu/orig/part01 | split -b "$part" -d - .gpu/parts/part
[ "$(find .gpu/parts -type f | wc -l)" -le 5 ] || { echo "more than 5 parts: shrink the tree"; exit 1; }
rm -rf .gpu/a .gpu/b .gpu/c .gpu/d .gpu/e .gpu/stamp.cut
letters=(a b c d e)
n=0
for f in .gpu/parts/part*; do
  mkdir -p ".gpu/${letters[$n]}" && mv "$f" ".gpu/${letters[$n]}/"
  n=$((n + 1))
done
rmdir .gpu/parts
cat .gpu/?/part* | xz -t || { echo "the re-cut bundle does not join"; exit 1; }
last=.gpu/${letters[$((n - 1))]}
cat > "$last/install.sh" <<'SH'
# source on the GPU machine in the repo root, in the call that carries the bundle's last part: joins the parts
# (the earlier calls copied theirs to /tmp/gpu) and puts the packages on PYTHONPATH; a warm machine keeps them.
if [ ! -d /tmp/gpu/gpusite/warp ]; then
  mkdir -p /tmp/gpu && cp .gpu/?/part* /tmp/gpu/ &&
    cat /tmp/gpu/part* | xz -d | tar -x -C /tmp/gpu && rm -f /tmp/gpu/part*
fi
export PYTHONPATH=/tmp/gpu/gpusite${PYTHONPATH:+:$PYTHONPATH}
SH
${PYTHON:-.venv/bin/python} - "$last/anymal.urdf" <<'PY'
import shutil, sys, tempfile
from sim.quadruped.anymal import anymal_urdf_path, urdf_without_visuals
shutil.copy(urdf_without_visuals(anymal_urdf_path(), tempfile.mkdtemp()), sys.argv[1])
PY
grep -c "<visual" "$last/anymal.urdf" >/dev/null && { echo "anymal.urdf still has <visual>"; exit 1; }
echo "tree $tree bytes; $n parts of <= $part bytes; device calls, one per part, then the job:"
for ((i = 0; i < n - 1; i++)); do
  echo "  carry [\".gpu/${letters[$i]}\"]: mkdir -p /tmp/gpu && cp .gpu/${letters[$i]}/part* /tmp/gpu/"
done
echo "  carry [\"$last\"]: source $last/install.sh && ..."
