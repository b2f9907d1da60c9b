"""tools/policies.py: a grid's trained policies, small enough to bring back from a GPU machine, play as the full
runs do and do not resume."""

import shutil
import tarfile

import pytest
import torch

from apps.play import main as play_main
from apps.train_drone import main as train_main
from learn.io import load_checkpoint
from tests.tiny_runs import trained_drone_run
from tools.policies import main as policies_main

pytestmark = pytest.mark.slow  # a tiny training run and three plays


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return trained_drone_run(tmp_path_factory.mktemp("run"))


def test_a_grids_policies_come_back_small_and_play_but_do_not_resume(run_dir, tmp_path, capsys):
    """tools.policies: the run's policy alone (the same weights and normaliser, not its optimiser or RNG states),
    its config and metrics, in a tarball whose unpacked run plays like the full one; --resume refuses it; a run
    folder without a checkpoint is left out."""
    grid = tmp_path / "grid"
    shutil.copytree(run_dir, grid / "none_s0")
    (grid / "cl_s1").mkdir()
    (grid / "cl_s1" / "config.json").write_text((run_dir / "config.json").read_text())  # no checkpoint yet
    policies_main([str(grid), str(tmp_path / "policies.tgz")])
    out = capsys.readouterr().out
    assert "cl_s1 left out" in out and "policies: 1 runs (none_s0)" in out
    with tarfile.open(tmp_path / "policies.tgz") as tar:
        assert sorted(tar.getnames()) == [
            f"none_s0/{n}" for n in ("POLICY_ONLY", "checkpoint.pt", "config.json", "metrics.jsonl")
        ]
        tar.extractall(tmp_path / "back", filter="data")
    back = tmp_path / "back" / "none_s0"
    full, slim = load_checkpoint(run_dir / "checkpoint.pt"), load_checkpoint(back / "checkpoint.pt")
    assert set(slim) == {"iteration", "policy", "policy_only"} and slim["iteration"] == full["iteration"] == 2
    assert all(torch.equal(slim["policy"][k], v) for k, v in full["policy"].items())
    assert (back / "checkpoint.pt").stat().st_size < (run_dir / "checkpoint.pt").stat().st_size / 2
    play_main([str(run_dir), "--episodes", "3"])
    played_full = capsys.readouterr().out
    play_main([str(back), "--episodes", "3"])
    assert capsys.readouterr().out == played_full
    with pytest.raises(SystemExit, match="holds only a policy"):
        train_main(["--resume", str(back), "--iterations", "3"])
