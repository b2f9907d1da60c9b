"""tools/gpu/gpu_grid_bench.sh: the grid benchmark's parts spread over device calls, each call going on where the
last one stopped."""

import os
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # shell script runs


def test_gpu_grid_bench_script_goes_on_where_the_last_call_stopped(tmp_path):
    """tools/gpu/gpu_grid_bench.sh with a stand-in python that only writes its --out JSON: the first call measures
    the parts that fit its budget (1 s, and a part takes 2: just the first), the second skips what the first
    measured and runs the rest, with the train flags after the part's own."""
    root = Path(__file__).resolve().parents[2]
    shim = tmp_path / "bin"
    shim.mkdir()
    (shim / "python").write_text(
        '#!/bin/bash\necho "ran $*"\n'
        'for a in "$@"; do [ "$prev" = --out ] && echo "{}" > "$a"; prev=$a; done\nsleep 2\n'
    )
    (shim / "python").chmod(0o755)
    (shim / "nvidia-cuda-mps-control").write_text("#!/bin/bash\nexit 0\n")  # the machine has MPS
    (shim / "nvidia-cuda-mps-control").chmod(0o755)
    env = {
        **os.environ,
        "OUT": str(tmp_path / "out"),
        "BENCH_DONE_DIR": str(tmp_path / "done"),
        "BENCH_PARTS": "single dpack dmps",
        "BENCH_TRAIN_ARGS": "--ppo.cuda-graph --rollout-graph",
        "BENCH_TAG": "_graph",
        "WARP_CACHE_PATH": str(tmp_path / "cache"),
        "PATH": f"{shim}:{os.environ['PATH']}",
    }

    def call(seconds: str) -> str:
        done = subprocess.run(
            ["bash", str(root / "tools" / "gpu" / "gpu_grid_bench.sh"), seconds],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        return done.stdout

    first = call("1")
    assert "ran -m apps.bench.quadruped --out" in first and "dpack: skipped (budget spent)" in first, first
    second = call("100")
    assert "single: measured by an earlier call (bench_quadruped.json)" in second, second
    assert "--task drone --runs 40 --pack -- --track split_s --ppo.cuda-graph --rollout-graph" in second, (
        second
    )
    assert "--task drone --runs 40 --mps -- --track split_s --ppo.cuda-graph --rollout-graph" in second, (
        second
    )
    assert sorted(p.name for p in (tmp_path / "done").iterdir()) == [
        "bench_quadruped.json",
        "grid_dmps_graph.json",
        "grid_dpack_graph.json",
    ]
