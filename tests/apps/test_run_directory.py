"""A run directory over its life (issue 49): nothing in it changes without --resume or --force, a config file means
what it says, a resume cannot change what the run is, and every bad input or interruption ends in one line."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from apps.common import NO_DRIVER_WARNING
from apps.train_drone import DroneTrainConfig
from apps.train_drone import main as train
from learn.config import parse_cli
from learn.io import history_until, read_metrics
from learn.provenance import git_state, read_starts
from tests.tiny_runs import ROOT, TINY_DRONE, iterations

BASE = [*TINY_DRONE, "--eval-every", "0", "--no-progress"]


def checkpoint_iteration(run: Path) -> int:
    return int(torch.load(run / "checkpoint.pt", weights_only=False)["iteration"])


def files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 2-iteration drone run (CPU)."""
    run = tmp_path_factory.mktemp("life") / "run"
    train([*BASE, "--iterations", "2", "--out", str(run)])
    return run


def test_a_finished_run_is_never_overwritten_without_force(finished, tmp_path):
    before = files(finished)
    with pytest.raises(
        SystemExit, match=r"^error: --out .* holds a run: continue it with --resume .*--force"
    ):
        train([*BASE, "--iterations", "2", "--seed", "7", "--out", str(finished)])
    assert files(finished) == before  # config, metrics and checkpoint untouched
    copy = tmp_path / "copy"
    copy.mkdir()
    for name, data in before.items():
        (copy / name).write_bytes(data)
    (copy / "notes.txt").write_text("mine")
    train([*BASE, "--iterations", "1", "--seed", "7", "--out", str(copy), "--force"])
    assert iterations(copy) == [1] and checkpoint_iteration(copy) == 1
    saved = json.loads((copy / "config.json").read_text())
    assert saved["seed"] == 7 and saved["force"] is False  # --force is not a setting of the run
    assert (copy / "notes.txt").read_text() == "mine"  # only the run's own records are replaced


def test_out_that_cannot_hold_a_run_is_one_line(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    other = tmp_path / "other"
    other.mkdir()
    (other / "data.csv").write_text("1,2")
    cases = [
        (a_file, "is a file"),
        (other, "folder of other files"),
        (a_file / "sub", "cannot write the run"),
    ]
    for out, message in cases:
        with pytest.raises(SystemExit, match=rf"^error: .*{message}"):
            train([*BASE, "--iterations", "1", "--out", str(out)])
    assert list(other.iterdir()) == [other / "data.csv"]


def test_a_resume_cannot_change_the_task_but_may_extend_the_schedule(finished, tmp_path):
    for flags, field in (
        (["--track", "split_s"], "track"),
        (["--num-envs", "8"], "num_envs"),
        (["--ppo.actor-hidden", "32"], "ppo.actor_hidden"),
        (["--env.laps", "2"], "env.laps"),
        (["--buffer", "random"], "isb.buffer"),
    ):
        with pytest.raises(SystemExit, match=rf"^error: --resume .*: {field} is .* in the run"):
            train(["--resume", str(finished), "--iterations", "3", *flags])
    assert iterations(finished) == [1, 2]
    run = tmp_path / "r"
    train([*BASE, "--iterations", "1", "--out", str(run)])
    train(["--resume", str(run), "--iterations", "2", "--ppo.learning-rate", "1e-4", "--eval-every", "1"])
    assert iterations(run) == [1, 2] and checkpoint_iteration(run) == 2
    first, resumed = read_starts(run)  # a record per start: where and with what code each part was trained
    commit, _ = git_state()
    assert first["commit"] == resumed["commit"] == commit and first["device"] == resumed["device"] == "cpu"
    assert first["started"] <= resumed["started"]
    assert {"python", "torch", "warp-lang"} <= set(first["versions"])


def test_a_resume_drops_every_record_after_its_checkpoint_duplicates_included(tmp_path):
    """A run overwritten before the --out check left [1, 2, 3, 4, 1, 2] beside a checkpoint of iteration 2: the
    resume keeps the second 1 and 2 (the checkpoint's history), then appends 3."""
    run = tmp_path / "r"
    train([*BASE, "--iterations", "2", "--out", str(run)])
    real = (run / "metrics.jsonl").read_text()
    stale = "".join(json.dumps({"iteration": i, "stale": True}) + "\n" for i in (1, 2, 3, 4))
    (run / "metrics.jsonl").write_text(stale + real)
    train(["--resume", str(run), "--iterations", "3"])
    records = read_metrics(run / "metrics.jsonl")
    assert [r["iteration"] for r in records] == [1, 2, 3] and not any(r.get("stale") for r in records)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(1, 8), min_size=1, max_size=6), st.integers(0, 9))
def test_history_until_keeps_the_last_record_of_each_iteration(segments, checkpoint):
    """Runs that logged 1..n_k one after another into one file: the history up to a checkpoint is each iteration
    once, the newest record of it, in order."""
    records = [{"iteration": i, "segment": k} for k, n in enumerate(segments) for i in range(1, n + 1)]
    kept = history_until(records, checkpoint)
    assert [r["iteration"] for r in kept] == sorted(
        {r["iteration"] for r in records if r["iteration"] <= checkpoint}
    )
    for r in kept:
        assert r["segment"] == max(k for k, n in enumerate(segments) if n >= r["iteration"])


def test_a_config_file_merges_onto_the_tasks_defaults_and_checks_every_type(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"ppo": {"learning_rate": 1e-4}}))
    cfg, default = parse_cli(DroneTrainConfig, ["--config", str(path)]), DroneTrainConfig()
    assert cfg.ppo.learning_rate == 1e-4 and cfg.ppo.num_steps_per_env == default.ppo.num_steps_per_env == 250
    assert cfg.ppo.actor_hidden == default.ppo.actor_hidden and cfg.isb == default.isb
    bad = [
        ({"ppo": 5}, "config ppo: expected an object of fields, got int 5"),
        ({"num_envs": "abc"}, "config field num_envs: expected an integer, got str 'abc'"),
        ({"env": {"quad": {"mass": "heavy"}}}, "config field env.quad.mass: expected a number"),
        ({"ppo": {"actor_hidden": [64, "a"]}}, r"config field ppo.actor_hidden\[1\]: expected an integer"),
        ({"isb": {"buffer": "best"}}, "config field isb.buffer: expected one of"),
        ([1, 2], "config file: expected an object of fields"),
    ]
    for data, message in bad:
        path.write_text(json.dumps(data))
        with pytest.raises(SystemExit, match=rf"^error: {message}"):
            parse_cli(DroneTrainConfig, ["--config", str(path)])


def test_a_checkpoint_of_another_network_is_one_line_in_train_play_and_export(finished, tmp_path):
    from apps.export import main as export
    from apps.play import main as play

    run = tmp_path / "r"
    run.mkdir()
    for name, data in files(finished).items():
        (run / name).write_bytes(data)
    cfg = json.loads((run / "config.json").read_text())
    cfg["ppo"]["actor_hidden"] = [32]
    (run / "config.json").write_text(json.dumps(cfg))
    fits = r"^error: the checkpoint of .* does not fit this run's network"
    with pytest.raises(SystemExit, match=fits):
        play([str(run), "--episodes", "1", "--device", "cpu"])
    with pytest.raises(SystemExit, match=fits):
        export([str(run)])
    with pytest.raises(SystemExit, match=fits):
        train(["--resume", str(run), "--iterations", "3"])
    (tmp_path / "taken").write_text("x")
    with pytest.raises(SystemExit, match=r"^error: --out .*taken is a file"):
        export([str(finished), "--out", str(tmp_path / "taken")])


def _cli(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "apps.train_drone", *args],
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kw,
    )


def test_ctrl_c_finishes_the_iteration_checkpoints_and_exits_130(tmp_path):
    run = tmp_path / "r"
    proc = _cli([*BASE, "--iterations", "100000", "--save-every", "1000", "--out", str(run)])
    deadline = time.time() + 240
    while len(iterations(run)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "continue with --resume" in out
    assert NO_DRIVER_WARNING not in err  # Warp's native driver warning is dropped on a CPU machine
    done = iterations(run)
    assert (
        checkpoint_iteration(run) == len(done) == done[-1] >= 3
    )  # nothing lost since the last periodic save
    train(["--resume", str(run), "--iterations", str(done[-1] + 1)])
    assert iterations(run) == list(range(1, done[-1] + 2))


def test_too_many_envs_is_one_line_with_the_figure(tmp_path):
    proc = _cli([*BASE, "--iterations", "1", "--num-envs", "1000000000", "--out", str(tmp_path / "r")])
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("error: out of memory: num_envs=1000000000 on cpu")


def test_help_names_the_app_as_it_is_run_and_tells_of_config_and_resume():
    done = subprocess.run(
        [sys.executable, "-m", "apps.train_drone", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0
    assert done.stdout.startswith("usage: python -m apps.train_drone [-h]")
    assert "--config FILE: start from a config file" in done.stdout and "--resume RUN_DIR" in done.stdout


def test_a_run_has_a_checkpoint_with_either_file_and_not_with_others(tmp_path):
    from learn.runner import CHECKPOINT, PREVIOUS_CHECKPOINT, has_checkpoint

    assert not has_checkpoint(tmp_path)
    (tmp_path / "metrics.jsonl").write_text("")
    assert not has_checkpoint(tmp_path)
    (tmp_path / PREVIOUS_CHECKPOINT).write_bytes(b"")  # the newest lost: the previous one still resumes
    assert has_checkpoint(tmp_path)
    (tmp_path / PREVIOUS_CHECKPOINT).unlink()
    (tmp_path / CHECKPOINT).write_bytes(b"")
    assert has_checkpoint(tmp_path)


def test_a_checkpoint_save_never_leaves_the_run_without_its_newest_file(tmp_path, monkeypatch):
    """A worker killed between two renames once left only checkpoint.prev.pt: every step of a save now keeps
    checkpoint.pt in place, and the file it replaces becomes the previous one."""
    import learn.io as io

    path, prev = tmp_path / "checkpoint.pt", tmp_path / "checkpoint.prev.pt"
    io.save_checkpoint(path, {"iteration": 1}, keep_previous=prev)
    seen = []
    real_replace = os.replace

    def watched_replace(src, dst):
        seen.append(path.exists())
        real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", watched_replace)
    io.save_checkpoint(path, {"iteration": 2}, keep_previous=prev)
    assert seen == [True, True]  # the previous kept, then the newest renamed in
    assert torch.load(path)["iteration"] == 2 and torch.load(prev)["iteration"] == 1
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["checkpoint.prev.pt", "checkpoint.pt"]  # no temp file left


def test_the_seed_table_keeps_the_offsets_the_kept_runs_were_trained_with():
    """docs/data's runs drew their validation episodes, ranks and ISB streams from these offsets: a change would
    make new runs incomparable with them without anyone noticing."""
    from learn import seeds

    assert (seeds.eval_seed(3), seeds.rank_seed(3, 2)) == (10_003, 2003)
    assert (seeds.ISB_HOST, seeds.ISB_DEVICE, seeds.PROJECTION) == (7919, 104_729, 15_485_863)
