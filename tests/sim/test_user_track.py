"""User-defined race tracks: the JSON format, its validation, wide gates in the kernels, and a run on a user track
through train -> resume -> play -> export from the run directory alone (CPU)."""

import json

import numpy as np
import pytest
import torch

from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.drone.tracks import TRACKS, Track, load_track_file, track_from_json
from tests.sim.test_drone_env import classify

TRIANGLE = {
    "name": "triangle",
    "gates": [
        {"center": [4.0, 0.0, 2.0], "yaw_deg": 90.0, "width": 2.5, "height": 1.0},
        {"center": [-2.0, 3.5, 2.0], "yaw_deg": 210.0},
        {"center": [-2.0, -3.5, 2.0], "yaw_deg": 330.0, "width": 1.0, "height": 2.0},
    ],
    "start": [1.0, -3.0, 2.0],
    "arena": {"low": [-8.0, -8.0, 0.0], "high": [8.0, 8.0, 6.0]},
}


def with_gates(**changes):
    data = json.loads(json.dumps(TRIANGLE))
    for key, value in changes.items():
        data[key] = value
    return data


@pytest.mark.parametrize(
    "data, message",
    [
        (with_gates(gates=[]), ">= 1 gate"),
        (with_gates(gates=TRIANGLE["gates"] + [{"center": [4.3, 0.2, 2.0], "yaw_deg": 0.0}]), "overlap"),
        (
            with_gates(gates=[{"center": [0.0, 7.5, 2.0], "yaw_deg": 0.0}]),
            "leaves the arena",
        ),  # frame to y = 8.55
        (with_gates(start=[0.0, 0.0, 9.0]), "start"),
        (with_gates(gates=[{"center": [4.0, 0.0, 2.0], "yaw_deg": 0.0, "width": 0.0}]), "positive"),
        (with_gates(arena={"low": [0, 0, 0], "high": [0, 1, 1]}), "low < high"),
        ({"gates": [{"center": [0, 0, 2]}], "start": [0, 0, 1], "arena": TRIANGLE["arena"]}, "yaw_deg"),
        (with_gates(start=[1.0, 2.0]), "3 coordinates"),
    ],
)
def test_bad_tracks_are_one_line_errors(data, message):
    with pytest.raises(ValueError, match=message):
        track_from_json(data)


def test_track_file_round_trip_and_bad_files(tmp_path):
    path = tmp_path / "triangle.json"
    path.write_text(json.dumps(TRIANGLE))
    track = load_track_file(path)
    assert track.num_gates == 3 and track.name == "triangle"
    np.testing.assert_allclose(track.half_sizes(), [[1.25, 0.5], [0.75, 0.75], [0.5, 1.0]])
    assert track_from_json(track.to_json()) == track
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(ValueError, match="cannot read track file"):
        load_track_file(tmp_path / "bad.json")


def test_wide_gate_passes_and_crashes_by_its_own_size():
    """Gate 0 of the triangle is 2.5 m wide and 1 m high: 1.1 m to the side passes, 0.6 m up hits the frame."""
    track = track_from_json(TRIANGLE)
    c, normal, lateral, up = (
        np.array([4.0, 0.0, 2.0]),
        np.array([0.0, 1.0, 0.0]),
        np.array([-1.0, 0, 0]),
        np.eye(3)[2],
    )
    segments = [
        (c - 0.2 * normal + 1.1 * lateral, c + 0.2 * normal + 1.1 * lateral),  # inside the 1.25 m half width
        (c - 0.2 * normal + 0.6 * up, c + 0.2 * normal + 0.6 * up),  # above the 0.5 m half height: frame
        (c - 0.2 * normal + 1.5 * lateral, c + 0.2 * normal + 1.5 * lateral),  # 1.25..1.55: frame
    ]
    assert classify(track, segments) == [1, 2, 2]
    square = Track(name="sq", gate_centers=((4.0, 0.0, 2.0),), gate_yaws_deg=(90.0,), start=(0.0, 0.0, 2.0))
    assert classify(square, segments) == [
        0,
        1,
        0,
    ]  # a 1.5 m gate (frame to 1.05 m): 1.1 m misses, 0.6 m up passes


def test_user_track_run_works_from_the_run_directory_alone(tmp_path, capsys):
    from apps.export import main as export
    from apps.play import main as play
    from apps.train_drone import main as train

    path = tmp_path / "triangle.json"
    path.write_text(json.dumps(TRIANGLE))
    out = tmp_path / "run"
    common = [
        "--device",
        "cpu",
        "--num-envs",
        "8",
        "--num-eval-envs",
        "8",
        "--eval-every",
        "0",
        "--no-progress",
    ]
    train([*common, "--track", str(path), "--iterations", "1", "--save-every", "1", "--out", str(out)])
    saved = json.loads((out / "config.json").read_text())
    assert saved["track_data"]["name"] == "triangle" and len(saved["track_data"]["gates"]) == 3
    path.unlink()  # from here on only the run directory knows the track
    train(["--resume", str(out), "--iterations", "2", "--no-progress"])
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2]
    capsys.readouterr()
    play([str(out), "--episodes", "8"])
    assert "success_rate=" in capsys.readouterr().out
    export([str(out)])
    assert (out / "export" / "policy.onnx").exists()


@pytest.mark.parametrize("name", sorted(TRACKS))
def test_every_built_in_track_passes_validation_and_flies(name):
    """The built-in tracks are what a user gets by default (split_s is the paper's): each must pass the checks a
    user track passes (frames inside the arena, no overlap: split_s' G1 frame reaches to 3 cm above the ground and
    G4 hangs 0.3 m above G5's frame) and give an env that steps."""
    track = TRACKS[name]
    track.validate()
    env = DroneRacingEnv(DroneEnvConfig(), 4, name, "cpu", seed=0)
    obs, _, _, _ = env.step(torch.zeros(4, 4))
    assert torch.isfinite(obs).all()


def _grid_track(n: int, spacing: float) -> dict:
    gates = [{"center": [spacing * (k // 100), spacing * (k % 100), 2.0], "yaw_deg": 0.0} for k in range(n)]
    return {
        "gates": gates,
        "start": [-3.0, 0.0, 2.0],
        "arena": {"low": [-10, -10, 0], "high": [510, 510, 10]},
    }


def test_ten_thousand_gates_validate_and_identical_gates_overlap():
    """The checks are vectorised: a 100 x 100 grid of gates 5 m apart is a valid track, 10 000 gates at one point
    are refused at their first pair, and so are two identical gates at yaw 0 (their flat frame boxes share a
    face). The env then steps the big track (``tests/apps/test_run_directory.py`` trains on one)."""
    big = track_from_json(_grid_track(10_000, 5.0))
    assert big.num_gates == 10_000
    same = _grid_track(10_000, 0.0)
    with pytest.raises(ValueError, match="gates 0 and 1 overlap"):
        track_from_json(same)
    with pytest.raises(ValueError, match="gates 0 and 1 overlap"):
        track_from_json(with_gates(gates=[TRIANGLE["gates"][0] | {"yaw_deg": 0.0}] * 2))
    env = DroneRacingEnv(DroneEnvConfig(), 2, track=big, device="cpu")
    env.reset()
    for _ in range(3):
        env.step(torch.zeros(2, 4))
    assert torch.isfinite(env.obs).all()
