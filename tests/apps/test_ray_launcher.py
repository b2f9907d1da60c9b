"""apps.experiment --launcher ray (issue 50): a tiny drone grid through a local Ray cluster, every run finished,
and a run whose worker was killed resumes from its checkpoint on the next submission."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from apps.experiment import main as experiment
from tests.tiny_runs import ROOT, TINY_DRONE, iterations

pytestmark = pytest.mark.slow  # a local Ray cluster

pytest.importorskip("ray")
RUN = [*TINY_DRONE, "--eval-every", "1"]


def test_a_grid_runs_through_a_local_ray_cluster_and_a_second_submission_skips_it(tmp_path, capsys):
    out = tmp_path / "grid"
    flags = ["--task", "drone", "--methods", "none", "random", "--seeds", "0", "--iterations", "2"]
    grid = [*flags, "--launcher", "ray", "--out", str(out), "--"]
    experiment([*grid, *RUN])
    assert iterations(out / "none_s0") == iterations(out / "random_s0") == [1, 2]
    text = capsys.readouterr().out
    assert "ray: 2 task(s) on a local cluster" in text and "none_s0: done" in text
    experiment([*grid, *RUN])
    assert "none_s0: finished" in capsys.readouterr().out  # nothing submitted again


def _pids_of(pattern: str) -> list[int]:
    found = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()
    return [int(p) for p in found if int(p) != os.getpid()]


def test_a_killed_workers_run_resumes_on_the_next_submission(tmp_path):
    out = tmp_path / "grid"
    flags = ["--task", "drone", "--methods", "none", "--seeds", "0", "--launcher", "ray", "--out", str(out)]
    grid = [sys.executable, "-m", "apps.experiment", *flags]
    proc = subprocess.Popen(
        [*grid, "--iterations", "100000", "--", *RUN],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    run = out / "none_s0"
    deadline = time.time() + 240
    while not (run / "checkpoint.pt").exists() or len(iterations(run)) < 3:
        assert time.time() < deadline and proc.poll() is None, "the run never checkpointed"
        time.sleep(0.3)
    for pid in _pids_of(f"apps.train_drone.*{run}"):  # the training process on the Ray worker
        os.kill(pid, signal.SIGKILL)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "none_s0: FAILED" in text and "resubmit to resume" in text
    saved = int(torch.load(run / "checkpoint.pt", weights_only=False)["iteration"])
    again = subprocess.run(
        [*grid, "--iterations", str(saved + 2), "--", *RUN],
        cwd=ROOT,
        text=True,
        capture_output=True,
        timeout=300,
    )
    assert again.returncode == 0, again.stdout + again.stderr
    assert "none_s0: resume" in again.stdout
    assert iterations(run) == list(range(1, saved + 3))  # nothing lost, nothing twice


def test_ray_settings_that_do_not_fit_are_one_line(tmp_path, monkeypatch):
    base = ["--task", "drone", "--methods", "none", "--seeds", "0", "--out", str(tmp_path)]
    for flags, message in (
        (["--gpus-per-run", "0.5"], "are for --launcher ray"),
        (["--launcher", "ray", "--gpus", "0"], "Ray places them"),
        (["--launcher", "ray", "--cpus-per-run", "0"], "--cpus-per-run > 0"),
    ):
        with pytest.raises(SystemExit, match=rf"^error: .*{message}"):
            experiment([*base, *flags])
    monkeypatch.setitem(sys.modules, "ray", None)  # as without the extra
    with pytest.raises(SystemExit, match=r'^error: --launcher ray needs Ray: pip install -e "\.\[cluster\]"'):
        experiment([*base, "--launcher", "ray"])
