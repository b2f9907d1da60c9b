"""apps.probe.determinism: it finds the step at which two runs part, and on the CPU the CL pieces repeat."""

import pytest
import torch

from apps.probe import determinism as probe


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


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="a CUDA device: the probe's GPU path (issue 47)")
def test_on_cuda_the_probe_runs_every_piece(capsys):
    """CPU-only suites did not see that the probe handed a CUDA generator to the CPU draws of the seeding; on a
    GPU machine it must at least run to its verdict (0: every piece repeats, 1: it names the parting step)."""
    assert probe.main(["--device", "cuda", "--steps", "8", "--points", "3000"]) in (0, 1)
    assert "k-means, CUDA graphs" in capsys.readouterr().out


def test_the_seeding_draws_where_its_generator_lives():
    """A generator of the points' device or of the CPU gives the seeding its draws (the CUDA case runs there)."""
    from buffer.kmeans import seeding_draws

    a = seeding_draws(8, torch.Generator().manual_seed(1), "cpu")
    b = seeding_draws(8, torch.Generator(device="cpu").manual_seed(1), torch.device("cpu"))
    assert a.shape == (8, 2 + 2) and torch.equal(a, b)
    idx = seeding_draws(4, torch.Generator().manual_seed(1), "cpu", m=10, seeding="random")
    assert idx.unique().numel() == 4 and int(idx.max()) < 10
