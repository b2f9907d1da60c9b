"""The quadruped as legged_gym runs it (CPU): the actuator network inside the env, contact and friction, the
border, the terrain curriculum, desynchronised episode starts, and the learning signal of a random policy."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from apps.probe.quadruped import ProbeConfig, filter_figures, learning_signal
from sim.quadruped import kernels as K
from sim.quadruped.env import DEFAULT_JOINT_ANGLES, QuadrupedEnv, QuadrupedEnvConfig
from sim.quadruped.terrain import TerrainConfig

pytestmark = pytest.mark.slow  # quadruped envs with every drive, the curriculum and contacts

QUIET = {
    "noise_level": 0.0,
    "push_interval_s": 0.0,
    "added_mass_range": (0.0, 0.0),
    "random_initial_episode_length": False,
}


@pytest.fixture(scope="module")
def flat_env():
    """4 robots on one flat tile inside the default 25 m border, at the lowest friction of the range (a foot
    sees (0.5 + 1.0) / 2 = 0.75); every other setting the default (actuator net, elliptic cone, impratio 10)."""
    cfg = QuadrupedEnvConfig(
        spawn="validation",
        friction_range=(0.5, 0.5),
        **QUIET,
        terrain=TerrainConfig(num_rows=1, types=("flat",)),
    )
    return QuadrupedEnv(cfg, 4, "cpu", seed=0)


def standing_states(env, xy) -> torch.Tensor:
    """Captured rows of every env put at rest in the default pose 0.6 m above the ground at xy [(x, y), ...]."""
    s = env.capture()
    s[:, : K.S_TASK] = 0.0
    for e, (x, y) in enumerate(xy):
        s[e, 0:3] = torch.tensor([x, y, float(env.terrain.height_at(np.array([x]), np.array([y]))[0]) + 0.6])
    s[:, 6] = 1.0
    s[:, 7:19] = torch.tensor(DEFAULT_JOINT_ANGLES)
    return s


def test_default_contact_settings_reach_mujoco(flat_env):
    import mujoco

    opt = flat_env.solver.mjw_model.opt
    assert int(opt.cone) == int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    assert float(np.ravel(opt.impratio_invsqrt.numpy())[0]) == pytest.approx(1 / math.sqrt(10.0), rel=1e-6)
    np.testing.assert_allclose(flat_env.friction, 0.75)
    assert np.all(
        flat_env.solver.mjw_model.actuator_gainprm.numpy()[..., 0] == 0.0
    )  # torques via joint_f only


def test_robot_stands_five_seconds_at_the_lowest_friction(flat_env):
    """Zero actions on flat ground with the actuator network: the base stays above 0.45 m for 5 s (feet do not
    creep apart), nobody falls, and the drive's torques are what Newton applies (joint_f), inside 80 N m."""
    env = flat_env
    c = env.terrain.tile_center(0, 0)
    env.restore(
        standing_states(env, [(c[0] + dx, c[1]) for dx in (-1.0, -0.3, 0.3, 1.0)]), torch.ones(4, dtype=bool)
    )
    zero, lowest = torch.zeros(4, K.NUM_JOINTS), []
    for _ in range(250):
        env.step(zero)
        assert not bool(env.dones.any())
        lowest.append(float(env.capture()[:, 2].min()))
    assert min(lowest[25:]) > 0.45, min(lowest[25:])  # after the 0.1 m drop settles
    f = wp.to_torch(env.control.joint_f).view(4, K.DOFS)
    torch.testing.assert_close(f[:, 6:], env.torques)
    assert torch.all(env.torques.abs() < 80.0) and env.torques.abs().sum() > 100.0  # the legs carry ~50 kg


def test_border_carries_a_robot_as_far_as_an_episode_takes_it(flat_env):
    """From the edge tile's centre outward along the diagonal, where a robot commanded at 1 m/s on both axes
    is after 5, 10, 15 and 20 s: there is ground under it (it stands 1 s there) and the height scan sees it."""
    env = flat_env
    c = env.terrain.tile_center(0, 0)
    reach = [t * math.sqrt(2.0) for t in (5.0, 10.0, 15.0, 20.0)]
    xy = [(c[0] - r / math.sqrt(2.0), c[1] - r / math.sqrt(2.0)) for r in reach]
    assert min(min(p) for p in xy) > 0.5  # inside the height field, the farthest 0.9 m from its edge
    env.restore(standing_states(env, xy), torch.ones(4, dtype=bool))
    for _ in range(50):
        env.step(torch.zeros(4, K.NUM_JOINTS))
        assert not bool(env.dones.any())
    z = env.capture()[:, 2]
    assert torch.all(z > 0.45), z
    scan = env.obs[:, K.NUM_PROPRIO :] / 5.0  # clip(base_z - 0.5 - h) on flat ground at h = 0
    torch.testing.assert_close(scan, (z[:, None] - 0.5).expand_as(scan), atol=1e-3, rtol=0)


def test_actuator_state_is_zeroed_on_reset_and_restore_only(flat_env):
    env = flat_env
    c = env.terrain.tile_center(0, 0)
    env.restore(
        standing_states(env, [(c[0], c[1] + dy) for dy in (-1.0, -0.3, 0.3, 1.0)]), torch.ones(4, dtype=bool)
    )
    assert float(env.actuator_state.abs().sum()) == 0.0
    actions = 0.2 * torch.ones(4, K.NUM_JOINTS)
    for _ in range(3):
        env.step(actions)
    before = env.actuator_state.clone()
    assert torch.all(before.abs().sum(dim=(1, 2)) > 0)
    env.restore(env.capture(), torch.tensor([True, False, False, False]))
    assert float(env.actuator_state[0].abs().sum()) == 0.0
    assert torch.equal(env.actuator_state[1:], before[1:])
    env.task_rows[2, K.T_STEPS] = env.max_episode_length - 1  # env 2 times out at the next step
    env.step(actions)
    assert env.dones.tolist() == [False, False, True, False]
    assert float(env.actuator_state[2].abs().sum()) == 0.0
    assert torch.all(env.actuator_state[[0, 1, 3]].abs().sum(dim=(1, 2)) > 0)


def drive_torques(env, task, err: float, qd: float, substeps: int = 8) -> np.ndarray:
    """(envs, joints) torques [N m] of the drive kernel after ``substeps`` calls with every joint held at target
    error ``err`` [rad] and speed ``qd`` [rad/s], from a zero actuator-net state (the env's own state untouched)."""
    q = wp.clone(env.state_0.joint_q)
    qd_arr = wp.clone(env.state_0.joint_qd)
    target = wp.clone(env.control.joint_target_q)
    qi = np.array([[w * K.COORDS + K.JOINT_Q0 + j for j in range(K.NUM_JOINTS)] for w in range(env.num_envs)])
    di = np.array([[w * K.DOFS + K.JOINT_QD0 + j for j in range(K.NUM_JOINTS)] for w in range(env.num_envs)])
    t, v = target.numpy(), qd_arr.numpy()
    t[qi] = q.numpy()[qi] + err
    v[di] = qd
    target.assign(t)
    qd_arr.assign(v)
    state = wp.zeros_like(env._actuator_state)
    joint_f, torques = wp.zeros_like(env.control.joint_f), wp.zeros_like(env._torques)
    for _ in range(substeps):
        wp.launch(
            K.drive_kernel,
            (env.num_envs, K.NUM_JOINTS),
            device=env.warp_device,
            inputs=[task, env.net, target, q, qd_arr, state, joint_f, torques],
        )
    return torques.numpy()


def test_actuator_net_obeys_the_torque_speed_line(flat_env):
    """At 20 rad/s (the drive's no-load speed is 7.5) with the target 3 rad ahead, the net alone pushes on with
    ~78 N m -- the runaway that made a quarter of the GPU episodes end diverged; clipped by the torque-speed line
    (the default, as Isaac Lab does) the drive can only brake. Within the drive's speeds the clip changes nothing."""
    env = flat_env
    clipped = drive_torques(env, env.task, err=3.0, qd=20.0)
    env.cfg.actuator_net_torque_speed = False
    try:
        legged_gym = env._make_task()
    finally:
        env.cfg.actuator_net_torque_speed = True
    raw = drive_torques(env, legged_gym, err=3.0, qd=20.0)
    assert np.all(raw > 70.0), raw
    assert np.all(clipped <= 0.0), clipped
    slow_clipped, slow_raw = (
        drive_torques(env, env.task, 0.05, 1.0),
        drive_torques(env, legged_gym, 0.05, 1.0),
    )
    np.testing.assert_array_equal(slow_clipped, slow_raw)
    assert np.all(np.abs(slow_raw) > 0.1)


@pytest.fixture(scope="module")
def curriculum_env():
    cfg = QuadrupedEnvConfig(
        spawn="curriculum",
        **{**QUIET, "random_initial_episode_length": True},
        terrain=TerrainConfig(num_rows=3, types=("flat", "smooth_slope"), border_size=2.0),
    )
    return QuadrupedEnv(cfg, 4, "cpu", seed=3)


def test_curriculum_layout_and_random_episode_starts(curriculum_env):
    """legged_gym's layout: columns in equal shares, start levels in 0..min(5, rows - 1), each env at the centre
    of its tile +-1 m; the first episodes start at random points of the time limit."""
    env = curriculum_env
    assert env.curriculum.column.numpy().tolist() == [0, 0, 1, 1]
    levels = env.terrain_level.numpy()
    assert levels.min() >= 0 and levels.max() <= 2
    centers = env.terrain.tile_centers()[levels, env.curriculum.column.numpy()]
    np.testing.assert_allclose(env._origins.numpy(), centers)
    assert np.all(np.abs(env.capture()[:, :2].numpy() - centers[:, :2]) <= 1.0 + 1e-5)
    steps = env.task_rows[:, K.T_STEPS].numpy()
    assert len(set(steps.tolist())) > 1 and steps.min() >= 0 and steps.max() < env.max_episode_length
    assert env.log_metrics()["env/terrain_level"] == pytest.approx(levels.mean())


def test_curriculum_moves_levels_at_reset(curriculum_env):
    """Env 0 walked 5 m (> half a tile): up; env 1 stayed although commanded 1 m/s: down; env 2 walked 5 m on
    the top level: sent to a random level; env 3's episode goes on: unchanged. New origins follow the level."""
    env = curriculum_env
    env.terrain_level.copy_(torch.tensor([0, 1, 2, 1], dtype=torch.int32))
    origins = env.terrain.tile_centers()[env.terrain_level.numpy(), env.curriculum.column.numpy()]
    env._origins.assign(origins)
    s = standing_states(env, [(o[0] + dx, o[1]) for o, dx in zip(origins, (5.0, 0.0, 5.0, 5.0), strict=True)])
    s[:, K.S_TASK + K.T_CMD] = 1.0
    s[:3, K.S_TASK + K.T_STEPS] = env.max_episode_length - 1
    env.restore(s, torch.ones(4, dtype=bool))
    env.contact_forces.zero_()
    env._post_step()
    assert env.dones.tolist() == [True, True, True, False]
    level = env.terrain_level.tolist()
    assert level[0] == 1 and level[1] == 0 and 0 <= level[2] <= 2 and level[3] == 1
    expected = env.terrain.tile_centers()[level, env.curriculum.column.numpy()]
    np.testing.assert_allclose(env._origins.numpy()[:3], expected[:3])
    np.testing.assert_allclose(env._origins.numpy()[3], origins[3])


def test_resume_keeps_the_curriculum_levels(curriculum_env):
    """The env's state dict carries each env's level and origin: a second env loading it continues from the
    levels the first reached instead of fresh start levels (rung b's resume fell from 4.3 to 2.5 without it)."""
    env = curriculum_env
    env.terrain_level.copy_(torch.tensor([2, 0, 1, 2], dtype=torch.int32))
    origins = env.terrain.tile_centers()[env.terrain_level.numpy(), env.curriculum.column.numpy()]
    env._origins.assign(origins)
    saved = env.state_dict()
    other = QuadrupedEnv(env.cfg, 4, "cpu", seed=4)
    assert other.terrain_level.tolist() != [2, 0, 1, 2]
    other.load_state_dict(saved)
    assert other.terrain_level.tolist() == [2, 0, 1, 2]
    np.testing.assert_allclose(other._origins.numpy(), origins)
    np.testing.assert_allclose(other.capture().numpy(), env.capture().numpy(), atol=1e-6)


def test_learning_signal_of_a_random_policy():
    """At tile centres, N(0, 1) actions with the default drive earn reward > 0 on >= 5 % of steps and fall at most
    half as often as with legged_gym's PD 80/2 fallback (measured: ~11 % vs ~1 %, 1 vs 23 falls in 4800 steps)."""
    net = learning_signal(ProbeConfig())
    pd = learning_signal(ProbeConfig(env=QuadrupedEnvConfig(spawn="tiles", actuator="pd")))
    assert net["rewarded_share"] >= 0.05, net
    assert net["falls"] <= pd["falls"] / 2, (net, pd)
    assert pd["falls"] > 4 and pd["rewarded_share"] < 0.03, (
        pd
    )  # the PD drive is the weak signal the issue saw


def test_filter_figures_split_the_command_speeds_by_the_papers_filter():
    """States >= 15 steps into their episode are considered; those with accumulated reward >= 0 are kept."""
    speed = torch.tensor([0.1, 0.5, 1.0, 1.5, 0.3])
    steps = torch.tensor([20.0, 15.0, 20.0, 30.0, 3.0])
    acc = torch.tensor([0.1, 0.0, -0.1, -0.2, 5.0])
    got = filter_figures(speed, steps, acc)
    assert got == pytest.approx(
        {
            "filter_kept_share": 0.5,
            "command_speed": 0.775,
            "command_speed_kept": 0.3,
            "command_speed_dropped": 1.25,
        }
    )


def test_flat_ground_is_solid():
    """On flat ground N(0, 1) actions keep thighs and shanks off the ground on >= 90 % of steps and earn reward on
    >= 8 % of them (measured: 3 %, 13 %); on Newton's default 0.1 mm height-field skin the same robots touch it
    more than twice as often (measured: 8 %; 41 % before the drive's torque-speed clip) -- the flat rung's
    failure."""
    flat = TerrainConfig(types=("flat",))
    solid = learning_signal(ProbeConfig(env=QuadrupedEnvConfig(spawn="middle", terrain=flat)))
    skin = learning_signal(
        ProbeConfig(
            env=QuadrupedEnvConfig(spawn="middle", terrain=TerrainConfig(types=("flat",), ground_depth=1e-4))
        )
    )
    assert solid["knee_contact_share"] < 0.1 and solid["rewarded_share"] >= 0.08, solid
    assert skin["knee_contact_share"] > 2 * solid["knee_contact_share"], (skin, solid)
