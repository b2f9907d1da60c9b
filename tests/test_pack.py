"""Several runs in one process on one batched env (learn.pack, apps.train_pack): every run gives the numbers it
gives alone with the same seed -- metrics, evaluation and final policy -- and keeps its own folder and resume."""

from __future__ import annotations

import pytest
import torch

from apps.experiment import ExperimentConfig, run_command
from apps.train_pack import main as pack_main
from learn.config import parse_cli
from learn.io import load_checkpoint, read_metrics

FLAGS = ["--track", "circle", "--num-envs", "8", "--num-eval-envs", "8", "--ppo.num-steps-per-env", "20",
         "--eval-every", "2", "--save-every", "2", "--isb-size", "16", "--num-clusters", "4",
         "--visited-capacity", "500", "--cl-num-segments", "8", "--cl-min-len", "4"]  # fmt: skip
RUNS = ["none_s0", "random_s1", "cl_s2"]


def _alone(out, name, iterations):
    """The run as apps.experiment starts it alone (same flags), in this process."""
    from apps.train_drone import DroneTrainConfig, run_drone

    cfg = ExperimentConfig(task="drone", iterations=iterations, out=out)
    method, _, seed = name.rpartition("_s")
    cmd = run_command(cfg, method, int(seed), FLAGS)
    run_drone(parse_cli(DroneTrainConfig, [*cmd[cmd.index("--no-progress") :], "--device", "cpu"]))


def _same_run(a, b):
    ra, rb = read_metrics(a / "metrics.jsonl"), read_metrics(b / "metrics.jsonl")
    assert [r["iteration"] for r in ra] == [r["iteration"] for r in rb]
    for x, y in zip(ra, rb, strict=True):
        keys = {
            k
            for k in x
            if not k.startswith("time/") and not k.startswith("buffer/time") and k != "buffer/cl_s"
        }
        keys = {k for k in keys if not k.endswith("_s")}
        assert {k: x[k] for k in keys} == {k: y[k] for k in keys}, x["iteration"]
    ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    for k in ca["policy"]:
        assert torch.equal(ca["policy"][k], cb["policy"][k]), k


@pytest.fixture(scope="module")
def alone_and_packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("pack")
    for name in RUNS:
        _alone(root / "alone", name, 3)
    pack_main(["--task", "drone", "--runs", *RUNS, "--out", str(root / "packed"), "--iterations", "3", "--device",
               "cpu", "--no-progress", "--", *FLAGS])  # fmt: skip
    return root


@pytest.mark.parametrize("name", RUNS)
def test_a_packed_run_equals_the_run_alone(alone_and_packed, name):
    _same_run(alone_and_packed / "alone" / name, alone_and_packed / "packed" / name)


def test_a_packed_grid_resumes_each_run_from_its_checkpoint(alone_and_packed, tmp_path):
    """The pack continues runs from their checkpoints (iteration 2, the last one's record 3 dropped) to 4, and
    each equals its run alone continued to 4."""
    import shutil

    root = alone_and_packed
    for name in RUNS:
        for kind in ("alone", "packed"):
            shutil.copytree(root / kind / name, tmp_path / kind / name)
            ck = tmp_path / kind / name
            (ck / "checkpoint.prev.pt").replace(
                ck / "checkpoint.pt"
            )  # as if it died after iteration 3's record
    for name in RUNS:
        from apps.train_drone import DroneTrainConfig, run_drone

        run_drone(parse_cli(DroneTrainConfig, ["--resume", str(tmp_path / "alone" / name), "--iterations", "4",
                                               "--no-progress"]))  # fmt: skip
    pack_main(["--task", "drone", "--runs", *RUNS, "--out", str(tmp_path / "packed"), "--iterations", "4",
               "--device", "cpu", "--no-progress"])  # fmt: skip
    for name in RUNS:
        _same_run(tmp_path / "alone" / name, tmp_path / "packed" / name)


def test_bad_packs_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit, match="is not METHOD_sSEED"):
        pack_main(["--runs", "cl", "--out", str(tmp_path), "--device", "cpu"])
    with pytest.raises(SystemExit, match="distinct"):
        pack_main(["--runs", "none_s0", "none_s0", "--out", str(tmp_path), "--device", "cpu"])


def test_experiment_packs_the_grid_into_processes(alone_and_packed, tmp_path, capsys):
    """--pack 2 over 2 methods x 1 seed: one apps.train_pack process for both runs; its none_s0 equals the run
    alone, and a repeat of the command finds both finished."""
    from apps.experiment import main as experiment

    args = ["--task", "drone", "--methods", "none", "random", "--seeds", "0", "--iterations", "3", "--pack", "2",
            "--out", str(tmp_path), "--", *FLAGS, "--device", "cpu"]  # fmt: skip
    experiment([*args[: args.index("--")], "--dry-run", *args[args.index("--") :]])
    plan = capsys.readouterr().out
    assert plan.count("apps.train_pack") == 1 and "--runs none_s0 random_s0" in plan
    experiment(args)
    _same_run(alone_and_packed / "alone" / "none_s0", tmp_path / "none_s0")
    assert read_metrics(tmp_path / "random_s0" / "metrics.jsonl")[-1]["iteration"] == 3
    experiment(args)
    assert "none_s0: finished" in capsys.readouterr().out


QUAD_FLAGS = ["--num-envs", "4", "--ppo.num-steps-per-env", "8", "--env.terrain.num-rows", "2",
              "--env.terrain.types", "flat", "rough_slope", "--eval-every", "2", "--eval-envs-per-tile", "1",
              "--eval-episode-s", "0.5", "--isb-size", "8", "--num-clusters", "2", "--min-steps-since-start", "2",
              "--min-accumulated-reward", "-1000"]  # fmt: skip


def test_packed_quadruped_runs_equal_the_runs_alone(tmp_path):
    """Two quadruped runs (Vanilla seed 0, Random-Buffer seed 1) of 4 robots in one batched Newton model: each
    equals its run alone -- the same friction, mass, RNG and episode-length draws per block, the same physics."""
    from apps.train_quadruped import main as train_quadruped

    runs = ["none_s0", "random_s1"]
    for name in runs:
        cfg = ExperimentConfig(task="quadruped", iterations=2, out=tmp_path / "alone")
        method, _, seed = name.rpartition("_s")
        cmd = run_command(cfg, method, int(seed), QUAD_FLAGS)
        train_quadruped([*cmd[cmd.index("--no-progress") :], "--device", "cpu"])
    pack_main(["--task", "quadruped", "--runs", *runs, "--out", str(tmp_path / "packed"), "--iterations", "2",
               "--device", "cpu", "--no-progress", "--", *QUAD_FLAGS])  # fmt: skip
    for name in runs:
        _same_run(tmp_path / "alone" / name, tmp_path / "packed" / name)
