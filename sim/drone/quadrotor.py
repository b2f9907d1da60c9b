"""Quadrotor dynamics as Warp functions: CTBR action mapping, body-rate controller, motor lag, RK4.

Conventions (used throughout ``sim/``):
- world frame: x forward, y left, z up [m]; gravity along -z.
- attitude: Warp's ``wp.quat`` with components ordered **(x, y, z, w)**, rotating body -> world.
- linear velocity ``vel`` in the world frame [m/s]; angular velocity ``omega`` in the body frame [rad/s].
- motor speeds [rad/s]; motor i sits at ``arm_x[i], arm_y[i]`` in the body frame.

The model values default to Flightmare / agile_flight's racing quadrotor. One policy step of ``policy_dt`` is split
into ``ceil(policy_dt / max_substep_dt)`` substeps; each substep runs the rate controller, advances the motors with
the exact first-order lag and integrates the rigid body with RK4 under the resulting (constant) wrench.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from sim.checks import finite, non_negative, positive, require


@dataclass(kw_only=True)
class QuadrotorParams:
    """Physical and control parameters of the quadrotor (SI units)."""

    mass: float = 0.752
    """Total mass [kg]."""
    inertia: tuple[float, float, float] = (0.0025, 0.0021, 0.0043)
    """Diagonal of the body inertia [kg m^2]."""
    arm_x: tuple[float, float, float, float] = (0.075, -0.075, -0.075, 0.075)
    """Rotor x positions in the body frame [m]."""
    arm_y: tuple[float, float, float, float] = (-0.10, 0.10, -0.10, 0.10)
    """Rotor y positions in the body frame [m]."""
    spin: tuple[float, float, float, float] = (-1.0, -1.0, 1.0, 1.0)
    """Rotor spin signs: yaw torque of rotor i is kappa * spin[i] * thrust[i] (diagonal pairs share a sign)."""
    kappa: float = 0.022
    """Rotor torque-to-thrust ratio [m]."""
    thrust_coef: float = 1.562522e-6
    """Rotor thrust = thrust_coef * omega^2 [N s^2]."""
    motor_omega_min: float = 150.0
    """Minimum motor speed [rad/s]."""
    motor_omega_max: float = 2800.0
    """Maximum motor speed [rad/s]."""
    motor_thrust_max: float = 8.5
    """Maximum thrust per rotor [N]."""
    motor_tau: float = 0.033
    """Motor time constant of the first-order lag [s]."""
    rate_gain: tuple[float, float, float] = (20.0, 20.0, 40.0)
    """Body-rate controller gains K (torque = J K (omega_cmd - omega) + omega x J omega) [1/s]."""
    rate_max: tuple[float, float, float] = (10.0, 10.0, 4.0)
    """Body rates commanded at action +-1 [rad/s]."""
    drag: float = 0.0
    """Linear drag: acceleration -drag * vel [1/s]."""
    gravity: float = 9.81
    """Gravitational acceleration [m/s^2]."""
    policy_dt: float = 0.02
    """Duration of one policy step [s] (50 Hz)."""
    max_substep_dt: float = 0.0025
    """Upper bound on the integration substep [s]."""

    def validate(self, prefix: str = "quad.") -> None:
        """One-line errors for parameters no quadrotor has (non-positive masses, inertias, time constants...)."""
        positive(self, "mass", "inertia", "thrust_coef", "motor_omega_max", "motor_thrust_max", prefix=prefix)
        positive(self, "motor_tau", "rate_gain", "rate_max", "policy_dt", "max_substep_dt", prefix=prefix)
        non_negative(self, "kappa", "motor_omega_min", "drag", "gravity", prefix=prefix)
        finite(self, "arm_x", "arm_y", "spin", prefix=prefix)
        require(
            prefix + "motor_omega_min",
            self.motor_omega_min,
            self.motor_omega_min < self.motor_omega_max,
            f"< motor_omega_max ({self.motor_omega_max})",
        )
        hover = self.mass * self.gravity
        require(
            prefix + "motor_thrust_max",
            self.motor_thrust_max,
            4 * self.motor_thrust_max > hover,
            f"> mass * gravity / 4 = {hover / 4:.3g} N (the drone must be able to hover)",
        )

    @property
    def num_substeps(self) -> int:
        return max(1, math.ceil(self.policy_dt / self.max_substep_dt - 1e-9))

    @property
    def thrust_acc_max(self) -> float:
        """Mass-normalised collective thrust at action +1 [m/s^2]: 4 * F_max / m."""
        return 4.0 * self.motor_thrust_max / self.mass

    def allocation(self) -> np.ndarray:
        """4x4 matrix mapping rotor thrusts f [N] to (collective thrust [N], body torque [N m])."""
        f_to_wrench = np.array(
            [
                [1.0, 1.0, 1.0, 1.0],
                list(self.arm_y),
                [-x for x in self.arm_x],
                [self.kappa * s for s in self.spin],
            ]
        )
        return f_to_wrench

    def hover_motor_speed(self) -> float:
        """Motor speed that holds the vehicle still [rad/s]."""
        return math.sqrt(self.mass * self.gravity / 4.0 / self.thrust_coef)

    def hover_action(self) -> np.ndarray:
        """CTBR action (in [-1, 1]) that commands hover."""
        return np.array([2.0 * self.gravity / self.thrust_acc_max - 1.0, 0.0, 0.0, 0.0], dtype=np.float32)

    def to_warp(self) -> QuadModel:
        m = QuadModel()
        m.mass = self.mass
        m.inertia = wp.vec3(*self.inertia)
        m.inertia_inv = wp.vec3(*(1.0 / j for j in self.inertia))
        m.rate_gain = wp.vec3(*self.rate_gain)
        alloc = self.allocation()
        m.alloc = wp.mat44(*alloc.flatten().tolist())
        m.alloc_inv = wp.mat44(*np.linalg.inv(alloc).flatten().tolist())
        m.thrust_coef = self.thrust_coef
        m.motor_omega_min = self.motor_omega_min
        m.motor_omega_max = self.motor_omega_max
        m.motor_thrust_max = self.motor_thrust_max
        dt_sub = self.policy_dt / self.num_substeps
        m.motor_decay = math.exp(-dt_sub / self.motor_tau)
        m.drag = self.drag
        m.gravity = self.gravity
        m.dt_sub = dt_sub
        m.num_substeps = self.num_substeps
        m.thrust_acc_max = self.thrust_acc_max
        m.rate_max = wp.vec3(*self.rate_max)
        return m


@wp.struct
class QuadModel:
    """Device copy of :class:`QuadrotorParams` with derived quantities precomputed."""

    mass: float
    inertia: wp.vec3
    inertia_inv: wp.vec3
    rate_gain: wp.vec3
    alloc: wp.mat44
    alloc_inv: wp.mat44
    thrust_coef: float
    motor_omega_min: float
    motor_omega_max: float
    motor_thrust_max: float
    motor_decay: float
    drag: float
    gravity: float
    dt_sub: float
    num_substeps: int
    thrust_acc_max: float
    rate_max: wp.vec3


@wp.struct
class RigidState:
    """Rigid-body state; also used for its time derivative (then ``q`` holds dq/dt)."""

    p: wp.vec3
    q: wp.quat
    v: wp.vec3
    w: wp.vec3


@wp.func
def rigid_derivative(model: QuadModel, s: RigidState, thrust: float, torque: wp.vec3) -> RigidState:
    """Time derivative of the rigid body under a body-z thrust [N] and body torque [N m]."""
    d = RigidState()
    d.p = s.v
    acc_thrust = wp.quat_rotate(s.q, wp.vec3(0.0, 0.0, thrust / model.mass))
    d.v = acc_thrust + wp.vec3(0.0, 0.0, -model.gravity) - model.drag * s.v
    d.q = 0.5 * (s.q * wp.quat(s.w[0], s.w[1], s.w[2], 0.0))
    jw = wp.cw_mul(model.inertia, s.w)
    d.w = wp.cw_mul(model.inertia_inv, torque - wp.cross(s.w, jw))
    return d


@wp.func
def rigid_axpy(s: RigidState, d: RigidState, h: float) -> RigidState:
    """s + h * d, field by field."""
    r = RigidState()
    r.p = s.p + h * d.p
    r.q = s.q + h * d.q
    r.v = s.v + h * d.v
    r.w = s.w + h * d.w
    return r


@wp.func
def rk4_step(model: QuadModel, s: RigidState, thrust: float, torque: wp.vec3, dt: float) -> RigidState:
    """One classical RK4 step of length dt [s] with a constant wrench; the quaternion is renormalised."""
    k1 = rigid_derivative(model, s, thrust, torque)
    k2 = rigid_derivative(model, rigid_axpy(s, k1, 0.5 * dt), thrust, torque)
    k3 = rigid_derivative(model, rigid_axpy(s, k2, 0.5 * dt), thrust, torque)
    k4 = rigid_derivative(model, rigid_axpy(s, k3, dt), thrust, torque)
    r = RigidState()
    h = dt / 6.0
    r.p = s.p + h * (k1.p + 2.0 * k2.p + 2.0 * k3.p + k4.p)
    r.q = wp.normalize(s.q + h * (k1.q + 2.0 * k2.q + 2.0 * k3.q + k4.q))
    r.v = s.v + h * (k1.v + 2.0 * k2.v + 2.0 * k3.v + k4.v)
    r.w = s.w + h * (k1.w + 2.0 * k2.w + 2.0 * k3.w + k4.w)
    return r


@wp.func
def command_from_action(model: QuadModel, action: wp.vec4):
    """CTBR action in [-1, 1]^4 -> (mass-normalised collective thrust [m/s^2], body-rate command [rad/s])."""
    a0 = wp.clamp(action[0], -1.0, 1.0)
    rates = wp.vec3(
        wp.clamp(action[1], -1.0, 1.0), wp.clamp(action[2], -1.0, 1.0), wp.clamp(action[3], -1.0, 1.0)
    )
    return 0.5 * (a0 + 1.0) * model.thrust_acc_max, wp.cw_mul(rates, model.rate_max)


@wp.func
def motor_speed_targets(model: QuadModel, w: wp.vec3, acc_cmd: float, rate_cmd: wp.vec3) -> wp.vec4:
    """Body-rate controller + allocation: the motor speeds [rad/s] that realise the commanded wrench."""
    jw = wp.cw_mul(model.inertia, w)
    torque = wp.cw_mul(model.inertia, wp.cw_mul(model.rate_gain, rate_cmd - w)) + wp.cross(w, jw)
    wrench = wp.vec4(model.mass * acc_cmd, torque[0], torque[1], torque[2])
    f = model.alloc_inv * wrench
    f_min = model.thrust_coef * model.motor_omega_min * model.motor_omega_min
    target = wp.vec4()
    for i in range(4):
        fi = wp.clamp(f[i], f_min, model.motor_thrust_max)
        target[i] = wp.sqrt(fi / model.thrust_coef)
    return target


@wp.func
def motor_lag(model: QuadModel, motors: wp.vec4, target: wp.vec4) -> wp.vec4:
    """Exact solution of d(omega)/dt = (target - omega) / tau over one substep, clamped to the motor range."""
    out = wp.vec4()
    for i in range(4):
        wi = target[i] + (motors[i] - target[i]) * model.motor_decay
        out[i] = wp.clamp(wi, model.motor_omega_min, model.motor_omega_max)
    return out


@wp.func
def rotor_wrench(model: QuadModel, motors: wp.vec4) -> wp.vec4:
    """(collective thrust [N], body torque [N m]) produced by the rotors at the given speeds."""
    f = wp.vec4()
    for i in range(4):
        f[i] = wp.min(model.thrust_coef * motors[i] * motors[i], model.motor_thrust_max)
    return model.alloc * f


@wp.func
def quad_policy_step(model: QuadModel, s: RigidState, motors: wp.vec4, action: wp.vec4):
    """Advance the vehicle by one policy step (all substeps fused); returns (rigid state, motor speeds)."""
    acc_cmd, rate_cmd = command_from_action(model, action)
    x = s
    m = motors
    for _ in range(model.num_substeps):
        target = motor_speed_targets(model, x.w, acc_cmd, rate_cmd)
        m = motor_lag(model, m, target)
        wrench = rotor_wrench(model, m)
        x = rk4_step(model, x, wrench[0], wp.vec3(wrench[1], wrench[2], wrench[3]), model.dt_sub)
    return x, m


@wp.kernel
def quad_physics_kernel(
    model: QuadModel,
    actions: wp.array(dtype=wp.vec4),
    pos: wp.array(dtype=wp.vec3),
    quat: wp.array(dtype=wp.quat),
    vel: wp.array(dtype=wp.vec3),
    omega: wp.array(dtype=wp.vec3),
    motors: wp.array(dtype=wp.vec4),
):
    """Physics only: one policy step per env, in place. Used by the dynamics tests and the benchmark."""
    tid = wp.tid()
    s = RigidState()
    s.p = pos[tid]
    s.q = quat[tid]
    s.v = vel[tid]
    s.w = omega[tid]
    s_new, m_new = quad_policy_step(model, s, motors[tid], actions[tid])
    pos[tid] = s_new.p
    quat[tid] = s_new.q
    vel[tid] = s_new.v
    omega[tid] = s_new.w
    motors[tid] = m_new


@dataclass
class QuadrotorBatch:
    """Bare vehicle state of ``n`` quadrotors as Warp arrays, for physics-only use (tests, benchmarks)."""

    params: QuadrotorParams
    n: int
    device: str = "cpu"
    model: QuadModel = field(init=False)

    def __post_init__(self) -> None:
        self.model = self.params.to_warp()
        hover = self.params.hover_motor_speed()
        with wp.ScopedDevice(self.device):
            self.pos = wp.zeros(self.n, dtype=wp.vec3)
            self.quat = wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (self.n, 1)), dtype=wp.quat)
            self.vel = wp.zeros(self.n, dtype=wp.vec3)
            self.omega = wp.zeros(self.n, dtype=wp.vec3)
            self.motors = wp.array(np.full((self.n, 4), hover), dtype=wp.vec4)
            self.actions = wp.zeros(self.n, dtype=wp.vec4)

    def step(self) -> None:
        """Advance every vehicle by one policy step with the actions in ``self.actions``."""
        wp.launch(
            quad_physics_kernel,
            dim=self.n,
            inputs=[self.model, self.actions, self.pos, self.quat, self.vel, self.omega, self.motors],
            device=self.device,
        )
