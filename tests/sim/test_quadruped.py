"""The ANYmal task on CPU: reward terms on crafted inputs, termination, observation layout, capture/restore and a
smoke training through the app. One small env (4 worlds, 2 x 2 tiles) is built once per module."""

import json
import math

import numpy as np
import pytest
import torch
import warp as wp

from sim.env_slice import EnvSlice
from sim.quadruped import kernels as K
from sim.quadruped.env import DEFAULT_JOINT_ANGLES, QuadrupedEnv, QuadrupedEnvConfig
from sim.quadruped.heightscan import scan_offsets
from sim.quadruped.terrain import TerrainConfig

TYPES = ("flat", "stairs_up")
# the apps' flags for that terrain (2 rows of the TYPES columns)
TERRAIN_FLAGS = ("--env.terrain.num-rows", "2", "--env.terrain.types", *TYPES)


@pytest.fixture(scope="module")
def env():
    cfg = QuadrupedEnvConfig(
        spawn="validation",
        noise_level=0.0,
        push_interval_s=0.0,
        friction_range=(1.0, 1.0),
        added_mass_range=(0.0, 0.0),
        random_initial_episode_length=False,
        terrain=TerrainConfig(num_rows=2, types=TYPES, border_size=2.0),
    )
    return QuadrupedEnv(cfg, 4, "cpu", seed=0)


@wp.kernel
def reward_terms_kernel(
    task: K.LocoTask,
    v_b: wp.vec3,
    w_b: wp.vec3,
    cmd: wp.vec3,
    joint_qd: wp.array(dtype=wp.float32),
    torques: wp.array2d(dtype=wp.float32),
    actions: wp.array2d(dtype=wp.float32),
    rows: wp.array2d(dtype=wp.float32),
    contact_f: wp.array2d(dtype=wp.float32),
    terms: wp.array2d(dtype=wp.float32),
    total: wp.array(dtype=wp.float32),
):
    total[0] = K.reward_terms(task, v_b, w_b, cmd, joint_qd, torques, actions, rows, contact_f, 0, terms)


def crafted_reward(task):
    """One env: qd = 1, drive torques of the last substep -10 N m, actions 0.5 after 0; feet / collision as
    below."""
    qd = np.zeros(K.DOFS, np.float32)
    qd[6:] = 1.0
    torques = np.full((1, K.NUM_JOINTS), -10.0, np.float32)
    rows = np.zeros((1, K.TASK_DIM), np.float32)
    rows[0, K.T_AIR : K.T_AIR + 4] = [0.3, 0.1, 0.2, 0.0]
    rows[0, K.T_CONTACT : K.T_CONTACT + 4] = [0, 0, 1, 0]
    contact = np.zeros((1, K.NUM_CONTACT_SLOTS), np.float32)
    contact[0, K.C_FOOT : K.C_FOOT + 4] = [50.0, 0.0, 0.5, 80.0]
    contact[0, K.C_THIGH : K.C_THIGH + 2] = [0.05, 0.2]
    contact[0, K.C_SHANK + 2] = 5.0
    arrays = [wp.array(a) for a in (qd, torques, np.full((1, 12), 0.5, np.float32), rows, contact)]
    terms = wp.zeros((1, K.NUM_TERMS), dtype=wp.float32)
    total = wp.zeros(1, dtype=wp.float32)
    v_b, w_b, cmd = wp.vec3(0.5, -0.2, 0.1), wp.vec3(0.3, -0.1, 0.4), wp.vec3(1.0, 0.0, 0.2)
    wp.launch(reward_terms_kernel, 1, inputs=[task, v_b, w_b, cmd, *arrays, terms, total], device="cpu")
    return terms.numpy()[0], float(total.numpy()[0]), arrays[3].numpy()[0]


def test_reward_terms_match_hand_computed_values(env):
    terms, total, rows = crafted_reward(env.task)
    dt = 0.02
    # scale x term in the order of K.REWARD_TERMS (the env also multiplies by dt); air time: foot 0 lands after
    # 0.3 s (0.32 - 0.5), foot 2 counts through last contact (0.22 - 0.5)
    scaled = [
        1.0 * math.exp(-(0.5**2 + 0.2**2) / 0.25),
        0.5 * math.exp(-((0.2 - 0.4) ** 2) / 0.25),
        -2.0 * 0.1**2,
        -0.05 * (0.3**2 + 0.1**2),
        -1e-5 * 12 * 10.0**2,
        -2.5e-7 * 12 * (1.0 / dt) ** 2,
        1.0 * ((0.32 - 0.5) + (0.22 - 0.5)),
        -1.0 * 2,
        -0.01 * 12 * 0.25,
    ]
    expected = dt * np.array(scaled)
    np.testing.assert_allclose(terms, expected, rtol=1e-5, atol=1e-7)
    assert total == 0.0  # the sum is negative: only-positive rewards clip it
    np.testing.assert_allclose(rows[K.T_AIR : K.T_AIR + 4], [0.0, 0.12, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(rows[K.T_CONTACT : K.T_CONTACT + 4], [1, 0, 0, 1])


def test_unclipped_total_is_the_sum_of_terms(env):
    task = env._make_task()
    task.only_positive = 0
    terms, total, _ = crafted_reward(task)
    assert total == pytest.approx(float(terms.sum()), rel=1e-5)


def test_termination_on_base_contact_and_time_out(env):
    env.reset()
    env.contact_forces.zero_()
    env.contact_forces[1, K.C_BASE + 1] = 5.0  # base shell touches: terminate
    env.contact_forces[3, K.C_BASE] = 0.5  # below the 1 N threshold
    env.task_rows[2, K.T_STEPS] = env.max_episode_length - 1
    env._post_step()
    np.testing.assert_array_equal(env.dones.numpy(), [False, True, True, False])
    np.testing.assert_array_equal(env.time_outs.numpy(), [False, False, True, False])
    np.testing.assert_array_equal(env.outcome.numpy(), [K.OUTCOME_NONE, K.OUTCOME_FALL, K.OUTCOME_TIMEOUT, 0])
    assert int(env.episode_steps[2]) == env.max_episode_length
    np.testing.assert_array_equal(env.task_rows[:, K.T_STEPS].numpy(), [1, 0, 0, 1])  # ended envs restart
    env.reset()


def test_a_robot_off_the_terrain_ends_its_episode_as_a_truncation(env):
    """A base beyond the height field's edge (x < 0 here) ends the episode: done and truncated like a time-out (not
    a success), counted in env/off_field once; a robot over the field's last row is still on it."""
    env.reset()
    env.log_metrics()  # the counters' deltas start here
    states = env.capture()
    edge = (env.scanner.field.nx - 1) * env.scanner.field.spacing
    states[0, K.S_Q] = -0.3  # beyond the first row
    states[1, K.S_Q] = edge - 0.3  # over the last row
    states[1, K.S_Q + 2] += float(env.terrain.heights.max())  # above whatever is there
    env.restore(states, torch.tensor([True, True, False, False]))
    env.contact_forces.zero_()
    env._post_step()
    assert env.dones.tolist() == [True, False, False, False]
    assert env.outcome[0] == K.OUTCOME_OFF_FIELD and env.time_outs.tolist() == [True, False, False, False]
    assert not bool(env.episode_metrics(env.outcome, env.episode_steps)["success"][0])
    assert env.log_metrics()["env/off_field"] == 1.0
    assert env.log_metrics()["env/off_field"] == 0.0  # reported once
    env.reset()


def test_diverged_state_is_reset_like_a_non_finite_one(env):
    """A robot the solver blew up (joint or base far beyond physical speeds) ends with the non-finite outcome and
    a zero reward instead of flailing in the batch until its time-out."""
    env.reset()
    s = env.capture()
    s[0, K.S_QD + 6 + 4] = 1.5 * env.cfg.max_joint_speed  # one knee
    s[1, K.S_QD + 0] = 1.5 * env.cfg.max_base_speed  # base flying off
    s[2, K.S_QD + 6 + 4] = 0.5 * env.cfg.max_joint_speed  # fast but within the bound
    s[3, K.S_QD + 1] = float("nan")  # a non-finite base velocity
    env.restore(s, torch.ones(env.num_envs, dtype=torch.bool))
    env.contact_forces.zero_()
    env.log_metrics()  # the counters' deltas start here
    env._post_step()
    nf = K.OUTCOME_NONFINITE
    np.testing.assert_array_equal(env.outcome.numpy(), [nf, nf, K.OUTCOME_NONE, nf])
    assert env.rewards[[0, 1, 3]].abs().sum() == 0.0
    first, second = EnvSlice(env, 0, 2), EnvSlice(env, 2, 4)  # two runs of a pack: each logs its own envs
    by_cause = [
        [log[f"env/diverged_{c}"] for c in K.DIVERGED_CAUSES]
        for log in (first.log_metrics(), second.log_metrics())
    ]
    assert by_cause == [[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]]  # envs 0, 1: the knee, the base; env 3: the NaN
    assert second.log_metrics()["env/diverged_nonfinite"] == 0.0  # reported once
    assert [env.log_metrics()[f"env/diverged_{c}"] for c in K.DIVERGED_CAUSES] == [0.0, 0.0, 0.0]
    env.reset()


def test_an_env_block_has_its_batched_envs_capabilities_on_any_python(env):
    """A pack's run sees its env through an EnvSlice, which forwards the batched env's optional capabilities by
    __getattr__. Python 3.12's isinstance on a runtime protocol looks attributes up statically and misses them
    (the H100 pack then logged no rew/ terms and its ISB filter summed clipped rewards); sim.protocol.supports
    finds them as attribute access does, and an isinstance check on a capability raises instead of answering."""
    import inspect
    from types import SimpleNamespace

    from buffer.isb import BufferConfig, InitialStateBuffer
    from learn.rollout import reward_term_names
    from sim import protocol as P

    block = EnvSlice(env, 1, 3)
    for cap in (
        P.RewardTerms,
        P.LogMetrics,
        P.EpisodeMetrics,
        P.StatePositions,
        P.Scene,
        P.GraphSafeStep,
        P.Stateful,
        P.StateGroups,
    ):
        assert P.supports(block, cap), cap.__name__
    with pytest.raises(AttributeError):
        inspect.getattr_static(block, "reward_terms")  # what a 3.12 isinstance would have gone by
    with pytest.raises(TypeError):
        isinstance(block, P.RewardTerms)
    assert reward_term_names(block) == K.REWARD_TERMS
    isb = InitialStateBuffer(BufferConfig(buffer="random"), block, gamma=0.99, lam=0.95)
    assert isb.rows.unclipped is not None and isb.rows.unclipped.shape[1] == 2  # the filter sums the terms
    bare = SimpleNamespace(
        num_envs=4, num_obs=3, num_actions=2, state_dim=5, max_episode_length=10, device="cpu", policy_dt=0.02
    )
    assert (
        not P.supports(EnvSlice(bare, 0, 2), P.RewardTerms) and reward_term_names(EnvSlice(bare, 0, 2)) == ()
    )


def test_a_states_group_is_the_terrain_type_under_its_base(env):
    """Each env moved to its tile's centre is in that tile's type; one moved past the terrain's edge is on the
    border; an env block groups its states the same way."""
    assert env.state_group_names == (*TYPES, "border")
    s = env.capture()
    for e in range(4):
        row, col = (e // len(TYPES)) % 2, e % len(TYPES)
        s[e, 0:2] = torch.as_tensor(env.terrain.tile_center(row, col)[:2])
    s[3, 0] = -1.0  # x < 0: beyond the border
    assert env.state_groups(s).tolist() == [0, 1, 0, 2]
    assert EnvSlice(env, 1, 3).state_groups(s[1:3]).tolist() == [1, 0]


def yawed_state(env, e: int, yaw: float, lin_vel_world) -> torch.Tensor:
    """Env e's captured state moved to its tile centre, rotated by yaw, with a base velocity; a command set."""
    s = env.capture()
    row, col = (e // len(TYPES)) % 2, e % len(TYPES)
    c = env.terrain.tile_center(row, col)
    s[e, 0:3] = torch.tensor([c[0] + 0.3, c[1] + 1.2, c[2] + 0.6])  # the scan crosses the platform edge
    s[e, 3:7] = torch.tensor([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    s[e, K.S_QD : K.S_QD + 6] = torch.tensor([*lin_vel_world, 0.0, 0.0, 0.0])
    s[e, K.S_TASK + K.T_CMD : K.S_TASK + K.T_CMD + 3] = torch.tensor([0.7, -0.3, 0.4])
    return s


def test_observation_layout_and_height_scan(env):
    env.reset()
    e, yaw = 1, math.pi / 2
    states = yawed_state(env, e, yaw, (1.0, 0.0, 0.0))
    mask = torch.tensor([False, True, False, False])
    env.restore(states, mask)
    o = env.obs[e].numpy()
    np.testing.assert_allclose(o[0:3], [0.0, -2.0, 0.0], atol=1e-5)  # world +x is the yawed base's -y; x2
    np.testing.assert_allclose(o[3:6], 0.0, atol=1e-6)
    np.testing.assert_allclose(o[6:9], [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(o[9:12], [1.4, -0.6, 0.1], atol=1e-6)
    np.testing.assert_allclose(o[12:24], states[e, 7:19].numpy() - np.array(DEFAULT_JOINT_ANGLES), atol=1e-6)
    base = states[e, 0:3].numpy()
    off = scan_offsets()
    dx = np.cos(yaw) * off[:, 0] - np.sin(yaw) * off[:, 1]
    dy = np.sin(yaw) * off[:, 0] + np.cos(yaw) * off[:, 1]
    h = env.terrain.height_at(base[0] + dx, base[1] + dy)
    np.testing.assert_allclose(o[48:], np.clip(base[2] - 0.5 - h, -1, 1) * 5, atol=1e-4)
    assert np.ptp(o[48:]) > 0.1  # the scan reaches the first step of the stairs


def test_restore_round_trip_and_untouched_envs(env):
    env.reset()
    zero = torch.zeros(env.num_envs, 12)
    for _ in range(3):
        env.step(zero)
    stored = env.capture()
    body_before = env.state_0.body_q.numpy().copy()
    for _ in range(5):
        env.step(zero)
    before = env.capture()
    body_mid = env.state_0.body_q.numpy().copy()
    mask = torch.tensor([True, False, True, False])
    env.restore(stored, mask)
    after = env.capture()
    assert torch.equal(after[mask], stored[mask])
    assert torch.equal(after[~mask], before[~mask])
    body = env.state_0.body_q.numpy().reshape(4, -1, 7)
    np.testing.assert_array_equal(body[[1, 3]], body_mid.reshape(4, -1, 7)[[1, 3]])
    np.testing.assert_allclose(
        body[[0, 2]], body_before.reshape(4, -1, 7)[[0, 2]], atol=1e-5
    )  # FK of the store
    new = env.capture(torch.tensor([0, 2]))
    env.restore(stored, mask, new_episode=True)
    assert torch.equal(env.task_rows[[0, 2], K.T_STEPS], torch.zeros(2))
    assert torch.equal(new, stored[mask])


def test_a_restarted_episode_gets_a_new_command_unless_told_to_keep_it(env):
    """An ISB restart (restore with new_episode) draws the velocity command anew, as a reset does; the robot's own
    state is the stored one. With restore_keeps_command the stored command stays."""
    env.reset()
    for _ in range(3):
        env.step(torch.zeros(env.num_envs, 12))
    stored = env.capture()
    for _ in range(2):
        env.step(torch.zeros(env.num_envs, 12))
    before = env.capture()
    cmd = [K.S_TASK + K.T_CMD + k for k in range(3)] + [K.S_TASK + K.T_HEADING]
    robot = [c for c in range(env.state_dim) if c not in cmd and c != K.S_TASK + K.T_STEPS]
    mask = torch.tensor([True, False, True, True])
    env.restore(stored, mask, new_episode=True)
    after = env.capture()
    assert torch.equal(after[~mask], before[~mask])
    assert torch.equal(after[mask][:, robot], stored[mask][:, robot])
    new = after[mask][:, cmd]
    assert bool((new != stored[mask][:, cmd]).any(dim=1).all())  # every masked env drew a new command
    assert float(new[:, :2].abs().max()) <= env.cfg.command_vx and float(new[:, 3].abs().max()) <= math.pi
    speed = new[:, :2].norm(dim=1)
    assert bool(((speed == 0) | (speed > env.cfg.min_command_norm)).all())
    np.testing.assert_allclose(
        env.obs[mask, 9:11].numpy(), new[:, :2].numpy() * env.cfg.obs_scales.lin_vel, atol=1e-6
    )
    assert env.log_metrics()["env/command_speed"] == pytest.approx(
        float(after[:, cmd[:2]].norm(dim=1).mean())
    )
    env.cfg.restore_keeps_command = True
    try:
        env.restore(stored, mask, new_episode=True)
    finally:
        env.cfg.restore_keeps_command = False
    assert torch.equal(env.capture()[mask][:, cmd], stored[mask][:, cmd])


def test_restored_state_replays_identically(env):
    """Same stored state + same actions -> the same next state: no warm start or contact leaks across a restore."""
    env.reset()
    actions = 0.3 * torch.sin(torch.arange(48, dtype=torch.float32)).reshape(4, 12)
    for _ in range(4):
        env.step(actions)
    stored = env.capture()
    mask = torch.ones(4, dtype=torch.bool)
    runs = []
    for _ in range(2):
        env.restore(stored, mask)
        for _ in range(3):
            env.step(-actions)
        runs.append(env.capture())
        env.step(actions)  # different warm start before the next restore
    assert torch.equal(runs[0], runs[1])


def test_standing_robot_is_carried_by_its_feet(env):
    """Dropped gently in the default pose on flat ground, the robot's weight shows up in the foot slots only."""
    env.reset()
    flat = [0, 2]  # envs on the flat tiles
    states = env.capture()
    for e in flat:
        c = env.terrain.tile_center(e // len(TYPES), 0)
        states[e, : K.S_TASK] = 0.0
        states[e, 0:3] = torch.tensor([c[0], c[1], c[2] + 0.62])
        states[e, 6] = 1.0
        states[e, 7:19] = torch.tensor(DEFAULT_JOINT_ANGLES)
    env.restore(states, torch.tensor([True, False, True, False]))
    zero, feet, others = torch.zeros(4, 12), [], []
    for t in range(60):
        env.step(zero)
        assert not bool(env.dones[flat].any())
        if t >= 30:
            feet.append(env.contact_forces[flat, K.C_FOOT :].sum(dim=1))
            others.append(env.contact_forces[flat, : K.C_FOOT].max())
    weight = env.model.body_mass.numpy().reshape(4, -1)[flat].sum(axis=1) * 9.81
    np.testing.assert_allclose(torch.stack(feet).mean(dim=0).numpy(), weight, rtol=0.25)
    assert float(torch.stack(others).max()) == 0.0  # neither base nor legs touch the ground


def test_trimmed_frictionless_body_contacts_still_stand_on_the_feet_and_end_on_the_base():
    """``--env.collision-shapes trimmed --env.body-condim 1`` (issue 47's cheaper contacts): 15 colliding shapes,
    MuJoCo condim 1 on the body's and the terrain's geoms and 3 on the feet; a robot dropped in its default pose
    stands on its feet, and one dropped on its back ends its episode on a base contact."""
    import newton

    from tests.quadruped_drops import drop_upright_and_on_its_back, still_env

    env = still_env(collision_shapes="trimmed", body_condim=1)
    robot = np.flatnonzero(env.model.shape_world.numpy() == 0)
    collide = (env.model.shape_flags.numpy()[robot] & int(newton.ShapeFlags.COLLIDE_SHAPES)) != 0
    assert int(collide.sum()) == 15
    condim = env.solver.mjw_model.geom_condim.numpy()
    assert sorted(condim.tolist()) == [1] * 12 + [3] * 4  # 11 body shapes and the terrain; the 4 feet
    _, ended_on_back = drop_upright_and_on_its_back(env)
    assert ended_on_back
    weight = env.model.body_mass.numpy().reshape(2, -1)[0].sum() * 9.81
    assert float(env.contact_forces[0, K.C_FOOT :].sum()) == pytest.approx(weight, rel=0.3)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--env.spawn", "nowhere"], "spawn must be one of"),
        (["--env.collision-shapes", "feet"], "collision_shapes must be one of"),
        (["--env.body-condim", "4"], "body_condim must be one of"),
    ],
)
def test_bad_env_settings_are_rejected_before_work(flags, message):
    from apps.train_quadruped import main

    with pytest.raises(SystemExit, match=message):
        main(["--device", "cpu", *flags])


def probe_trained_policy(run_dir, capsys):
    """apps.probe.quadruped with a run's policy: the learning signal plus the filter's figures, which split the
    considered states' mean command speed into kept and dropped ones; a directory without a run is refused."""
    from apps.probe.quadruped import main as probe_main

    probe = ["--policy", str(run_dir), "--num-envs", "4", "--steps", "20", *TERRAIN_FLAGS]
    probe_main(probe)
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["env_steps"] == 80 and 0.0 <= got["filter_kept_share"] <= 1.0
    per_type = [got[f"filter_kept_share_{t}"] for t in (*TYPES, "border")]
    assert all(np.isnan(v) or 0.0 <= v <= 1.0 for v in per_type) and not np.isnan(per_type[0]), per_type
    share, parts = got["filter_kept_share"], (got["command_speed_kept"], got["command_speed_dropped"])
    expected = sum(w * v for w, v in zip((share, 1 - share), parts, strict=True) if w > 0)
    assert got["command_speed"] == pytest.approx(expected, rel=1e-5)
    with pytest.raises(SystemExit, match="policy must be a run directory"):
        probe_main(["--policy", str(run_dir / "missing")])
    probe_main([*probe, "--select", "random", "obs"])
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["v_states"] < 256 and np.isnan(got["select_obs_distance_m"])  # V too small to select from
    assert np.isnan(got["select_random_distance_p90_m"])
    with pytest.raises(SystemExit, match=r"select takes random, obs, obs\+randomseeding"):
        probe_main(["--select", "cl"])


def test_the_probe_says_where_a_selection_picks_from_v():
    """``selection_figures``: V's and each strategy's median and 90th percentile distance from the middle and the
    share of distinct picks -- the random strategy's picks are exactly the draws of its generator, and where every
    state of V is at one distance every strategy picks at that distance."""
    from apps.probe.quadruped import ProbeConfig, selection_figures

    g = torch.Generator().manual_seed(0)
    m, middle = 600, torch.tensor([40.0, 20.0])
    angle = torch.rand(m, generator=g) * 6.283
    planar = middle + torch.stack([angle.cos(), angle.sin()], dim=1) * torch.linspace(1.0, 7.0, m)[:, None]
    obs = torch.randn(m, 8, generator=g)
    cfg = ProbeConfig(select=["random", "obs", "obs+randomseeding"], select_draws=2, seed=3)
    got = selection_figures(obs, planar, middle, cfg)
    distance = torch.linspace(1.0, 7.0, m)
    draws = [torch.randint(m, (256,), generator=torch.Generator().manual_seed(3 + d)) for d in (0, 1)]
    assert got["v_states"] == m and got["v_distance_m"] == pytest.approx(float(distance.median()), abs=1e-5)
    assert got["select_random_distance_m"] == pytest.approx(
        float(distance[torch.cat(draws)].median()), abs=1e-5
    )
    assert got["v_distance_p90_m"] == pytest.approx(float(distance.quantile(0.9)), abs=1e-5)
    assert got["select_random_distance_p90_m"] == pytest.approx(
        float(distance[torch.cat(draws)].quantile(0.9)), abs=1e-5
    )
    assert got["select_random_unique_share"] == sum(d.unique().numel() for d in draws) / 512
    assert (
        0.0 < got["select_obs_unique_share"] <= 1.0
        and 0.0 < got["select_obs+randomseeding_unique_share"] <= 1.0
    )
    ring = middle + torch.stack([angle.cos(), angle.sin()], dim=1) * 2.5
    same = selection_figures(obs, ring, middle, cfg)
    assert same["select_obs_distance_m"] == pytest.approx(2.5) == same["select_random_distance_m"]
    assert same["select_obs+randomseeding_distance_m"] == pytest.approx(2.5)
    assert same["select_obs_distance_p90_m"] == pytest.approx(2.5) == same["v_distance_p90_m"]
    groups = torch.arange(m) % 3  # each V state's group: the random picks' shares are those of its draws'
    split = selection_figures(obs, planar, middle, cfg, groups=groups, names=("a", "b", "c"))
    assert [split[f"v_share_{n}"] for n in "abc"] == [pytest.approx(1 / 3)] * 3
    want = torch.bincount(groups[torch.cat(draws)], minlength=3) / 512
    assert [split[f"select_random_share_{n}"] for n in "abc"] == pytest.approx(want.tolist())
    assert sum(split[f"select_obs_share_{n}"] for n in "abc") == pytest.approx(1.0)


def test_the_filter_keeps_per_group_what_it_keeps_of_the_old_enough_states():
    """``filter_figures`` per group: of the states >= 15 steps into their episode, the share with an accumulated
    reward >= 0 (the paper's filter); a group without such states is NaN."""
    from apps.probe.quadruped import filter_figures

    steps, acc = torch.tensor([20, 20, 20, 20, 5]), torch.tensor([1.0, -1.0, 1.0, 1.0, 1.0])
    got = filter_figures(torch.ones(5), steps, acc, torch.tensor([0, 0, 1, 1, 2]), ("a", "b", "c"))
    assert got["filter_kept_share"] == 0.75 and got["filter_kept_share_a"] == 0.5
    assert got["filter_kept_share_b"] == 1.0 and np.isnan(
        got["filter_kept_share_c"]
    )  # its state is 5 steps in


@pytest.mark.parametrize("buffer", ["none", "cl"])
def test_smoke_training_through_the_app(tmp_path, capsys, buffer):
    """A few iterations of 4 robots; the CL run also writes a Rerun recording, read back with Rerun's reader."""
    from rerun.chunk import RrdReader

    from apps.train_quadruped import main
    from tests.viz.test_rerun import column

    out = tmp_path / buffer
    isb = [
        "--isb-prob",
        "1.0",
        "--min-steps-since-start",
        "2",
        "--min-accumulated-reward",
        "-1e9",
        "--isb-size",
        "16",
        "--num-clusters",
        "4",
        "--cl-num-segments",
        "16",
        "--cl-min-len",
        "4",
        "--rerun",
        "train.rrd",
        "--rerun-every",
        "1",
    ]
    tiny = ["--device", "cpu", "--num-envs", "4", "--iterations", "2"]
    evals = ["--eval-every", "2", "--eval-episode-s", "0.2"]
    method = ["--buffer", buffer, *(isb if buffer == "cl" else [])]
    main([*tiny, *evals, *TERRAIN_FLAGS, "--no-progress", "--out", str(out), *method])
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2]
    last = records[-1]
    for key in ("eval/return", "eval/return_easy", "eval/return_hard", "eval/return_stairs_up"):
        assert np.isfinite(last[key])
    assert last["env_steps"] == 2 * 24 * 4
    assert "eval/return_easy=" in capsys.readouterr().out
    assert (out / "checkpoint.pt").exists()
    if buffer == "none":  # play and export read the quadruped run
        from apps.export import main as export_main
        from apps.play import main as play_main
        from apps.train_quadruped import QuadrupedTrainConfig, validation_config
        from learn.config import load_config
        from learn.evaluate import evaluate_first_episodes

        play_main([str(out), "--episodes", "4"])
        assert "return_hard=" in capsys.readouterr().out
        probe_trained_policy(out, capsys)
        play_main([str(out), "--episodes", "4", "--stand-still"])  # same task, zero actions
        still = dict(kv.split("=") for kv in capsys.readouterr().out.split())
        env = QuadrupedEnv(
            validation_config(load_config(QuadrupedTrainConfig, out / "config.json")), 4, "cpu", 12345
        )
        zero = evaluate_first_episodes(
            env, type("Zero", (), {"act_inference": lambda _, o: torch.zeros(4, 12)})()
        )
        assert float(still["return"]) == pytest.approx(zero["eval/return"], rel=1e-3)  # printed to 4 digits
        assert float(still["success_rate"]) == 1.0  # nobody falls off a tile centre platform in 0.2 s
        export_main([str(out)])
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out / "export" / "policy.onnx"))
        act = sess.run(None, {"obs": np.zeros((2, K.NUM_OBS), np.float32)})[0]
        assert act.shape == (2, K.NUM_JOINTS)
    if buffer == "cl":
        assert last["buffer/visited"] > 0
        for share in ("visited_share", "isb_share"):  # the terrain under V's states and under the ISB's picks
            shares = [last[f"buffer/{share}/{name}"] for name in (*TYPES, "border")]
            assert min(shares) >= 0 and sum(shares) == pytest.approx(1.0), shares
        store = RrdReader(str(out / "train.rrd")).stream().collect()
        mesh = column(store, "/scene/terrain", "Mesh3D:vertex_positions")
        assert len(mesh[None]) == 330 * 330  # (16 m + 2 x 25 m border) a side at 0.1 m, every 2nd sample
        isb_points = column(store, "/buffer/isb", "Points3D:class_ids")
        assert isb_points and all(len(v) == 16 and min(v) >= 0 and max(v) < 4 for v in isb_points.values())
        hard = column(store, "/metrics/validation_return_hard", "Scalars:scalars")
        assert sorted(hard) == [2]


def test_resume_continues_the_quadruped_run(tmp_path):
    """Checkpoint -> --resume: iterations continue without gaps, the env state comes back from the checkpoint."""
    from apps.train_quadruped import main
    from learn.io import load_checkpoint

    out = tmp_path / "run"
    common = ["--no-progress", "--eval-every", "0", "--save-every", "1"]
    tiny = ["--device", "cpu", "--num-envs", "4", "--iterations", "1", *TERRAIN_FLAGS]
    main([*tiny, "--out", str(out), *common])
    saved = load_checkpoint(out / "checkpoint.pt")["env"]
    main(["--resume", str(out), "--iterations", "2", *common])
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2]
    assert int(saved["common_step"]) == 24
    assert int(load_checkpoint(out / "checkpoint.pt")["env"]["common_step"]) == 48


@wp.kernel
def motor_torque_kernel(task: K.LocoTask, x: wp.array2d(dtype=wp.float32), tau: wp.array(dtype=wp.float32)):
    k = wp.tid()
    tau[k] = K.motor_torque(task, x[k, 0], x[k, 1], x[k, 2])


def motor_torques(task, cases) -> np.ndarray:
    x = wp.array(np.array(cases, np.float32))
    tau = wp.zeros(len(cases), dtype=wp.float32)
    wp.launch(motor_torque_kernel, len(cases), inputs=[task, x, tau], device="cpu")
    return tau.numpy()


def test_motor_torque_pd_clip_and_dc_torque_speed_line(env):
    """(target, q, qd) -> torque: PD clipped at 80 N m; the DC motor (Kp 40, Kd 5, stall 120 N m, 7.5 rad/s)
    also caps drive torque along the motion at 120 (1 - qd / 7.5) and lets it brake up to 80."""
    cases = [
        (2.0, 0.0, 0.0),
        (0.0, 0.1, 1.0),
        (2.0, 0.0, 6.0),
        (2.0, 0.0, 9.0),
        (-2.0, 0.0, 6.0),
        (0.5, 0.0, -7.0),
    ]
    task = env._make_task()
    task.actuator = K.ACTUATOR_PD
    np.testing.assert_allclose(motor_torques(task, cases), [80.0, -10.0, 80.0, 80.0, -80.0, 54.0], rtol=1e-6)
    task.actuator, task.kp, task.kd = K.ACTUATOR_DC_MOTOR, 40.0, 5.0
    # case 3: 80 - 30 = 50 capped at 120 * (1 - 0.8) = 24; case 4: past the velocity limit no drive torque;
    # case 5: braking -110 capped at -80; case 6: 20 + 35 = 55 < the cap 120 * (1 + 7 / 7.5) for motion against qd
    expected = [80.0, -9.0, 24.0, 0.0, -80.0, 55.0]
    np.testing.assert_allclose(motor_torques(task, cases), expected, rtol=1e-5)


def test_dc_motor_env_stands_and_applies_its_torques():
    """With ``--env.actuator dc_motor`` the drive torques go through Newton's joint_f (MuJoCo's actuators get no
    gains); a robot at a tile centre stands on zero actions and every torque is inside the motor's limits."""
    cfg = QuadrupedEnvConfig(
        spawn="validation",
        noise_level=0.0,
        push_interval_s=0.0,
        actuator="dc_motor",
        kp=40.0,
        kd=5.0,
        random_initial_episode_length=False,
        terrain=TerrainConfig(num_rows=2, types=TYPES),
    )
    env = QuadrupedEnv(cfg, 2, "cpu", seed=0)
    for _ in range(25):
        env.step(torch.zeros(2, K.NUM_JOINTS))
    assert not env.dones.any() and env.episode_steps.tolist() == [25, 25]
    f = wp.to_torch(env.control.joint_f).view(2, K.DOFS)
    assert torch.all(f[:, :6] == 0.0)
    assert torch.all(f[:, 6:].abs() <= 80.0) and f[:, 6:].abs().sum() > 100.0  # the legs carry ~50 kg
    gain = env.solver.mjw_model.actuator_gainprm.numpy()[..., 0]
    assert np.all(gain == 0.0)


def test_capture_and_restore_check_their_inputs(env):
    """Ids outside [0, 4) or of a non-integer dtype, and a non-bool restore mask, are one-line errors."""
    for ids in (torch.tensor([4]), torch.tensor([-1, 0]), torch.tensor([0.5])):
        with pytest.raises(ValueError, match="capture"):
            env.capture(ids)
    with pytest.raises(ValueError, match="bool tensor"):
        env.restore(env.capture(), torch.tensor([1, 0, 1, 0]))
    assert torch.equal(env.capture(torch.tensor([3, 1]))[0], env.capture()[3])


def test_push_clock_runs_on_the_device_and_resumes(env):
    """legged_gym's push every N steps, counted on the device (a CUDA graph of many steps keeps the clock): with
    N = 2 the first step is the unpushed env's, the second sets only the base's horizontal velocity, within
    +-max_push_vel; the clock travels with the env's state."""
    from dataclasses import replace

    cfg = replace(env.cfg, push_interval_s=2 * env.policy_dt)
    pushed, plain = (QuadrupedEnv(c, 4, "cpu", seed=0) for c in (cfg, replace(cfg, push_interval_s=0.0)))
    zero = torch.zeros(4, K.NUM_JOINTS)

    def qd(e):
        return e.state_0.joint_qd.numpy().reshape(4, K.DOFS)

    for e in (pushed, plain):
        e.step(zero)
    np.testing.assert_array_equal(qd(pushed), qd(plain))
    for e in (pushed, plain):
        e.step(zero)
    assert not plain.dones.any()
    a, b = qd(pushed), qd(plain)
    np.testing.assert_array_equal(a[:, 2:], b[:, 2:])
    assert (a[:, :2] != b[:, :2]).all() and (np.abs(a[:, :2]) <= cfg.max_push_vel).all()
    saved = pushed.state_dict()
    assert pushed.common_step == 2 and int(saved["common_step"]) == 2
    pushed.step(zero)
    assert pushed.common_step == 3
    pushed.load_state_dict(saved)
    assert pushed.common_step == 2


def test_quadruped_rollout_changes_nothing_on_the_host(env, tmp_path):
    """What a rollout graph needs of the task (learn.captured_rollout): the runner's rollout on the quadruped
    writes every buffer in place and keeps no step state in Python."""
    from learn.runner import OnPolicyRunner, RunnerConfig
    from tests.learn.test_captured_rollout import PPO_SMALL, assert_rollout_is_static

    cfg = RunnerConfig(iterations=3, eval_every=0, save_every=100, progress=False)
    assert_rollout_is_static(OnPolicyRunner(env, PPO_SMALL, cfg, tmp_path, seed=0))


def test_graph_recording_unrolls_the_solver_loop_and_puts_it_back(env):
    """While a caller records steps into its own CUDA graph, MuJoCo Warp's solver loop runs its iterations
    unrolled (a conditional node would restart the capture); outside, the conditional loop comes back."""
    opt = env.solver.mjw_model.opt
    assert opt.graph_conditional
    with env.graph_recording():
        assert not opt.graph_conditional
    assert opt.graph_conditional
    with pytest.raises(RuntimeError), env.graph_recording():
        raise RuntimeError("a failed capture")
    assert opt.graph_conditional
