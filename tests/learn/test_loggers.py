"""The loggers behind the runner: TensorBoard event files carry the same curves as metrics.jsonl, resume purges
the events past the checkpoint, and a logger whose package is missing is refused before any work."""

from __future__ import annotations

import importlib.util

import pytest

from apps.train_drone import DroneTrainConfig, drone_ppo, run_drone
from learn.io import read_metrics
from learn.loggers import TENSORBOARD_DIR, check_logger, scalars


def _tiny(out, iterations, **kw):
    ppo = drone_ppo()
    ppo.num_steps_per_env = 20
    return DroneTrainConfig(
        device="cpu",
        num_envs=8,
        num_eval_envs=8,
        iterations=iterations,
        track="circle",
        out=out,
        eval_every=2,
        save_every=2,
        progress=False,
        ppo=ppo,
        **kw,
    )


def _event_scalars(run_dir) -> dict[str, dict[int, float]]:
    """tag -> step -> value of the scalar events under RUN/tensorboard as TensorBoard shows them (a resumed
    session's purge mark drops the earlier sessions' events from its step on)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / TENSORBOARD_DIR), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="tensorboard not installed")
def test_tensorboard_shows_the_metrics_curves_and_resume_purges_later_events(tmp_path):
    run_dir = tmp_path / "r"
    run_drone(_tiny(run_dir, 3, logger="tensorboard"))
    records = read_metrics(run_dir / "metrics.jsonl")
    events = _event_scalars(run_dir)
    assert [r["iteration"] for r in records] == [1, 2, 3]
    for key in ("train/episode_return", "loss/value_loss", "time/steps_per_s", "eval/return"):
        expected = {r["iteration"]: r[key] for r in records if key in r}
        assert expected, key
        assert events[key].keys() == expected.keys(), key
        for step, value in expected.items():
            assert events[key][step] == pytest.approx(value, rel=1e-6), (key, step)
    assert set(events) == {k for r in records for k in scalars(r)}  # every logged number, nothing else

    # a crash after iteration 3 whose last checkpoint is iteration 2's: resuming writes iteration 3 anew, and
    # TensorBoard shows the new values, not the lost run's (time/steps_per_s differs between the two)
    (run_dir / "checkpoint.prev.pt").replace(run_dir / "checkpoint.pt")
    from learn.config import parse_cli

    lost = records[-1]["time/steps_per_s"]
    run_drone(parse_cli(DroneTrainConfig, ["--resume", str(run_dir), "--iterations", "4"]))
    records = read_metrics(run_dir / "metrics.jsonl")
    events = _event_scalars(run_dir)
    key = "time/steps_per_s"
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    assert sorted(events[key]) == [1, 2, 3, 4]
    for r in records:
        assert events[key][r["iteration"]] == pytest.approx(r[key], rel=1e-6)
    assert events[key][3] != pytest.approx(lost, rel=1e-6)


def test_missing_logger_package_is_a_one_line_error():
    for name in ("wandb", "tensorboard"):
        if importlib.util.find_spec(name) is None:
            with pytest.raises(ValueError, match=f"needs the {name} package"):
                check_logger(name)
    with pytest.raises(ValueError, match="logger must be one of jsonl, tensorboard, wandb"):
        check_logger("csv")


def test_bad_logger_is_rejected_by_the_cli_before_work(capsys):
    from apps.train_drone import main

    with pytest.raises(SystemExit) as e:
        main(["--device", "cpu", "--logger", "csv"])
    assert "error:" in str(e.value) and "logger" in str(e.value)
