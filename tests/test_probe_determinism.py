"""apps.probe_determinism: it finds the step at which two runs part, and on the CPU the CL pieces repeat."""

import pytest

from apps import probe_determinism as probe


def test_the_probe_names_the_step_at_which_two_runs_part():
    same = probe.projection_steps("cpu", steps=12)
    assert probe.first_difference(same, probe.projection_steps("cpu", steps=12)) is None
    nudged = probe.projection_steps("cpu", steps=12, perturb_at=7)
    assert probe.first_difference(same, nudged) == 7
    assert same[:7] == nudged[:7] and same[7] != nudged[7]


def test_on_the_cpu_every_piece_repeats_bit_for_bit(capsys):
    assert probe.main(["--device", "cpu", "--steps", "8", "--points", "3000"]) == 0
    out = capsys.readouterr().out
    for name in ("projection step", "k-means, Euclidean", "k-means, spherical", "k-means, CUDA graphs"):
        assert f"{name}: the same bit for bit" in out
    assert "ops PyTorch calls nondeterministic here: 0" in out


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--points", "10"]])
def test_bad_sizes_are_refused(argv, capsys):
    with pytest.raises(SystemExit):
        probe.main(["--device", "cpu", *argv])
    assert "--steps must be >= 1" in capsys.readouterr().err
