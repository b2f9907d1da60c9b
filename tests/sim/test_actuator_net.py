"""legged_gym's ANYdrive 3 actuator network in Warp: its published reference values, a float64 oracle of PyTorch's
LSTM equations, and the drive's stiffness and damping (CPU)."""

import numpy as np
import pytest

from sim.quadruped.actuator_net import actuator_net, reference_torques, run_sequences


@pytest.fixture(scope="module")
def net():
    return actuator_net("cpu")


def test_reference_values_of_the_shipped_weights(net):
    """One step from a zero state (values of ../shared/data/actuator_net/README.md, legged_gym's .pt file)."""
    x = np.array([[[0.1, 0.0]], [[0.0, 1.0]], [[-0.2, -2.0]]], np.float32)
    np.testing.assert_allclose(run_sequences(net, x)[:, 0], [5.16246, -2.12516, -1.66792], atol=1e-4)


def test_recurrent_sequences_match_the_lstm_equations(net):
    """Random 30-substep sequences: the recurrent state is carried exactly as PyTorch's 2-layer LSTM does."""
    x = np.random.default_rng(0).normal(size=(6, 30, 2)).astype(np.float32) * [0.3, 3.0]
    np.testing.assert_allclose(run_sequences(net, x), reference_torques(x), atol=2e-4)


def test_stiffness_and_damping_of_the_drive(net):
    """A held position error gives ~86-90 N m/rad (after the first few substeps), a held speed ~-5 N m s/rad."""
    err = np.tile(np.array([0.1, 0.0], np.float32), (1, 10, 1))
    k = run_sequences(net, err)[0, 4:] / 0.1
    assert np.all((k > 84.0) & (k < 92.0)), k
    vel = np.array([np.tile([0.0, v], (40, 1)) for v in (1.0, 2.0, -1.0)], np.float32)
    d = run_sequences(net, vel)[:, -1] / vel[:, -1, 1]
    assert np.all((d > -5.3) & (d < -4.3)), d
