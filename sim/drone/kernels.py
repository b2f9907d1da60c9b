"""Warp kernels of the drone-racing task: one fused step (physics, gates, reward, termination, reset, observation)
and the observation refresh used after a restore.

Per-env state is one float32 row of ``STATE_DIM`` values (the layout below); this row is what ``capture`` returns
and ``restore`` writes, so a snapshot is exactly the data the step kernel reads.
"""

from __future__ import annotations

import warp as wp

from sim.drone.quadrotor import QuadModel, RigidState, quad_policy_step
from sim.drone.tracks import TrackData

# Layout of a state row [env, STATE_DIM]; integers are stored as exact float32 values.
POS, QUAT, VEL, OMEGA, MOTORS, PREV_ACTION = 0, 3, 7, 10, 13, 17
PREV_DIST, GATE, PASSED, STEPS = 21, 22, 23, 24
STATE_DIM = 25
NUM_OBS = 18

OUTCOME_NONE, OUTCOME_CRASH, OUTCOME_TIMEOUT, OUTCOME_LAP, OUTCOME_NONFINITE = 0, 1, 2, 3, 4


@wp.struct
class RaceTask:
    """Reward coefficients, limits and the nominal initial distribution."""

    w_progress: float
    w_gate: float
    w_rate: float
    w_action_rate: float
    crash_penalty: float
    max_steps: int
    laps: int
    start_pos_noise: float
    start_yaw_noise: float
    start_vel_noise: float
    hover_motor: float
    hover_action: wp.vec4
    tanh_actions: int
    """1: the policy's actions pass through tanh (agile_flight's ``use_tanh_act``); 0: clipped to [-1, 1]."""


@wp.struct
class DroneState:
    """One env's state, unpacked from its row."""

    body: RigidState
    motors: wp.vec4
    prev_action: wp.vec4
    prev_dist: float
    gate: int
    passed: int
    steps: int


@wp.func
def load_vec3(rows: wp.array2d(dtype=wp.float32), i: int, o: int) -> wp.vec3:
    """Columns o..o+2 of row i as a vec3."""
    return wp.vec3(rows[i, o], rows[i, o + 1], rows[i, o + 2])


@wp.func
def load_vec4(rows: wp.array2d(dtype=wp.float32), i: int, o: int) -> wp.vec4:
    """Columns o..o+3 of row i as a vec4."""
    return wp.vec4(rows[i, o], rows[i, o + 1], rows[i, o + 2], rows[i, o + 3])


@wp.func
def load_state(rows: wp.array2d(dtype=wp.float32), i: int) -> DroneState:
    """Env i's drone state from its row of the state array (the layout of the column constants above)."""
    s = DroneState()
    s.body.p = load_vec3(rows, i, POS)
    q = load_vec4(rows, i, QUAT)
    s.body.q = wp.quat(q[0], q[1], q[2], q[3])
    s.body.v = load_vec3(rows, i, VEL)
    s.body.w = load_vec3(rows, i, OMEGA)
    s.motors = load_vec4(rows, i, MOTORS)
    s.prev_action = load_vec4(rows, i, PREV_ACTION)
    s.prev_dist = rows[i, PREV_DIST]
    s.gate = int(rows[i, GATE])
    s.passed = int(rows[i, PASSED])
    s.steps = int(rows[i, STEPS])
    return s


@wp.func
def store_state(rows: wp.array2d(dtype=wp.float32), i: int, s: DroneState):
    """Env i's drone state into its row of the state array (``load_state``'s inverse)."""
    for k in range(3):
        rows[i, POS + k] = s.body.p[k]
        rows[i, VEL + k] = s.body.v[k]
        rows[i, OMEGA + k] = s.body.w[k]
    for k in range(4):
        rows[i, QUAT + k] = s.body.q[k]
        rows[i, MOTORS + k] = s.motors[k]
        rows[i, PREV_ACTION + k] = s.prev_action[k]
    rows[i, PREV_DIST] = s.prev_dist
    rows[i, GATE] = float(s.gate)
    rows[i, PASSED] = float(s.passed)
    rows[i, STEPS] = float(s.steps)


@wp.func
def gate_crossing(track: TrackData, gate: int, p0: wp.vec3, p1: wp.vec3) -> int:
    """Classify the segment p0 -> p1 against a gate: 0 no event, 1 passed (forward, inside the opening),
    2 hit the frame (either direction). Crossing backwards through the opening is no event."""
    c = track.centers[gate]
    r = track.rotations[gate]
    l0 = wp.quat_rotate_inv(r, p0 - c)
    l1 = wp.quat_rotate_inv(r, p1 - c)
    forward = l0[0] < 0.0 and l1[0] >= 0.0
    backward = l0[0] >= 0.0 and l1[0] < 0.0
    result = 0
    if forward or backward:
        t = -l0[0] / (l1[0] - l0[0])
        y = wp.abs(l0[1] + t * (l1[1] - l0[1]))
        z = wp.abs(l0[2] + t * (l1[2] - l0[2]))
        h = track.half_sizes[gate]
        if y <= h[0] and z <= h[1]:
            if forward:
                result = 1
        elif y <= h[0] + track.frame_width and z <= h[1] + track.frame_width:
            result = 2
    return result


@wp.func
def write_observation(track: TrackData, s: DroneState, obs: wp.array2d(dtype=wp.float32), i: int):
    """obs[i] = (4 corners of the next gate relative to the drone, body frame [m]; body linear velocity [m/s];
    body angular velocity [rad/s]). Corner order: (+y+z, -y+z, -y-z, +y-z) in the gate frame."""
    c = track.centers[s.gate]
    r = track.rotations[s.gate]
    h = track.half_sizes[s.gate]
    for k in range(4):
        cy = h[0]
        if k == 1 or k == 2:
            cy = -h[0]
        cz = h[1]
        if k >= 2:
            cz = -h[1]
        corner = c + wp.quat_rotate(r, wp.vec3(0.0, cy, cz))
        rel = wp.quat_rotate_inv(s.body.q, corner - s.body.p)
        for j in range(3):
            obs[i, 3 * k + j] = rel[j]
    v_b = wp.quat_rotate_inv(s.body.q, s.body.v)
    for j in range(3):
        obs[i, 12 + j] = v_b[j]
        obs[i, 15 + j] = s.body.w[j]


@wp.func
def nominal_state(track: TrackData, task: RaceTask, rng: wp.uint32):
    """A draw from the nominal initial distribution (hover near the start, facing the first gate)."""
    s = DroneState()
    noise = wp.vec3(wp.randf(rng), wp.randf(rng), wp.randf(rng)) * 2.0 - wp.vec3(1.0, 1.0, 1.0)
    s.body.p = track.start + task.start_pos_noise * noise
    yaw = track.start_yaw + task.start_yaw_noise * (2.0 * wp.randf(rng) - 1.0)
    s.body.q = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw)
    vnoise = wp.vec3(wp.randf(rng), wp.randf(rng), wp.randf(rng)) * 2.0 - wp.vec3(1.0, 1.0, 1.0)
    s.body.v = task.start_vel_noise * vnoise
    s.body.w = wp.vec3(0.0, 0.0, 0.0)
    s.motors = wp.vec4(task.hover_motor, task.hover_motor, task.hover_motor, task.hover_motor)
    s.prev_action = task.hover_action
    s.gate = 0
    s.passed = 0
    s.steps = 0
    s.prev_dist = wp.length(track.centers[0] - s.body.p)
    return s, rng


@wp.func
def draw_nominal(
    track: TrackData, task: RaceTask, rng_state: wp.array(dtype=wp.uint32), i: int
) -> DroneState:
    """nominal_state with env i's persistent RNG state (advanced in place)."""
    rng = rng_state[i]
    s, rng = nominal_state(track, task, rng)
    rng_state[i] = rng
    return s


@wp.func
def inside_arena(track: TrackData, p: wp.vec3) -> bool:
    """Whether ``p`` [m, world] lies inside the track's arena box."""
    inside = True
    for k in range(3):
        if p[k] < track.bounds_lo[k] or p[k] > track.bounds_hi[k]:
            inside = False
    return inside


@wp.func
def finite_state(s: DroneState) -> bool:
    """Whether every number of the state is finite (one sum tested, NaN and inf propagate into it)."""
    total = wp.dot(s.body.p, s.body.p) + wp.dot(s.body.v, s.body.v) + wp.dot(s.body.w, s.body.w)
    total += wp.dot(s.motors, s.motors) + s.body.q[0] + s.body.q[1] + s.body.q[2] + s.body.q[3]
    return wp.isfinite(total)


@wp.kernel
def drone_step_kernel(
    model: QuadModel,
    track: TrackData,
    task: RaceTask,
    actions: wp.array(dtype=wp.vec4),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
    obs: wp.array2d(dtype=wp.float32),
    reward: wp.array(dtype=wp.float32),
    done: wp.array(dtype=wp.bool),
    time_out: wp.array(dtype=wp.bool),
    outcome: wp.array(dtype=wp.int32),
    episode_steps: wp.array(dtype=wp.int32),
):
    """One policy step of one env: dynamics, gate events, reward, termination and -- if the episode ended --
    a reset to the nominal initial distribution; then the observation of the (possibly new) state."""
    tid = wp.tid()
    s = load_state(rows, tid)
    a = actions[tid]
    for k in range(4):
        if task.tanh_actions != 0:
            a[k] = wp.tanh(a[k])
        else:
            a[k] = wp.clamp(a[k], -1.0, 1.0)
    p0 = s.body.p
    body, motors = quad_policy_step(model, s.body, s.motors, a)
    s.body = body
    s.motors = motors
    s.steps = s.steps + 1

    event = gate_crossing(track, s.gate, p0, body.p)
    dist = wp.length(track.centers[s.gate] - body.p)
    r = task.w_progress * (s.prev_dist - dist)
    lap = False
    if event == 1:
        r += task.w_gate
        s.passed = s.passed + 1
        s.gate = (s.gate + 1) % track.num_gates
        dist = wp.length(track.centers[s.gate] - body.p)
        lap = s.passed >= task.laps * track.num_gates
    s.prev_dist = dist
    da = a - s.prev_action
    r -= task.w_rate * wp.dot(body.w, body.w) + task.w_action_rate * wp.dot(da, da)
    s.prev_action = a

    healthy = finite_state(s)
    crashed = event == 2 or (not inside_arena(track, body.p)) or (not healthy)
    if crashed:
        r -= task.crash_penalty
    if not healthy:
        r = -task.crash_penalty
    timed_out = (not crashed) and (not lap) and s.steps >= task.max_steps

    result = OUTCOME_NONE
    if not healthy:
        result = OUTCOME_NONFINITE
    elif crashed:
        result = OUTCOME_CRASH
    elif lap:
        result = OUTCOME_LAP
    elif timed_out:
        result = OUTCOME_TIMEOUT
    ended = result != OUTCOME_NONE
    reward[tid] = r
    done[tid] = ended
    time_out[tid] = timed_out
    outcome[tid] = result
    episode_steps[tid] = s.steps
    if ended:
        s = draw_nominal(track, task, rng_state, tid)
    store_state(rows, tid, s)
    write_observation(track, s, obs, tid)


@wp.kernel
def drone_reset_kernel(
    track: TrackData,
    task: RaceTask,
    mask: wp.array(dtype=wp.bool),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
    obs: wp.array2d(dtype=wp.float32),
):
    """Reset masked envs to the nominal initial distribution."""
    tid = wp.tid()
    if mask[tid]:
        s = draw_nominal(track, task, rng_state, tid)
        store_state(rows, tid, s)
        write_observation(track, s, obs, tid)


@wp.kernel
def drone_observe_kernel(
    track: TrackData,
    mask: wp.array(dtype=wp.bool),
    rows: wp.array2d(dtype=wp.float32),
    obs: wp.array2d(dtype=wp.float32),
):
    """Recompute the observation of masked envs from their state rows (after a restore)."""
    tid = wp.tid()
    if mask[tid]:
        write_observation(track, load_state(rows, tid), obs, tid)


@wp.kernel
def drone_begin_episode_kernel(mask: wp.array(dtype=wp.bool), rows: wp.array2d(dtype=wp.float32)):
    """Start a new episode from the masked envs' current state: episode timer and lap progress back to zero
    (the next gate stays: a drone restarted mid-track flies a full lap from there)."""
    tid = wp.tid()
    if mask[tid]:
        rows[tid, STEPS] = 0.0
        rows[tid, PASSED] = 0.0
