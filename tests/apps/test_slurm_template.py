"""examples/slurm_grid.sbatch (issue 50): array task k trains the k-th run of methods x seeds through
apps.experiment, so resubmitting the array resumes what stopped (run here with bash, as a node would, dry)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "slurm_grid.sbatch"


def submit(index: int, tmp_path: Path, **env) -> subprocess.CompletedProcess:
    bin_dir = tmp_path / "bin"  # `python` on the node is this interpreter
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (bin_dir / "python").chmod(0o755)
    full = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SLURM_ARRAY_TASK_ID": str(index),
        "GRID_TASK": "drone",
        "GRID_METHODS": "none cl",
        "GRID_SEEDS": "3 4",
        "GRID_OUT": str(tmp_path / "g"),
        "GRID_DRY_RUN": "1",
        "GRID_ARGS": "--track circle",
        **env,
    }
    return subprocess.run(
        ["bash", str(SCRIPT)], cwd=ROOT, env=full, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(("index", "run"), [(0, "none_s3"), (1, "none_s4"), (2, "cl_s3"), (3, "cl_s4")])
def test_array_index_k_trains_the_kth_run_of_the_grid(index, run, tmp_path):
    done = submit(index, tmp_path)
    assert done.returncode == 0, done.stderr
    assert f"{run}: start" in done.stdout and "--track circle" in done.stdout
    assert f"--out {tmp_path / 'g' / run}" in done.stdout and "--device cuda:0" in done.stdout


def test_an_index_past_the_grid_is_one_line(tmp_path):
    done = submit(4, tmp_path)
    assert done.returncode == 1 and done.stderr.strip() == "array index 4: only 4 runs (2 methods x 2 seeds)"
