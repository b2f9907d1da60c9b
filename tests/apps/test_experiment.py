"""The grid runner on CPU with tiny drone runs: parallel processes, resume of unfinished runs, no rework."""

import os

import pytest

from apps.experiment import main, method_flags
from learn.io import read_metrics

pytestmark = pytest.mark.slow  # grids of training processes

TINY_RUN = ["--device", "cpu", "--track", "circle", "--num-envs", "8", "--ppo.num-steps-per-env", "16"]
TINY = ["--", *TINY_RUN, "--eval-every", "0", "--save-every", "1", "--num-clusters", "4", "--isb-size", "8"]


def test_method_flags():
    assert method_flags("cl+argpartition") == ["--buffer", "cl", "--cl-authors-argpartition"]
    assert method_flags("cl+allanchors") == ["--buffer", "cl", "--cl-anchors", "all"]
    assert method_flags("random+accumulate") == ["--buffer", "random", "--isb-mode", "accumulate"]
    assert method_flags("obs+randomseeding") == ["--buffer", "obs", "--kmeans-seeding", "random"]
    for bad in (
        "bogus",
        "none+accumulate",
        "obs+argpartition",
        "random+allanchors",
        "cl+nope",
        "random+randomseeding",
    ):
        with pytest.raises(ValueError):
            method_flags(bad)


def test_grid_runs_in_parallel_resumes_and_skips_finished(tmp_path, capsys):
    out = tmp_path / "grid"
    base = [
        "--task",
        "drone",
        "--methods",
        "none",
        "random",
        "--seeds",
        "0",
        "--parallel",
        "2",
        "--out",
        str(out),
    ]
    main([*base, "--iterations", "2", *TINY])
    for name in ("none_s0", "random_s0"):
        assert [r["iteration"] for r in read_metrics(out / name / "metrics.jsonl")] == [1, 2]
    assert capsys.readouterr().out.count(": start") == 2
    main([*base, "--iterations", "3", *TINY])  # both unfinished for 3 iterations: resumed, not restarted
    assert capsys.readouterr().out.count(": resume") == 2
    for name in ("none_s0", "random_s0"):
        assert [r["iteration"] for r in read_metrics(out / name / "metrics.jsonl")] == [1, 2, 3]
    stamp = (out / "none_s0" / "checkpoint.pt").stat().st_mtime_ns
    main([*base, "--iterations", "3", *TINY])
    assert capsys.readouterr().out.count(": finished") == 2
    assert (out / "none_s0" / "checkpoint.pt").stat().st_mtime_ns == stamp


def test_bad_grid_is_rejected(tmp_path):
    with pytest.raises(SystemExit, match="unknown method"):
        main(["--methods", "nope", "--out", str(tmp_path)])


@pytest.fixture
def fake_mps_control(tmp_path, monkeypatch):
    """An nvidia-cuda-mps-control on PATH that logs how it was called (arguments, stdin, its pipe folder)."""
    bin_dir, log = tmp_path / "bin", tmp_path / "mps.log"
    bin_dir.mkdir()
    tool = bin_dir / "nvidia-cuda-mps-control"
    tool.write_text(f'#!/bin/sh\necho "args=$* stdin=$(cat) pipe=$CUDA_MPS_PIPE_DIRECTORY" >> {log}\n')
    tool.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    return log


def test_mps_grid_starts_a_daemon_its_runs_share(tmp_path, monkeypatch, capsys, fake_mps_control):
    """--mps: one daemon started before the runs and told to quit after them; every run process gets its pipe,
    which the grid prints for another grid's runs to join (tools/gpu/gpu_grid.sh GRID_MPS_OF)."""
    import apps.experiment as experiment

    envs, real_popen = [], experiment.subprocess.Popen

    class Finished:
        returncode = 0

        def poll(self):
            return 0

    def popen(
        cmd, *args, env=None, **kwargs
    ):  # the daemon's control tool runs; the training runs only "finish"
        if cmd[0] == "nvidia-cuda-mps-control":
            return real_popen(cmd, *args, env=env, **kwargs)
        envs.append(env)
        return Finished()

    monkeypatch.setattr(experiment.subprocess, "Popen", popen)
    grid = ["--task", "drone", "--methods", "none", "random", "--seeds", "0", "--parallel", "2", "--mps"]
    main([*grid, "--out", str(tmp_path / "grid"), "--iterations", "1", *TINY])
    calls = fake_mps_control.read_text().splitlines()
    pipe = calls[0].split("pipe=")[1]
    assert [c.split(" pipe=")[0] for c in calls] == ["args=-d stdin=", "args= stdin=quit"]
    assert len(envs) == 2 and all(e["CUDA_MPS_PIPE_DIRECTORY"] == pipe for e in envs)
    assert f"MPS daemon: pipe directory {pipe}\n" in capsys.readouterr().out
    # --gpus under MPS: the daemon sees every GPU (machine indices), each run the one it was given
    fake_mps_control.write_text("")
    envs.clear()
    tool = fake_mps_control.parent / "bin" / "nvidia-cuda-mps-control"
    tool.write_text(
        f'#!/bin/sh\ncat > /dev/null; echo "visible=${{CUDA_VISIBLE_DEVICES-unset}}" >> {fake_mps_control}\n'
    )
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,5")
    main([*grid, "--gpus", "0", "1", "--out", str(tmp_path / "grid_gpus"), "--iterations", "1", *TINY])
    assert fake_mps_control.read_text().splitlines() == ["visible=unset", "visible=unset"]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["0", "1"]


def test_gpus_spread_the_processes_over_the_least_busy_gpu(tmp_path, monkeypatch, capsys):
    """--gpus 0 1: each process starts with one GPU visible, the one fewest running processes use (0, 1, then 0
    again for a third); without --gpus a process inherits this one's CUDA_VISIBLE_DEVICES."""
    import apps.experiment as experiment

    assert experiment.least_busy_gpu([0, 1], []) == 0
    assert experiment.least_busy_gpu([0, 1], [0]) == 1
    assert experiment.least_busy_gpu([3, 1], [3, 1, 1]) == 3
    visible, orders = [], []

    class Finished:
        returncode = 0

        def poll(self):
            return 0

    def popen(cmd, *args, env=None, **kwargs):
        visible.append(env.get("CUDA_VISIBLE_DEVICES"))
        orders.append(env.get("CUDA_DEVICE_ORDER"))
        return Finished()

    monkeypatch.setattr(experiment.subprocess, "Popen", popen)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "7")
    methods = ["--methods", "none", "random", "cl"]
    grid = ["--task", "drone", *methods, "--seeds", "0", "--parallel", "3", "--iterations", "1"]
    main([*grid, "--gpus", "0", "1", "--out", str(tmp_path / "a"), *TINY])
    assert visible == ["0", "1", "0"] and orders == ["PCI_BUS_ID"] * 3  # numbered as nvidia-smi numbers them
    out = capsys.readouterr().out
    assert "processes spread over GPUs 0, 1" in out and "cl_s0: on GPU 0" in out
    visible.clear()
    main([*grid, "--out", str(tmp_path / "b"), *TINY])
    assert visible == ["7", "7", "7"]
    with pytest.raises(SystemExit, match="--gpus must be distinct GPU indices"):
        main([*grid, "--gpus", "0", "0", "--out", str(tmp_path / "c")])
    with pytest.raises(SystemExit, match="its runs take --device cuda:0"):  # each sees its one GPU as cuda:0
        main([*grid, "--gpus", "0", "1", "--out", str(tmp_path / "d"), "--", "--device", "cuda:1"])


def test_mps_without_the_driver_tools_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(SystemExit, match="--mps needs nvidia-cuda-mps-control"):
        main(["--task", "drone", "--methods", "none", "--seeds", "0", "--mps", "--out", str(tmp_path / "g")])


class _FakeDriver:
    """The three CUDA driver calls of ``set_blocking_sync``, logged; ``fail`` names one that returns an error."""

    def __init__(self, fail: str | None = None):
        self.calls, self.fail = [], fail

    def __getattr__(self, name):
        def call(*args):
            self.calls.append((name, args))
            return 101 if name == self.fail else 0

        return call


def test_blocking_sync_sets_the_primary_context_flag_of_the_runs_gpu():
    """--blocking-sync: the driver is initialised, GPU N's handle taken and its primary context told to sleep
    while waiting (flag 4); a refused call is named; nothing happens for a CPU run."""
    import ctypes

    from apps.mps import CU_CTX_SCHED_BLOCKING_SYNC, SET_FLAGS, apply_blocking_sync, set_blocking_sync

    driver = _FakeDriver()
    assert set_blocking_sync(driver, 3) is None
    names = [name for name, _ in driver.calls]
    assert names == ["cuInit", "cuDeviceGet", "cuDevicePrimaryCtxSetFlags_v2"] and names[2] == SET_FLAGS
    assert driver.calls[1][1][1] == 3 and isinstance(driver.calls[2][1][0], ctypes.c_int)
    assert driver.calls[2][1][1] == CU_CTX_SCHED_BLOCKING_SYNC == 4
    refused = _FakeDriver(fail=SET_FLAGS)
    assert set_blocking_sync(refused, 0) == f"{SET_FLAGS} returned CUDA error 101"
    apply_blocking_sync("cpu")  # no driver is loaded for the CPU (this machine has none)


def test_tf32_switches_torchs_cuda_matmuls_only_for_a_cuda_run():
    """--tf32: torch's CUDA matmul and cuDNN TF32 switches on for a CUDA run (the switches need no GPU to be set),
    untouched for a CPU run or without the flag; the train CLI takes the flag and saves it with the run."""
    import torch

    from apps.common import apply_tf32
    from apps.train_drone import DroneTrainConfig
    from learn.config import parse_cli

    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32  # process-wide switches
    try:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
        apply_tf32("cpu", True)
        apply_tf32("cuda:0", False)
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
        apply_tf32("cuda:1", True)
        assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved
    assert parse_cli(DroneTrainConfig, ["--tf32"]).tf32 and not DroneTrainConfig().tf32


def test_a_torchrun_rank_sets_its_own_gpu(monkeypatch):
    """--blocking-sync under torchrun: the flag goes to the rank's GPU (cuda:LOCAL_RANK), known before the
    process group exists; a single process keeps its device, and the CPU stays the CPU."""
    from learn.distributed import rank_device

    assert rank_device("cuda:0") == "cuda:0"
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert rank_device("cuda:0") == "cuda:3" and rank_device("cpu") == "cpu"


def _planned_packs(out: str) -> list[str]:
    """The --runs lists of a dry run's apps.train_pack commands."""
    return [line.split("--runs ")[1].split(" --")[0] for line in out.splitlines() if "--runs" in line]


def test_packs_deal_the_runs_in_turn_so_each_pack_mixes_methods(tmp_path, capsys):
    """3 methods x 2 seeds in packs of 3: two packs of one run per method (not a pack of Vanilla runs and one of
    ISB runs); 7 runs in packs of 3: three packs of 3, 2 and 2."""
    packs = ["--pack", "3", "--dry-run", "--out", str(tmp_path), *TINY]
    main(["--task", "drone", "--methods", "none", "random", "cl", "--seeds", "0", "1", *packs])
    assert _planned_packs(capsys.readouterr().out) == ["none_s0 random_s0 cl_s0", "none_s1 random_s1 cl_s1"]
    main(["--task", "drone", "--methods", "none", "--seeds", *map(str, range(7)), *packs])
    assert _planned_packs(capsys.readouterr().out) == [
        "none_s0 none_s3 none_s6",
        "none_s1 none_s4",
        "none_s2 none_s5",
    ]


def test_named_runs_replace_the_method_seed_product(tmp_path, capsys):
    """--runs trains exactly the runs it names (one pack here, in the order given); a bad or repeated name is a
    one-line error before anything runs."""
    named = ["--runs", "random_s0", "cl+allanchors_s0", "none_s1"]
    main(["--task", "drone", *named, "--pack", "3", "--dry-run", "--out", str(tmp_path), *TINY])
    out = capsys.readouterr().out
    assert _planned_packs(out) == ["random_s0 cl+allanchors_s0 none_s1"]
    assert "none_s0" not in out
    for runs, message in (
        (["cl0"], "named <method>_s<seed>"),
        (["cl_sx"], "named <method>_s<seed>"),
        (["cl_s0", "cl_s0"], "must be distinct"),
        (["nope_s0"], "unknown method"),
    ):
        with pytest.raises(SystemExit, match=message):
            main(["--task", "drone", "--runs", *runs, "--out", str(tmp_path), "--dry-run"])
