"""Warp kernels of legged_gym's rough-terrain locomotion task (Rudin et al. 2021) for ANYmal C on Newton.

Physics state lives in Newton's arrays (``joint_q`` 19 per world: base position [m], quaternion xyzw, 12 joint
angles [rad]; ``joint_qd`` 18 per world: base linear [m/s] and angular [rad/s] velocity, 12 joint rates [rad/s]).
The task's own per-env state is one float32 row of ``TASK_DIM`` values (layout below). A captured state row is
joint_q | joint_qd | task row (``STATE_DIM`` values), so capture/restore are gather/scatter kernels.

Every kernel is one launch over all envs; arrays are laid out [env, ...].
"""

from __future__ import annotations

import warp as wp

from sim.quadruped.actuator_net import ActuatorNet, actuator_net_torque
from sim.quadruped.heightscan import HeightField, on_field, sample_height, scan_height

NUM_JOINTS = 12
COORDS, DOFS = 19, 18  # joint_q / joint_qd entries per world
JOINT_Q0, JOINT_QD0 = 7, 6  # where the 12 joints start in a world's joint_q / joint_qd (after the base)
# task row layout
T_CMD, T_HEADING, T_STEPS, T_AIR, T_CONTACT, T_LAST_ACT, T_LAST_DQ = 0, 3, 4, 5, 9, 13, 25
TASK_DIM = 37
# captured state row layout
S_Q, S_QD, S_TASK = 0, COORDS, COORDS + DOFS
STATE_DIM = COORDS + DOFS + TASK_DIM
NUM_SCAN = 187
NUM_PROPRIO = 48
NUM_OBS = NUM_PROPRIO + NUM_SCAN
# slots of the per-env contact-force table: |F| of base shapes, thighs, shanks; vertical force of the feet [N]
C_BASE, C_THIGH, C_SHANK, C_FOOT = 0, 13, 17, 21
NUM_CONTACT_SLOTS = 25
REWARD_TERMS = (
    "tracking_lin_vel",
    "tracking_ang_vel",
    "lin_vel_z",
    "ang_vel_xy",
    "torques",
    "dof_acc",
    "feet_air_time",
    "collision",
    "action_rate",
)
NUM_TERMS = len(REWARD_TERMS)
vec_terms = wp.types.vector(length=NUM_TERMS, dtype=wp.float32)
OUTCOME_NONE, OUTCOME_FALL, OUTCOME_TIMEOUT, OUTCOME_OFF_FIELD = 0, 1, 2, 3
OUTCOME_NONFINITE = 4  # or diverged
ACTUATOR_PD, ACTUATOR_DC_MOTOR, ACTUATOR_NET = 0, 1, 2
# legged_gym's fixed numbers (code, not config): no air-time reward for planar commands up to 0.1 m/s; the height
# scan reads base height - 0.5 m - terrain height, clipped to +-1 m
AIR_TIME_MIN_COMMAND = 0.1
SCAN_BASE_OFFSET = 0.5
# half length / width [m] of the base footprint whose corners the reset keeps above the terrain
BASE_HALF_LENGTH, BASE_HALF_WIDTH = 0.4, 0.3


@wp.struct
class LocoTask:
    """Coefficients of the task; reward scales are already multiplied by the policy dt (legged_gym)."""

    dt: float
    max_steps: int
    resample_steps: int
    bodies_per_world: int
    kp: float
    kd: float
    effort_limit: float
    actuator: int
    """ACTUATOR_PD: MuJoCo's implicit PD, clipped at effort_limit; ACTUATOR_DC_MOTOR: Isaac Lab's ANYdrive
    DC-motor model (torque-speed limits); ACTUATOR_NET: legged_gym's ANYdrive LSTM (both explicit, joint_f)."""
    saturation_effort: float
    velocity_limit: float
    net_torque_speed: int
    """1: the actuator net's torque is clipped by the torque-speed line too (Isaac Lab), 0: at +-effort_limit."""
    action_scale: float
    action_clip: float
    default_q: wp.array(dtype=wp.float32)
    scales: wp.array(dtype=wp.float32)
    """(NUM_TERMS,) reward scale x dt, in REWARD_TERMS order."""
    tracking_sigma: float
    only_positive: int
    cmd_vx: float
    cmd_vy: float
    cmd_yaw: float
    heading_mode: int
    min_cmd_norm: float
    obs_lin_vel: float
    obs_ang_vel: float
    obs_dof_vel: float
    obs_height: float
    obs_clip: float
    noise_level: float
    noise_dof_pos: float
    noise_dof_vel: float
    noise_lin_vel: float
    noise_ang_vel: float
    noise_gravity: float
    noise_height: float
    reset_dof_lo: float
    reset_dof_hi: float
    reset_xy: float
    reset_vel: float
    base_height: float
    base_contact_force: float
    max_joint_speed: float
    """Beyond these speeds [rad/s, m/s] the state counts as diverged (reset like a non-finite one)."""
    max_base_speed: float
    collision_force: float
    foot_contact_force: float
    air_time_target: float


@wp.struct
class Curriculum:
    """legged_gym's terrain curriculum: env i trains on tile (level[i], column[i]) of the terrain; at each reset
    it moves up a level after walking farther than ``up_distance`` [m] from its origin, down after walking less
    than half of what its command asked for over a whole episode; past the top it goes to a random level."""

    enabled: int
    tile_origins: wp.array2d(dtype=wp.vec3)
    """(rows, cols) platform centres [m]."""
    column: wp.array(dtype=wp.int32)
    level: wp.array(dtype=wp.int32)
    up_distance: float
    episode_s: float


@wp.func
def q_index(env: int, k: int) -> int:
    """Index in Newton's flat joint_q of coordinate k of env's world (0-2 base position, 3-6 xyzw, 7+ joints)."""
    return env * COORDS + k


@wp.func
def qd_index(env: int, k: int) -> int:
    """Index in joint_qd of velocity k of env's world (0-2 base linear, 3-5 angular, 6+ joint rates)."""
    return env * DOFS + k


@wp.func
def joint_q_index(env: int, j: int) -> int:
    """Index in joint_q of joint j's angle (legged_gym's joint order)."""
    return q_index(env, JOINT_Q0 + j)


@wp.func
def joint_qd_index(env: int, j: int) -> int:
    """Index in joint_qd (and joint_f) of joint j's rate."""
    return qd_index(env, JOINT_QD0 + j)


@wp.func
def advance_level(
    cur: Curriculum,
    p: wp.vec3,
    rows: wp.array2d(dtype=wp.float32),
    origins: wp.array(dtype=wp.vec3),
    i: int,
    rng: wp.uint32,
) -> wp.uint32:
    """The curriculum step of env i whose episode ended at base position p; moves its origin to the new tile."""
    o = origins[i]
    dist = wp.sqrt((p[0] - o[0]) * (p[0] - o[0]) + (p[1] - o[1]) * (p[1] - o[1]))
    cmd = wp.sqrt(rows[i, T_CMD + 0] * rows[i, T_CMD + 0] + rows[i, T_CMD + 1] * rows[i, T_CMD + 1])
    up = dist > cur.up_distance
    down = dist < cmd * cur.episode_s * 0.5 and not up
    level = cur.level[i] + wp.where(up, 1, 0) - wp.where(down, 1, 0)
    num_levels = cur.tile_origins.shape[0]
    if level >= num_levels:
        level = wp.randi(rng, 0, num_levels)
    level = wp.max(level, 0)
    cur.level[i] = level
    origins[i] = cur.tile_origins[level, cur.column[i]]
    return rng


@wp.func
def wrap_to_pi(a: float) -> float:
    """An angle [rad] wrapped into (-pi, pi]."""
    return wp.atan2(wp.sin(a), wp.cos(a))


@wp.func
def base_frame(body_q: wp.array(dtype=wp.transform), body_qd: wp.array(dtype=wp.spatial_vector), b: int):
    """Base position [m] (world), attitude, linear / angular velocity [m/s, rad/s] in the base frame."""
    x = body_q[b]
    q = wp.transform_get_rotation(x)
    v = body_qd[b]
    return (
        wp.transform_get_translation(x),
        q,
        wp.quat_rotate_inv(q, wp.spatial_top(v)),
        wp.quat_rotate_inv(q, wp.spatial_bottom(v)),
    )


@wp.func
def yaw_of(q: wp.quat) -> float:
    """The heading [rad] of the body's x axis in the world's xy plane."""
    f = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    return wp.atan2(f[1], f[0])


@wp.func
def resample_command(task: LocoTask, rows: wp.array2d(dtype=wp.float32), i: int, rng: wp.uint32) -> wp.uint32:
    """New command (vx, vy [m/s], yaw rate [rad/s], heading [rad]); planar speeds below min_cmd_norm become 0."""
    vx = wp.randf(rng, -task.cmd_vx, task.cmd_vx)
    vy = wp.randf(rng, -task.cmd_vy, task.cmd_vy)
    yaw = wp.randf(rng, -task.cmd_yaw, task.cmd_yaw)
    heading = wp.randf(rng, -wp.pi, wp.pi)
    if wp.sqrt(vx * vx + vy * vy) <= task.min_cmd_norm:
        vx = 0.0
        vy = 0.0
    rows[i, T_CMD + 0] = vx
    rows[i, T_CMD + 1] = vy
    rows[i, T_CMD + 2] = yaw
    rows[i, T_HEADING] = heading
    return rng


@wp.func
def torque_speed_clip(task: LocoTask, tau: float, qd: float) -> float:
    """``tau`` [N m] within the DC motor's torque-speed line and +-effort_limit: at speed qd the drive gives at
    most saturation (1 - qd / v_limit) in the direction of motion (0 at the velocity limit), at least
    saturation (-1 - qd / v_limit) against it (Isaac Lab's DCMotor clip)."""
    hi = wp.clamp(task.saturation_effort * (1.0 - qd / task.velocity_limit), 0.0, task.effort_limit)
    lo = wp.clamp(task.saturation_effort * (-1.0 - qd / task.velocity_limit), -task.effort_limit, 0.0)
    return wp.clamp(tau, lo, hi)


@wp.func
def drive_clip(task: LocoTask, tau: float, qd: float, speed_line: bool) -> float:
    """``tau`` [N m] clipped by the torque-speed line (``torque_speed_clip``) when ``speed_line``, else at
    +-effort_limit."""
    if speed_line:
        return torque_speed_clip(task, tau, qd)
    return wp.clamp(tau, -task.effort_limit, task.effort_limit)


@wp.func
def motor_torque(task: LocoTask, target: float, q: float, qd: float) -> float:
    """Joint torque [N m] of the PD drive: Kp (target - q) - Kd qd, clipped at +-effort_limit; with the DC-motor
    model by the torque-speed line instead (``drive_clip``)."""
    tau = task.kp * (target - q) - task.kd * qd
    return drive_clip(task, tau, qd, task.actuator == ACTUATOR_DC_MOTOR)


@wp.func
def reward_terms(
    task: LocoTask,
    v_b: wp.vec3,
    w_b: wp.vec3,
    cmd: wp.vec3,
    joint_qd: wp.array(dtype=wp.float32),
    torques: wp.array2d(dtype=wp.float32),
    actions: wp.array2d(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    contact_f: wp.array2d(dtype=wp.float32),
    i: int,
    terms: wp.array2d(dtype=wp.float32),
) -> float:
    """legged_gym's reward terms of env i, scaled, into terms[i, :]; updates the feet air-time / contact memory.
    ``torques`` [env, joint] are the drive's torques of the last substep (legged_gym's ``self.torques``).
    Returns the total (clipped at 0 when only_positive)."""
    e_lin = (cmd[0] - v_b[0]) * (cmd[0] - v_b[0]) + (cmd[1] - v_b[1]) * (cmd[1] - v_b[1])
    e_ang = (cmd[2] - w_b[2]) * (cmd[2] - w_b[2])
    torque_sq = 0.0
    acc_sq = 0.0
    rate_sq = 0.0
    for j in range(NUM_JOINTS):
        qd = joint_qd[joint_qd_index(i, j)]
        tau = torques[i, j]
        torque_sq += tau * tau
        acc = (rows[i, T_LAST_DQ + j] - qd) / task.dt
        acc_sq += acc * acc
        da = rows[i, T_LAST_ACT + j] - actions[i, j]
        rate_sq += da * da
    air_reward = 0.0
    for f in range(4):
        contact = contact_f[i, C_FOOT + f] > task.foot_contact_force
        filt = contact or rows[i, T_CONTACT + f] > 0.5
        air = rows[i, T_AIR + f]
        if air > 0.0 and filt:
            air_reward += air + task.dt - task.air_time_target
        air = air + task.dt
        if filt:
            air = 0.0
        rows[i, T_AIR + f] = air
        rows[i, T_CONTACT + f] = wp.where(contact, 1.0, 0.0)
    if wp.sqrt(cmd[0] * cmd[0] + cmd[1] * cmd[1]) <= AIR_TIME_MIN_COMMAND:
        air_reward = 0.0
    collisions = 0.0
    for k in range(C_THIGH, C_FOOT):
        if contact_f[i, k] > task.collision_force:
            collisions += 1.0
    # the raw terms in the order of REWARD_TERMS
    raw = vec_terms(
        wp.exp(-e_lin / task.tracking_sigma),
        wp.exp(-e_ang / task.tracking_sigma),
        v_b[2] * v_b[2],
        w_b[0] * w_b[0] + w_b[1] * w_b[1],
        torque_sq,
        acc_sq,
        air_reward,
        collisions,
        rate_sq,
    )
    total = 0.0
    for k in range(NUM_TERMS):
        r = raw[k] * task.scales[k]
        terms[i, k] = r
        total += r
    if task.only_positive != 0:
        total = wp.max(total, 0.0)
    return total


@wp.func
def draw_reset(
    task: LocoTask,
    hf: HeightField,
    origins: wp.array(dtype=wp.vec3),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    i: int,
    rng: wp.uint32,
) -> wp.uint32:
    """legged_gym's reset: joints default x U(0.5, 1.5) at rest, base at the env origin +-reset_xy [m] in x/y,
    base_height above the highest terrain under the body, upright, velocities U(+-reset_vel); new command."""
    o = origins[i]
    x = o[0] + wp.randf(rng, -task.reset_xy, task.reset_xy)
    y = o[1] + wp.randf(rng, -task.reset_xy, task.reset_xy)
    h = sample_height(hf, x, y)
    for cx in range(-1, 2, 2):
        for cy in range(-1, 2, 2):
            h = wp.max(
                h, sample_height(hf, x + BASE_HALF_LENGTH * float(cx), y + BASE_HALF_WIDTH * float(cy))
            )
    joint_q[q_index(i, 0)] = x
    joint_q[q_index(i, 1)] = y
    joint_q[q_index(i, 2)] = h + task.base_height
    joint_q[q_index(i, 3)] = 0.0
    joint_q[q_index(i, 4)] = 0.0
    joint_q[q_index(i, 5)] = 0.0
    joint_q[q_index(i, 6)] = 1.0
    for j in range(NUM_JOINTS):
        joint_q[joint_q_index(i, j)] = task.default_q[j] * wp.randf(rng, task.reset_dof_lo, task.reset_dof_hi)
    for k in range(JOINT_QD0):
        joint_qd[qd_index(i, k)] = wp.randf(rng, -task.reset_vel, task.reset_vel)
    for j in range(NUM_JOINTS):
        joint_qd[joint_qd_index(i, j)] = 0.0
    for k in range(TASK_DIM):
        rows[i, k] = 0.0
    return resample_command(task, rows, i, rng)


@wp.kernel
def apply_actions_kernel(
    task: LocoTask,
    actions: wp.array2d(dtype=wp.float32),
    targets: wp.array(dtype=wp.float32),
):
    """PD targets [rad] = action_scale * clip(a) + default joint angles; one thread per (env, joint)."""
    i, j = wp.tid()
    a = wp.clamp(actions[i, j], -task.action_clip, task.action_clip)
    actions[i, j] = a
    targets[joint_q_index(i, j)] = task.action_scale * a + task.default_q[j]


@wp.kernel
def drive_kernel(
    task: LocoTask,
    net: ActuatorNet,
    targets: wp.array(dtype=wp.float32),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    actuator_state: wp.array3d(dtype=wp.float32),
    joint_f: wp.array(dtype=wp.float32),
    torques: wp.array2d(dtype=wp.float32),
):
    """The drive torque [N m] of one substep from the state before it, into ``torques`` [env, joint] (what the
    torque penalty sees); explicit actuators (DC motor, actuator net: clipped by the torque-speed line, or at
    effort_limit) also write it into Newton's joint_f, while MuJoCo's implicit PD applies its own. One thread per
    (env, joint)."""
    i, j = wp.tid()
    target = targets[joint_q_index(i, j)]
    q = joint_q[joint_q_index(i, j)]
    qd = joint_qd[joint_qd_index(i, j)]
    if task.actuator == ACTUATOR_NET:
        tau = actuator_net_torque(net, target - q, qd, actuator_state, i, j)
        tau = drive_clip(task, tau, qd, task.net_torque_speed != 0)
    else:
        tau = motor_torque(task, target, q, qd)
    torques[i, j] = tau
    if task.actuator != ACTUATOR_PD:
        joint_f[joint_qd_index(i, j)] = tau


@wp.kernel
def zero_actuator_state_kernel(mask: wp.array(dtype=wp.bool), actuator_state: wp.array3d(dtype=wp.float32)):
    """Clear the recurrent drive state of the envs in mask (reset or restored); one thread per (env, joint)."""
    i, j = wp.tid()
    if mask[i]:
        for k in range(actuator_state.shape[2]):
            actuator_state[i, j, k] = 0.0


@wp.kernel
def contact_table_kernel(
    forces: wp.array(dtype=wp.vec3),
    sensor_env: wp.array(dtype=wp.int32),
    sensor_slot: wp.array(dtype=wp.int32),
    table: wp.array2d(dtype=wp.float32),
):
    """Scatter the contact sensor's per-shape total forces [N] into the [env, slot] table (feet: vertical part)."""
    k = wp.tid()
    f = forces[k]
    s = sensor_slot[k]
    table[sensor_env[k], s] = wp.where(s >= C_FOOT, f[2], wp.length(f))


@wp.kernel
def count_overflow_kernel(overflow: wp.array(dtype=wp.int32), bits: int, counter: wp.array(dtype=wp.int32)):
    """counter[w] += 1 where world w has any of ``bits`` (capacity overflows) set in the last substep: per
    world, so that each block of a batched env (a run of a pack) counts its own."""
    w = wp.tid()
    if (overflow[w] & bits) != 0:
        counter[w] += 1


@wp.struct
class StepOutputs:
    """What the post-step kernel writes per env: the scaled reward terms [env, term], the reward, done /
    time-out flags, the outcome code and length of an episode that ended, the solver-reset mask (Newton's
    per-world mask, one entry longer than the env count) and the divergence counters."""

    terms: wp.array2d(dtype=wp.float32)
    reward: wp.array(dtype=wp.float32)
    done: wp.array(dtype=wp.bool)
    time_out: wp.array(dtype=wp.bool)
    outcome: wp.array(dtype=wp.int32)
    episode_steps: wp.array(dtype=wp.int32)
    reset_world_mask: wp.array(dtype=wp.bool)
    diverged: wp.array2d(dtype=wp.int32)
    """[env, cause]: the env's episodes that diverged, by cause (``DIVERGED_CAUSES``), since the env was built."""
    off_field: wp.array(dtype=wp.int32)
    """[env]: the env's episodes that ended with the base beyond the height field, since the env was built."""


@wp.func
def step_command(
    task: LocoTask, rows: wp.array2d(dtype=wp.float32), i: int, q: wp.quat, steps: int, rng: wp.uint32
) -> wp.uint32:
    """The command of this step: a new one every resample_steps; in heading mode the yaw-rate command is
    clip(0.5 x heading error, +-1) [rad/s] (legged_gym). Returns the advanced RNG state."""
    if steps % task.resample_steps == 0:
        rng = resample_command(task, rows, i, rng)
    if task.heading_mode != 0:
        err = wrap_to_pi(rows[i, T_HEADING] - yaw_of(q))
        rows[i, T_CMD + 2] = wp.clamp(0.5 * err, -1.0, 1.0)
    return rng


DIVERGED_CAUSES = ("nonfinite", "base_speed", "joint_speed")  # slots of StepOutputs.diverged


@wp.func
def divergence_cause(
    task: LocoTask,
    p: wp.vec3,
    v_b: wp.vec3,
    w_b: wp.vec3,
    reward: float,
    joint_qd: wp.array(dtype=wp.float32),
    i: int,
) -> int:
    """-1 for a healthy state, else the slot in ``DIVERGED_CAUSES`` of the first check it fails: a non-finite
    base state or reward, a base faster than max_base_speed, a joint faster than max_joint_speed (or NaN)."""
    if not (wp.isfinite(p) and wp.isfinite(v_b) and wp.isfinite(w_b) and wp.isfinite(reward)):
        return 0
    if wp.length(v_b) > task.max_base_speed:
        return 1
    for j in range(NUM_JOINTS):
        if not (wp.abs(joint_qd[joint_qd_index(i, j)]) <= task.max_joint_speed):  # also true for NaN
            return 2
    return -1


@wp.func
def episode_outcome(
    task: LocoTask, cause: int, contact_f: wp.array2d(dtype=wp.float32), i: int, steps: int, over_ground: bool
) -> int:
    """How env i's episode stands after this step: OUTCOME_NONFINITE when the state is non-finite or diverged
    (``cause`` >= 0: speeds no solver step should produce), else OUTCOME_FALL on a base contact, else
    OUTCOME_OFF_FIELD when the base is no longer ``over_ground`` (it walked off the terrain's border, where it
    would fall without end; ISB restarts chain episodes, so robots can get that far), else
    OUTCOME_TIMEOUT at the time limit, else OUTCOME_NONE (running)."""
    if cause >= 0:
        return OUTCOME_NONFINITE
    for k in range(C_BASE, C_THIGH):
        if contact_f[i, k] > task.base_contact_force:
            return OUTCOME_FALL
    if not over_ground:
        return OUTCOME_OFF_FIELD
    if steps >= task.max_steps:
        return OUTCOME_TIMEOUT
    return OUTCOME_NONE


@wp.func
def write_outputs(out: StepOutputs, i: int, reward: float, code: int, steps: int):
    """Env i's step outputs (a non-finite step earns no reward). Leaving the field truncates the episode like the
    time limit (its value is bootstrapped, the Terminal-Buffer does not count it as a failure): the world's edge
    is an artefact of the simulation, and the policy cannot see it (the height scan reads the edge's height
    beyond it)."""
    ended = code != OUTCOME_NONE
    out.reward[i] = wp.where(code == OUTCOME_NONFINITE, 0.0, reward)
    out.done[i] = ended
    out.time_out[i] = code == OUTCOME_TIMEOUT or code == OUTCOME_OFF_FIELD  # both truncate: bootstrapped
    out.outcome[i] = code
    out.episode_steps[i] = steps
    out.reset_world_mask[i] = ended


@wp.kernel
def post_step_kernel(
    task: LocoTask,
    hf: HeightField,
    cur: Curriculum,
    origins: wp.array(dtype=wp.vec3),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    torques: wp.array2d(dtype=wp.float32),
    actions: wp.array2d(dtype=wp.float32),
    contact_f: wp.array2d(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
    out: StepOutputs,
):
    """After the physics of one policy step: command, reward terms, outcome, the curriculum step (when enabled)
    and the reset of ended envs (their new joint state is written; the caller runs masked FK on ``out.done`` and
    the solver reset on ``out.reset_world_mask``)."""
    i = wp.tid()
    rng = rng_state[i]
    p, q, v_b, w_b = base_frame(body_q, body_qd, i * task.bodies_per_world)
    steps = int(rows[i, T_STEPS]) + 1
    rows[i, T_STEPS] = float(steps)
    rng = step_command(task, rows, i, q, steps, rng)
    cmd = wp.vec3(rows[i, T_CMD + 0], rows[i, T_CMD + 1], rows[i, T_CMD + 2])
    r = reward_terms(task, v_b, w_b, cmd, joint_qd, torques, actions, rows, contact_f, i, out.terms)
    cause = divergence_cause(task, p, v_b, w_b, r, joint_qd, i)
    if cause >= 0:
        out.diverged[i, cause] += 1
    code = episode_outcome(task, cause, contact_f, i, steps, on_field(hf, p[0], p[1]))
    if code == OUTCOME_OFF_FIELD:
        out.off_field[i] += 1
    write_outputs(out, i, r, code, steps)
    if code != OUTCOME_NONE:
        if cur.enabled != 0:
            rng = advance_level(cur, p, rows, origins, i, rng)
        rng = draw_reset(task, hf, origins, joint_q, joint_qd, rows, i, rng)
    else:
        for j in range(NUM_JOINTS):
            rows[i, T_LAST_ACT + j] = actions[i, j]
            rows[i, T_LAST_DQ + j] = joint_qd[joint_qd_index(i, j)]
    rng_state[i] = rng


@wp.kernel
def reset_kernel(
    task: LocoTask,
    hf: HeightField,
    origins: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=wp.bool),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
):
    """Draw the nominal initial state for envs where mask is true."""
    i = wp.tid()
    if mask[i]:
        rng_state[i] = draw_reset(task, hf, origins, joint_q, joint_qd, rows, i, rng_state[i])


@wp.kernel
def observe_kernel(
    task: LocoTask,
    hf: HeightField,
    scan: wp.array(dtype=wp.vec2),
    mask: wp.array(dtype=wp.bool),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
    obs: wp.array2d(dtype=wp.float32),
):
    """legged_gym's 235-value observation with its uniform noise, for envs where mask is true."""
    i = wp.tid()
    if not mask[i]:
        return
    rng = rng_state[i]
    p, q, v_b, w_b = base_frame(body_q, body_qd, i * task.bodies_per_world)
    g = wp.quat_rotate_inv(q, wp.vec3(0.0, 0.0, -1.0))
    for k in range(3):
        obs[i, k] = (
            v_b[k] + wp.randf(rng, -1.0, 1.0) * task.noise_lin_vel * task.noise_level
        ) * task.obs_lin_vel
        obs[i, 3 + k] = (
            w_b[k] + wp.randf(rng, -1.0, 1.0) * task.noise_ang_vel * task.noise_level
        ) * task.obs_ang_vel
        obs[i, 6 + k] = g[k] + wp.randf(rng, -1.0, 1.0) * task.noise_gravity * task.noise_level
    obs[i, 9] = rows[i, T_CMD + 0] * task.obs_lin_vel
    obs[i, 10] = rows[i, T_CMD + 1] * task.obs_lin_vel
    obs[i, 11] = rows[i, T_CMD + 2] * task.obs_ang_vel
    for j in range(NUM_JOINTS):
        obs[i, 12 + j] = (
            joint_q[joint_q_index(i, j)]
            - task.default_q[j]
            + wp.randf(rng, -1.0, 1.0) * task.noise_dof_pos * task.noise_level
        )
        qd = joint_qd[joint_qd_index(i, j)] + wp.randf(rng, -1.0, 1.0) * task.noise_dof_vel * task.noise_level
        obs[i, 24 + j] = qd * task.obs_dof_vel
        obs[i, 36 + j] = rows[i, T_LAST_ACT + j]
    for k in range(NUM_SCAN):
        h = scan_height(hf, p, q, scan[k])
        s = (
            wp.clamp(p[2] - SCAN_BASE_OFFSET - h, -1.0, 1.0)
            + wp.randf(rng, -1.0, 1.0) * task.noise_height * task.noise_level
        )
        obs[i, NUM_PROPRIO + k] = s * task.obs_height
    for k in range(NUM_OBS):
        obs[i, k] = wp.clamp(obs[i, k], -task.obs_clip, task.obs_clip)
    rng_state[i] = rng


@wp.kernel
def advance_step_kernel(step: wp.array(dtype=wp.int32)):
    """The env's step counter (one thread): on the device, so that a CUDA graph of many steps keeps counting."""
    step[0] = step[0] + 1


@wp.kernel
def push_kernel(
    push_vel: float,
    every: int,
    step: wp.array(dtype=wp.int32),
    mask: wp.array(dtype=wp.bool),
    joint_qd: wp.array(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
):
    """legged_gym's push, at every ``every``-th step of the counter: set the base's horizontal velocity to
    U(+-push_vel) [m/s] (envs not just reset)."""
    i = wp.tid()
    if step[0] % every != 0 or mask[i]:
        return
    rng = rng_state[i]
    joint_qd[qd_index(i, 0)] = wp.randf(rng, -push_vel, push_vel)
    joint_qd[qd_index(i, 1)] = wp.randf(rng, -push_vel, push_vel)
    rng_state[i] = rng


@wp.kernel
def gather_state_kernel(
    env_ids: wp.array(dtype=wp.int32),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    out: wp.array2d(dtype=wp.float32),
):
    """out[k, :] = joint_q | joint_qd | task row of env env_ids[k]; one thread per (k, column)."""
    k, c = wp.tid()
    e = env_ids[k]
    if c < S_QD:
        out[k, c] = joint_q[q_index(e, c)]
    elif c < S_TASK:
        out[k, c] = joint_qd[qd_index(e, c - S_QD)]
    else:
        out[k, c] = rows[e, c - S_TASK]


@wp.kernel
def scatter_state_kernel(
    states: wp.array2d(dtype=wp.float32),
    mask: wp.array(dtype=wp.bool),
    new_episode: int,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
):
    """Inverse of gather_state_kernel for envs where mask is true (new_episode: episode timer restarts at 0)."""
    e, c = wp.tid()
    if not mask[e]:
        return
    v = states[e, c]
    if c < S_QD:
        joint_q[q_index(e, c)] = v
    elif c < S_TASK:
        joint_qd[qd_index(e, c - S_QD)] = v
    else:
        if new_episode != 0 and c == S_TASK + T_STEPS:
            v = 0.0
        rows[e, c - S_TASK] = v


@wp.kernel
def restart_command_kernel(
    task: LocoTask,
    mask: wp.array(dtype=wp.bool),
    rows: wp.array2d(dtype=wp.float32),
    rng_state: wp.array(dtype=wp.uint32),
):
    """A new command for envs where mask is true: an episode restarted from a stored state gets one, as a reset
    does (``resample_command``)."""
    i = wp.tid()
    if mask[i]:
        rng_state[i] = resample_command(task, rows, i, rng_state[i])


@wp.kernel
def world_mask_kernel(mask: wp.array(dtype=wp.bool), world_mask: wp.array(dtype=wp.bool)):
    """world_mask[:N] = mask; world_mask[N] (Newton's global world) stays false."""
    i = wp.tid()
    world_mask[i] = mask[i]
