"""tools/gpu/gpu_grid.sh end to end on the CPU (a tiny drone grid): the time limit stops the runs with their
checkpoints, their files come back with the unfinished runs as ferry parts, and a grid on the "next machine"
unpacks the parts and resumes every run where it stopped; a detached grid (GRID_DETACH) trains on between calls."""

import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import pytest

from learn.io import load_checkpoint, read_metrics

pytestmark = pytest.mark.slow  # the GPU scripts' grids run tiny CPU grids end to end

ROOT = Path(__file__).resolve().parents[2]
TINY_GRID_ARGS = [
    "--track",
    "circle",
    "--num-envs",
    "8",
    "--ppo.num-steps-per-env",
    "16",
    "--eval-every",
    "0",
    "--save-every",
    "1",
    "--num-clusters",
    "4",
    "--isb-size",
    "8",
]
FLAGS = "--track circle --num-envs 16 --ppo.num-steps-per-env 30 --eval-every 0"


def _grid(tmp_path: Path, out: str, grid: str, seconds: int, **extra: str) -> str:
    env = {
        **os.environ,
        "OUT": str(tmp_path / out),
        "GRID_TASK": "drone",
        "GRID_DEVICE": "cpu",
        "GRID_METHODS": "none cl",
        "GRID_PACK": "2",
        "GRID_ITERATIONS": "500",
        "GRID_OUT": str(tmp_path / grid),
        "GRID_ARGS": FLAGS,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
        "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache/warp")),
        **extra,
    }
    res = subprocess.run(
        ["bash", "tools/gpu/gpu_grid.sh", str(seconds)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return res.stdout + res.stderr  # the script's log and the experiment's errors, if any


def test_the_time_limit_stops_the_grid_and_the_ferry_carries_it_to_the_next_machine(tmp_path):
    ferry = {"GRID_FERRY_OUT": "1", "GRID_FERRY_WORK": str(tmp_path / "ferry"), "GRID_POLICIES_OUT": "1"}
    log = _grid(tmp_path, "out1", "grid1", 30, **ferry)
    assert "grid: stopped at the time limit" in log
    summary = next(line for line in log.splitlines() if line.startswith("cl_s0: iteration"))
    assert all(
        f" {k} " in summary for k in ("rollout_s", "collect_s", "update_s", "select_s", "kmeans_iterations")
    ), summary
    stopped = {}
    for name in ("none_s0", "cl_s0"):
        done = read_metrics(tmp_path / "grid1" / name / "metrics.jsonl")
        assert 0 < len(done) < 500
        assert load_checkpoint(tmp_path / "grid1" / name / "checkpoint.pt")["iteration"] == len(done)
        stopped[name] = len(done)
    back = sorted(p.name for p in (tmp_path / "out1").iterdir())
    assert "grid_runs.tgz" in back and any(p.startswith("ferry_") for p in back), back
    assert "grid_policies.tgz.part00" in back, back  # the runs' policies alone, beside the ferry's parts
    with tarfile.open(tmp_path / "out1" / "grid_policies.tgz.part00") as tar:
        assert {"none_s0/POLICY_ONLY", "cl_s0/checkpoint.pt"} <= set(tar.getnames())
    log = _grid(
        tmp_path,
        "out2",
        "grid2",
        15,
        GRID_FERRY_IN=str(tmp_path / "out1"),
        GRID_EXPERIMENT_ARGS="--no-interleave-updates",
    )
    packs = [p.read_text() for p in (tmp_path / "grid1" / "packs").glob("*.log")]
    assert len(packs) == 1 and "(none_s0, cl_s0), updates interleaved" in packs[0]
    resumed = (tmp_path / "grid2" / "packs" / "none_s0.log").read_text()
    assert "(none_s0, cl_s0), updates one after another" in resumed  # GRID_EXPERIMENT_ARGS reached the pack
    for name, iteration in stopped.items():
        assert f"ferry: {name} unpacked at iteration {iteration}" in log
        iterations = [r["iteration"] for r in read_metrics(tmp_path / "grid2" / name / "metrics.jsonl")]
        assert iterations == list(range(1, len(iterations) + 1)) and len(iterations) > iteration


DRY_BUDGET = 60


def test_a_machine_of_several_gpus_spreads_the_packs_over_all_of_them(tmp_path):
    """Where nvidia-smi lists two GPUs the grid's processes spread over both (apps.experiment --gpus 0 1), unless
    GRID_GPUS names others, CUDA_VISIBLE_DEVICES gave the call some, or the runs name a device of their own; a
    dry run shows it without training."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    smi = bin_dir / "nvidia-smi"
    smi.write_text("#!/bin/sh\necho 'GPU 0: NVIDIA H100 (UUID: a)'\necho 'GPU 1: NVIDIA H100 (UUID: b)'\n")
    smi.chmod(0o755)
    path = f"{bin_dir}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"
    dry = {
        "PATH": path,
        "GRID_EXPERIMENT_ARGS": "--dry-run",
        "GRID_DEVICE": "cuda:0",
        "CUDA_VISIBLE_DEVICES": "",
    }
    # a dry run ends at once; the budget only bounds a slow start on a loaded machine
    log = _grid(tmp_path, "out1", "grid1", DRY_BUDGET, **dry)
    assert "processes spread over GPUs 0, 1" in log, log
    log = _grid(tmp_path, "out2", "grid2", DRY_BUDGET, **dry, GRID_GPUS="1")
    assert "processes spread over GPUs 1\n" in log, log
    log = _grid(tmp_path, "out3", "grid3", DRY_BUDGET, **{**dry, "CUDA_VISIBLE_DEVICES": "2,3"})
    assert "processes spread over GPUs 2, 3" in log, log  # the GPUs this machine gave the call
    for one in (
        {"GRID_DEVICE": "cuda:1"},
        {"CUDA_VISIBLE_DEVICES": "3"},
    ):  # a device of its own: nothing to spread
        log = _grid(tmp_path, "out4", "grid4", DRY_BUDGET, **{**dry, **one})
        assert "spread over" not in log, log
    smi.write_text("#!/bin/sh\nexit 1\n")  # a machine without GPUs, or its tool failing
    log = _grid(tmp_path, "out5", "grid5", DRY_BUDGET, **dry)
    assert "spread over" not in log, log


def test_a_detached_grid_runs_on_between_calls_and_a_vanished_one_resumes(tmp_path):
    """GRID_DETACH: the first call starts the grid in a session of its own and returns while it trains, and a
    call with another grid command is refused; the device tool's end of a call (here: the session killed, its pid
    then taken by a live process) loses no more than the runs' checkpoint interval: the next call starts it again
    from the checkpoints, and the one after finds it ended and starts nothing."""
    detach = {
        "GRID_DETACH": "200",
        "GRID_ITERATIONS": "60",
        "GRID_METHODS": "none",
        "GRID_ARGS": f"{FLAGS} --save-every 5",
    }
    log = _grid(tmp_path, "out1", "grid", 1, **detach)
    assert "grid: detached (pid " in log and "grid: still running (detached)" in log, log
    state = tmp_path / "grid.detached"
    leader = int((state / "pid").read_text())
    plain = {
        **os.environ,
        "OUT": str(tmp_path / "out0"),
        "GRID_OUT": str(tmp_path / "grid"),
        "GRID_DEVICE": "cpu",
    }
    refused = subprocess.run(
        ["bash", "tools/gpu/gpu_grid.sh", "5"], cwd=ROOT, env=plain, capture_output=True, text=True
    )
    assert refused.returncode == 1 and "a detached grid trains into" in refused.stdout  # no second writer
    other = {**detach, "GRID_METHODS": "cl"}
    res = subprocess.run(
        ["bash", "tools/gpu/gpu_grid.sh", "5"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**plain, "GRID_TASK": "drone", "GRID_ARGS": FLAGS, **other},
    )
    assert res.returncode == 1 and "was started with another command" in res.stdout, res.stdout
    run = tmp_path / "grid" / "none_s0"
    deadline = time.monotonic() + 120
    while not (run / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.5)
    assert (run / "checkpoint.pt").exists()
    # the whole session, timeout's process group too
    subprocess.run(["pkill", "-KILL", "-s", str(leader)], check=False)
    while subprocess.run(["pgrep", "-s", str(leader)], capture_output=True).returncode == 0:
        time.sleep(0.1)
    (state / "pid").write_text(f"{os.getpid()}\n")  # the dead leader's pid reused by a live process
    log = _grid(tmp_path, "out2", "grid", 150, **detach)
    assert "the detached grid vanished without an exit status; starting it again" in log, log
    assert "grid: every run finished" in log and "none_s0: iteration 60" in log, log
    iterations = [r["iteration"] for r in read_metrics(run / "metrics.jsonl")]
    assert iterations == list(range(1, 61))  # resumed from a checkpoint: the records past it were purged
    before = ((state / "log").read_text(), (run / "metrics.jsonl").read_text())
    log = _grid(tmp_path, "out3", "grid", 30, **detach)
    assert "detached grid of" in log and "found" in log and "grid: every run finished" in log, log
    assert ((state / "log").read_text(), (run / "metrics.jsonl").read_text()) == before  # nothing ran again
    assert (tmp_path / "out3" / "grid_runs.tgz").exists()


def test_a_grid_joins_the_mps_daemon_of_a_detached_grid_beside_it(tmp_path):
    """GRID_MPS_OF: the runs start as clients of the other grid's daemon (the pipe directory its log names), not
    under a daemon of their own (no --mps, though the machine has MPS); with that daemon gone, a one-line error
    and nothing starts. A stand-in python logs what it was called with and the pipe it was given."""
    shim, calls = tmp_path / "bin", tmp_path / "calls.log"
    shim.mkdir()
    (shim / "python").write_text(f'#!/bin/bash\necho "ran $* pipe=$CUDA_MPS_PIPE_DIRECTORY" >> {calls}\n')
    (shim / "nvidia-cuda-mps-control").write_text("#!/bin/bash\nexit 0\n")  # the machine has MPS
    for tool in shim.iterdir():
        tool.chmod(0o755)
    pipe, other = tmp_path / "mps" / "pipe", tmp_path / "quadruped"
    pipe.mkdir(parents=True)
    (tmp_path / "quadruped.detached").mkdir()
    (tmp_path / "quadruped.detached" / "log").write_text(
        f"plan\nMPS daemon: pipe directory {pipe}\nnone_s0: start\n"
    )
    env = {
        **os.environ,
        "OUT": str(tmp_path / "out"),
        "GRID_TASK": "drone",
        "GRID_OUT": str(tmp_path / "drone"),
        "GRID_MPS_OF": str(other),
        "WARP_CACHE_PATH": str(tmp_path / "cache"),
        "PATH": f"{shim}:{os.environ['PATH']}",
    }

    def call() -> subprocess.CompletedProcess:
        return subprocess.run(
            ["bash", "tools/gpu/gpu_grid.sh", "20"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )

    joined = call()
    assert (
        joined.returncode == 0 and f"grid: the runs join the MPS daemon of {other} ({pipe})" in joined.stdout
    )
    experiment = next(line for line in calls.read_text().splitlines() if "apps.experiment" in line)
    assert "--task drone" in experiment and "--mps" not in experiment and experiment.endswith(f"pipe={pipe}")
    pipe.rmdir()  # the other grid ended: its daemon's temp folder went with it
    calls.write_text("")
    refused = call()
    assert refused.returncode == 1 and "no MPS daemon of that detached grid runs" in refused.stdout
    assert "apps.experiment" not in calls.read_text()


def test_grid_stop_ends_a_detached_grid_at_a_checkpoint_and_ferries_it(tmp_path):
    """GRID_STOP=1: the detached grid stops now, not at its GRID_DETACH limit; every run checkpoints the
    iteration it finished, so GRID_FERRY_OUT=1 in the same call carries it on. A GRID_STOP call never starts a
    grid, and without GRID_DETACH it is a one-line error."""
    detach = {
        "GRID_DETACH": "300",
        "GRID_ITERATIONS": "5000",
        "GRID_METHODS": "none",
        "GRID_ARGS": f"{FLAGS} --save-every 10",
    }
    _grid(tmp_path, "out1", "grid", 1, **detach)
    run = tmp_path / "grid" / "none_s0"
    deadline = time.monotonic() + 120
    while not (run / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.5)
    stop = {**detach, "GRID_STOP": "1", "GRID_FERRY_OUT": "1", "GRID_FERRY_WORK": str(tmp_path / "ferry")}
    log = _grid(tmp_path, "out2", "grid", 60, **stop)
    assert "grid: stopping the detached grid" in log and "grid: stopped by SIGTERM" in log, log
    done = read_metrics(run / "metrics.jsonl")
    assert 10 <= len(done) < 5000  # stopped long before its 300 s or its 5000 iterations
    assert load_checkpoint(run / "checkpoint.pt")["iteration"] == len(done)  # the last finished iteration
    assert "ferry: none_s0 in" in log and any(
        p.name.startswith("ferry_") for p in (tmp_path / "out2").iterdir()
    )
    again = _grid(tmp_path, "out3", "grid", 5, **stop)
    assert "grid: stopped by SIGTERM" in again and "grid: detached (pid" not in again, again
    assert len(read_metrics(run / "metrics.jsonl")) == len(done)  # nothing trained again
    fresh = _grid(tmp_path, "out4", "other", 5, **{**stop, "GRID_FERRY_OUT": "0"})
    assert "no detached grid trains into" in fresh and not (tmp_path / "other.detached").exists(), fresh
    assert "No such file" not in fresh, fresh
    env = {**os.environ, "OUT": str(tmp_path / "out5"), "GRID_OUT": str(tmp_path / "grid"), "GRID_STOP": "1"}
    plain = subprocess.run(
        ["bash", "tools/gpu/gpu_grid.sh", "5"], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert plain.returncode == 1 and "GRID_STOP=1 stops a detached grid" in plain.stdout


@pytest.mark.parametrize(
    "selection", [{"GRID_METHODS": "none random", "GRID_SEEDS": "1"}, {"GRID_RUNS": "random_s1 none_s1"}]
)
def test_gpu_grid_script_brings_back_every_runs_metrics(tmp_path, selection):
    """tools/gpu/gpu_grid.sh (the device's grid call) on the CPU, its runs as methods x seeds or named: the runs
    train, and grid_runs.tgz holds each run's config.json and metrics.jsonl, what apps.report reads."""
    root = ROOT
    outside = {k: v for k, v in os.environ.items() if not k.startswith("GRID_")}  # the caller's grid settings
    env = {
        **outside,
        **selection,
        "OUT": str(tmp_path / "out"),
        "GRID_TASK": "drone",
        "GRID_DEVICE": "cpu",
        "GRID_ITERATIONS": "2",
        "GRID_OUT": str(tmp_path / "g" / "grid"),
        "GRID_ARGS": " ".join(TINY_GRID_ARGS),
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
    }
    done = subprocess.run(
        ["bash", str(root / "tools" / "gpu" / "gpu_grid.sh"), "120"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "grid: every run finished" in done.stdout, done.stdout + done.stderr
    with tarfile.open(tmp_path / "out" / "grid_runs.tgz") as tar:
        names = sorted(tar.getnames())
        run_files = ("config.json", "metrics.jsonl", "provenance.jsonl")
        assert names == [f"grid/{r}_s1/{f}" for r in ("none", "random") for f in run_files]
        records = tar.extractfile("grid/random_s1/metrics.jsonl").read().decode().splitlines()
    assert len(records) == 2
