"""legged_gym's ANYdrive 3 actuator network: the drive model its ANYmal C task actually runs.

Per joint, every physics substep: x = [target_q - q, qd] * in_scale, a 2-layer LSTM (hidden 8, PyTorch's gate
order i, f, g, o) carries its own recurrent state, torque [N m] = out_scale * (w_out . h_top + b_out). The weights
(``sim/quadruped/data/anydrive_v3_lstm.npz``, from legged_gym's ``anydrive_v3_lstm.pt``, BSD-3: see the NOTICE file
beside it) are loaded once into a ``wp.struct``; the state is an array [env, joint, STATE_SIZE] owned by the env, zeroed
for an env when it resets or is restored (legged_gym zeroes it on reset).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import warp as wp

WEIGHTS = Path(__file__).parent / "data" / "anydrive_v3_lstm.npz"
HIDDEN = 8
GATES = 4 * HIDDEN
STATE_SIZE = 4 * HIDDEN
"""Recurrent state of one joint: h of layer 0, c of layer 0, h of layer 1, c of layer 1."""
vec_h = wp.types.vector(length=HIDDEN, dtype=wp.float32)


@wp.struct
class ActuatorNet:
    """Weights of the LSTM; the two PyTorch bias vectors of a layer are stored summed."""

    in_scale_err: float
    in_scale_vel: float
    out_scale: float
    w_ih0: wp.array2d(dtype=wp.float32)
    """(GATES, 2)"""
    w_hh0: wp.array2d(dtype=wp.float32)
    """(GATES, HIDDEN)"""
    b0: wp.array(dtype=wp.float32)
    w_ih1: wp.array2d(dtype=wp.float32)
    w_hh1: wp.array2d(dtype=wp.float32)
    b1: wp.array(dtype=wp.float32)
    w_out: wp.array(dtype=wp.float32)
    """(HIDDEN,)"""
    b_out: float


def load_weights(path: Path = WEIGHTS) -> dict[str, np.ndarray]:
    """The network's arrays as float32 numpy (the npz's PyTorch names)."""
    if not path.exists():
        raise FileNotFoundError(f"actuator network weights not found: {path}")
    with np.load(path) as d:
        return {k: d[k].astype(np.float32) for k in d.files}


def actuator_net(device: str, path: Path = WEIGHTS) -> ActuatorNet:
    """The weights as a Warp struct on ``device``."""
    w = load_weights(path)
    net = ActuatorNet()
    net.in_scale_err, net.in_scale_vel = (float(v) for v in w["in_scale"].ravel())
    net.out_scale = float(w["out_scale"][0])
    for layer in (0, 1):
        setattr(net, f"w_ih{layer}", wp.array(w[f"lstm_weight_ih_l{layer}"], device=device))
        setattr(net, f"w_hh{layer}", wp.array(w[f"lstm_weight_hh_l{layer}"], device=device))
        bias = w[f"lstm_bias_ih_l{layer}"] + w[f"lstm_bias_hh_l{layer}"]
        setattr(net, f"b{layer}", wp.array(bias, device=device))
    net.w_out = wp.array(w["linear_weight"].ravel(), device=device)
    net.b_out = float(w["linear_bias"][0])
    return net


@wp.func
def sigmoid(x: float) -> float:
    """The logistic function (the LSTM's gates)."""
    return 1.0 / (1.0 + wp.exp(-x))


@wp.func
def lstm_layer(
    w_ih: wp.array2d(dtype=wp.float32),
    w_hh: wp.array2d(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    x: vec_h,
    num_in: int,
    state: wp.array3d(dtype=wp.float32),
    e: int,
    j: int,
    offset: int,
) -> vec_h:
    """One LSTM cell step on input x (its first num_in entries); reads and writes h, c at state[e, j, offset:];
    returns the new h."""
    h = vec_h()
    for m in range(HIDDEN):
        h[m] = state[e, j, offset + m]
    h_new = vec_h()
    for k in range(HIDDEN):
        g = wp.vec4(b[k], b[HIDDEN + k], b[2 * HIDDEN + k], b[3 * HIDDEN + k])  # i, f, g, o
        for m in range(num_in):
            g += x[m] * wp.vec4(
                w_ih[k, m], w_ih[HIDDEN + k, m], w_ih[2 * HIDDEN + k, m], w_ih[3 * HIDDEN + k, m]
            )
        for m in range(HIDDEN):
            g += h[m] * wp.vec4(
                w_hh[k, m], w_hh[HIDDEN + k, m], w_hh[2 * HIDDEN + k, m], w_hh[3 * HIDDEN + k, m]
            )
        c = sigmoid(g[1]) * state[e, j, offset + HIDDEN + k] + sigmoid(g[0]) * wp.tanh(g[2])
        h_new[k] = sigmoid(g[3]) * wp.tanh(c)
        state[e, j, offset + HIDDEN + k] = c
    for k in range(HIDDEN):
        state[e, j, offset + k] = h_new[k]
    return h_new


@wp.func
def actuator_net_torque(
    net: ActuatorNet, pos_error: float, vel: float, state: wp.array3d(dtype=wp.float32), e: int, j: int
) -> float:
    """Torque [N m] of joint j of env e for position error target - q [rad] and speed qd [rad/s]; advances
    that joint's recurrent state by one substep."""
    x = vec_h()
    x[0] = pos_error * net.in_scale_err
    x[1] = vel * net.in_scale_vel
    h0 = lstm_layer(net.w_ih0, net.w_hh0, net.b0, x, 2, state, e, j, 0)
    h1 = lstm_layer(net.w_ih1, net.w_hh1, net.b1, h0, HIDDEN, state, e, j, 2 * HIDDEN)
    y = net.b_out
    for k in range(HIDDEN):
        y += net.w_out[k] * h1[k]
    return net.out_scale * y


@wp.kernel
def actuator_net_sequence_kernel(
    net: ActuatorNet,
    inputs: wp.array3d(dtype=wp.float32),
    state: wp.array3d(dtype=wp.float32),
    torque: wp.array2d(dtype=wp.float32),
):
    """Run the net over a sequence: inputs [seq, step, 2] (error, speed) -> torque [seq, step]; one thread per
    sequence (state [seq, 1, STATE_SIZE]). For checking the network against its references."""
    s = wp.tid()
    for t in range(inputs.shape[1]):
        torque[s, t] = actuator_net_torque(net, inputs[s, t, 0], inputs[s, t, 1], state, s, 0)


def run_sequences(net: ActuatorNet, inputs: np.ndarray, device: str = "cpu") -> np.ndarray:
    """Torques [N m] (S, T) of the net for input sequences (S, T, 2) of (target - q [rad], qd [rad/s]), each
    from a zero state."""
    x = wp.array(np.asarray(inputs, np.float32), dtype=wp.float32, device=device)
    state = wp.zeros((x.shape[0], 1, STATE_SIZE), dtype=wp.float32, device=device)
    out = wp.zeros((x.shape[0], x.shape[1]), dtype=wp.float32, device=device)
    wp.launch(actuator_net_sequence_kernel, x.shape[0], inputs=[net, x, state, out], device=device)
    return out.numpy()


def reference_torques(inputs: np.ndarray, path: Path = WEIGHTS) -> np.ndarray:
    """The same as ``run_sequences`` in float64 numpy, written from PyTorch's LSTM equations (the test oracle)."""
    w = {k: v.astype(np.float64) for k, v in load_weights(path).items()}
    x = np.asarray(inputs, np.float64) * w["in_scale"].reshape(1, 1, 2)
    s, t = x.shape[:2]
    h = [np.zeros((s, HIDDEN)), np.zeros((s, HIDDEN))]
    c = [np.zeros((s, HIDDEN)), np.zeros((s, HIDDEN))]
    out = np.zeros((s, t))
    for step in range(t):
        layer_in = x[:, step]
        for layer in (0, 1):
            gates = (
                layer_in @ w[f"lstm_weight_ih_l{layer}"].T
                + w[f"lstm_bias_ih_l{layer}"]
                + h[layer] @ w[f"lstm_weight_hh_l{layer}"].T
                + w[f"lstm_bias_hh_l{layer}"]
            )
            i, f, g, o = np.split(gates, 4, axis=1)
            sig = lambda z: 1.0 / (1.0 + np.exp(-z))  # noqa: E731
            c[layer] = sig(f) * c[layer] + sig(i) * np.tanh(g)
            h[layer] = sig(o) * np.tanh(c[layer])
            layer_in = h[layer]
        out[:, step] = w["out_scale"][0] * (h[1] @ w["linear_weight"].ravel() + w["linear_bias"][0])
    return out
