"""Behavioural smoke runs of apps/train_drone.py on the CPU."""

import json

import pytest
import torch

from apps.common import resolve_run
from apps.train_drone import DRONE, DroneTrainConfig, drone_ppo, run_drone
from learn.io import read_metrics


@pytest.mark.slow  # 50 s of training on the circle track
def test_training_on_circle_track_raises_return(tmp_path):
    ppo = drone_ppo()
    ppo.num_steps_per_env = 100
    cfg = DroneTrainConfig(
        device="cpu",
        num_envs=64,
        iterations=30,
        track="circle",
        out=tmp_path,
        num_eval_envs=16,
        eval_every=30,
        progress=False,
        ppo=ppo,
    )
    run_drone(cfg)
    records = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["iteration"] for r in records] == list(range(1, 31))
    first = sum(r["train/episode_return"] for r in records[:3]) / 3
    last = sum(r["train/episode_return"] for r in records[-3:]) / 3
    assert last > first + 5.0, (first, last)
    assert "eval/success_rate" in records[-1]
    assert records[-1]["time/eval_s"] > 0 and all(
        "time/eval_s" not in r for r in records[:-1]
    )  # timed when run
    assert (tmp_path / "checkpoint.pt").exists()
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["track"] == "circle" and saved["ppo"]["num_steps_per_env"] == 100


@pytest.mark.parametrize(
    "change, message",
    [
        ({"num_envs": -4}, "env counts must be positive"),
        ({"track": "moon"}, "unknown track 'moon'"),
        ({"iterations": 0}, "iterations must be positive"),
        ({"device": "cuda"}, "no CUDA device"),
    ],
)
def test_bad_config_is_rejected_before_work(change, message):
    if change.get("device") == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    cfg = DroneTrainConfig(**change)
    with pytest.raises(ValueError, match=message):
        resolve_run(cfg, DRONE)


def test_one_train_cli_for_every_task_names_the_task_in_the_run(tmp_path, capsys):
    """``apps.train --task drone`` trains what ``apps.train_drone`` does; the run's config.json names its task,
    the report finds it from there, and a config of another task or no task is refused in one line."""
    from apps.train import main as train
    from tasks import info_of_run

    out = tmp_path / "run"
    flags = "--device cpu --track circle --num-envs 4 --iterations 1 --ppo.num-steps-per-env 8 --eval-every 0"
    train(["--task", "drone", *flags.split(), "--out", str(out)])
    saved = json.loads((out / "config.json").read_text())
    assert saved["task"] == "drone" and info_of_run(out).name == "drone"
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**saved, "task": "quadruped"}))
    with pytest.raises(SystemExit, match="names task 'quadruped': this is the drone app"):
        train(["--task", "drone", "--config", str(other), "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="task must be one of drone, quadruped, got 'walker'"):
        train(["--task", "walker"])
    with pytest.raises(SystemExit, match="--task is required"):
        train(["--device", "cpu"])
    train(["--help"])
    assert "usage: python -m apps.train --task {drone,quadruped}" in capsys.readouterr().out
