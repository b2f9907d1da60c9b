"""Play, export (TorchScript + ONNX run by onnxruntime) and Rerun recording of a trained run."""

import numpy as np
import onnxruntime as ort
import pytest
import torch

from apps.export import main as export_main
from apps.play import load_policy
from apps.play import main as play_main
from learn.export import DeployedActor
from tests.tiny_runs import trained_drone_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return trained_drone_run(tmp_path_factory.mktemp("run"))


def test_export_matches_torch_outputs(run_dir, tmp_path):
    export_main([str(run_dir), "--out", str(tmp_path)])
    _, _, policy = load_policy(run_dir, "cpu")
    obs = torch.randn(7, 18, generator=torch.Generator().manual_seed(0)) * 3
    with torch.no_grad():
        expected = policy.act_inference(obs).numpy()
    assert policy.obs_normalizer.count > 0  # the normaliser is part of what is exported
    sess = ort.InferenceSession(str(tmp_path / "policy.onnx"))
    (onnx_out,) = sess.run(["actions"], {"obs": obs.numpy()})
    np.testing.assert_allclose(onnx_out, expected, rtol=1e-5, atol=1e-5)
    ts = torch.jit.load(str(tmp_path / "policy.pt"))
    np.testing.assert_allclose(ts(obs).detach().numpy(), expected, rtol=1e-6, atol=1e-6)
    assert isinstance(DeployedActor(policy)(obs), torch.Tensor)


def test_play_prints_metrics_and_records(run_dir, tmp_path, capsys):
    rrd = tmp_path / "play.rrd"
    play_main([str(run_dir), "--episodes", "6", "--rerun", str(rrd)])
    out = capsys.readouterr().out
    assert "success_rate=" in out and "lap_time=" in out
    from rerun.chunk import RrdReader

    store = RrdReader(str(rrd)).stream().collect()
    gates = list(store.stream().filter(content="/scene/gates", components="Boxes3D:centers"))
    assert gates, "gates not logged"
    centers = gates[0].to_record_batch().column("Boxes3D:centers").to_pylist()[0]
    assert len(centers) == 4  # the circle track's gates
    strips = list(store.stream().filter(content="/episodes/trajectories", components="LineStrips3D:strips"))
    assert strips and 1 <= len(strips[0].to_record_batch().column("LineStrips3D:strips").to_pylist()[0]) <= 6


def test_play_draws_a_still_of_the_chosen_env_and_checks_it_first(run_dir, tmp_path, capsys):
    still = tmp_path / "still.png"
    play_main([str(run_dir), "--episodes", "3", "--still-env", "2", "--still", str(still)])
    assert f"still: {still}" in capsys.readouterr().out and still.stat().st_size > 10_000
    with pytest.raises(SystemExit, match="--still-env must be in"):
        play_main([str(run_dir), "--episodes", "3", "--still-env", "3", "--still", str(still)])


def test_play_rejects_a_run_without_checkpoint(tmp_path):
    with pytest.raises(SystemExit):
        play_main([str(tmp_path)])


def test_evaluation_reads_the_device_every_few_steps_with_the_same_figures(run_dir):
    """Testing "every env has ended" every 8 steps instead of every step: the same returns, lengths, success
    rate and lap time (the steps past the last end are masked), from the trained drone policy on the circle."""
    from apps.train_drone import make_play_env
    from learn.evaluate import evaluate_first_episodes

    _, cfg, policy = load_policy(run_dir, "cpu")
    every_step = evaluate_first_episodes(make_play_env(cfg, 16, "cpu", 7), policy, check_every=1)
    every_8 = evaluate_first_episodes(make_play_env(cfg, 16, "cpu", 7), policy, check_every=8)
    assert every_8 == pytest.approx(every_step, nan_ok=True)
    # the loop ended early (every env crashed or finished before the time limit), so the test mattered
    assert 1 < every_step["eval/episode_length"] < make_play_env(cfg, 1, "cpu", 0).max_episode_length
