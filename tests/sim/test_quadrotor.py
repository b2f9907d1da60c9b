"""Quadrotor dynamics against closed forms (CPU device)."""

import math

import numpy as np
import pytest
import warp as wp

from sim.drone.quadrotor import QuadModel, QuadrotorBatch, QuadrotorParams, RigidState, rk4_step


def run(batch: QuadrotorBatch, action: np.ndarray, steps: int) -> None:
    batch.actions.assign(np.tile(action.astype(np.float32), (batch.n, 1)))
    for _ in range(steps):
        batch.step()


def test_substeps_and_action_range():
    p = QuadrotorParams()
    assert p.num_substeps == 8  # 20 ms / 2.5 ms
    assert p.thrust_acc_max == pytest.approx(4 * 8.5 / 0.752)
    assert p.hover_motor_speed() == pytest.approx(math.sqrt(0.752 * 9.81 / 4 / 1.562522e-6))


def test_hover_equilibrium():
    p = QuadrotorParams()
    b = QuadrotorBatch(p, 3)
    run(b, p.hover_action(), steps=100)  # 2 s
    assert np.abs(b.pos.numpy()).max() < 1e-3
    assert np.abs(b.vel.numpy()).max() < 1e-3
    np.testing.assert_allclose(b.motors.numpy(), p.hover_motor_speed(), rtol=1e-4)


def test_free_fall():
    p = QuadrotorParams(motor_omega_min=0.0)
    b = QuadrotorBatch(p, 2)
    b.motors.zero_()
    run(b, np.array([-1.0, 0.0, 0.0, 0.0]), steps=10)  # 0.2 s with zero thrust
    t = 10 * p.policy_dt
    z = b.pos.numpy()[:, 2]
    np.testing.assert_allclose(z, -0.5 * 9.81 * t * t, rtol=1e-5)
    np.testing.assert_allclose(b.vel.numpy()[:, 2], -9.81 * t, rtol=1e-5)


@pytest.mark.parametrize("axis", [1, 2, 3])
def test_rate_controller_reaches_commanded_rates(axis):
    p = QuadrotorParams()
    b = QuadrotorBatch(p, 1)
    action = p.hover_action()
    action[axis] = 0.2
    run(b, action, steps=15)  # 0.3 s
    target = 0.2 * p.rate_max[axis - 1]
    w = b.omega.numpy()[0]
    assert w[axis - 1] == pytest.approx(target, rel=0.03)
    others = [i for i in range(3) if i != axis - 1]
    assert np.abs(w[others]).max() < 0.02 * target


def test_motor_lag_matches_closed_form():
    p = QuadrotorParams()
    b = QuadrotorBatch(p, 1)
    b.motors.fill_(600.0)
    a0 = 0.2
    steps = 3
    run(b, np.array([a0, 0.0, 0.0, 0.0]), steps)
    acc = 0.5 * (a0 + 1.0) * p.thrust_acc_max
    target = math.sqrt(p.mass * acc / 4.0 / p.thrust_coef)
    t = steps * p.policy_dt
    expected = target + (600.0 - target) * math.exp(-t / p.motor_tau)
    np.testing.assert_allclose(b.motors.numpy()[0], expected, rtol=2e-5)


@wp.kernel
def spin_kernel(
    model: QuadModel, q0: wp.quat, w0: wp.vec3, steps: int, dt: float, out: wp.array(dtype=wp.quat)
):
    s = RigidState()
    s.p = wp.vec3(0.0)
    s.q = q0
    s.v = wp.vec3(0.0)
    s.w = w0
    for _ in range(steps):
        s = rk4_step(model, s, 0.0, wp.vec3(0.0), dt)
    out[0] = s.q


def quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def test_rk4_matches_analytic_rotation():
    """Torque-free spin of an isotropic body: omega is constant, q(t) = q0 * exp(omega t / 2) (body frame)."""
    model = QuadrotorParams(inertia=(0.003, 0.003, 0.003)).to_warp()
    half = 0.3
    q0 = np.array([math.sin(half), 0.0, 0.0, math.cos(half)])
    w = np.array([1.0, 2.0, -0.5])
    steps, dt = 200, 0.0025
    out = wp.zeros(1, dtype=wp.quat)
    wp.launch(spin_kernel, 1, inputs=[model, wp.quat(*q0), wp.vec3(*w), steps, dt, out])
    t = steps * dt
    angle = np.linalg.norm(w) * t
    axis = w / np.linalg.norm(w)
    dq = np.array([*(axis * math.sin(angle / 2)), math.cos(angle / 2)])
    expected = quat_mul(q0, dq)
    np.testing.assert_allclose(out.numpy()[0], expected, atol=2e-6)
