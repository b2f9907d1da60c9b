#!/usr/bin/env bash
# Builds what the GPU machine needs carried (../shared/gpu/README.md), in the ignored folder .gpu/:
# - the package bundle (.gpu/a/part00, .gpu/b/part01, .gpu/b/install-on-device.sh): Warp, Newton, MuJoCo (Warp)
#   plus the train apps' pure-Python dependencies the machine lacks (tyro and what it needs; the machine's own
#   typing_extensions may be older than typeguard's >= 4.14);
# - .gpu/b/anymal.urdf: example-robot-data's ANYmal C without <visual> (sim/quadruped/anymal.py, via $WARP_ISB_ANYMAL_URDF).
# make-bundle.sh reuses an unchanged bundle and deletes .gpu/ when it rebuilds, so the URDF is written after it.
#   scripts/gpu_bundle.sh        (then scripts/gpu_ladder.sh on the device; its header has the calls)
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
../shared/gpu/make-bundle.sh tyro==1.0.17 docstring_parser==0.18.0 typeguard==4.7.0 typing_extensions==4.16.0
${PYTHON:-.venv/bin/python} - <<'PY'
import shutil, tempfile
from sim.quadruped.anymal import anymal_urdf_path, urdf_without_visuals
shutil.copy(urdf_without_visuals(anymal_urdf_path(), tempfile.mkdtemp()), ".gpu/b/anymal.urdf")
PY
grep -c "<visual" .gpu/b/anymal.urdf >/dev/null && { echo "anymal.urdf still has <visual>"; exit 1; }
ls -l .gpu/a .gpu/b
