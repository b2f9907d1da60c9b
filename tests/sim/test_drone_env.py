"""Drone-racing env: gate events, terminations, observation, capture/restore (CPU device)."""

import math

import numpy as np
import pytest
import torch
import warp as wp

from sim.drone import kernels as K
from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.drone.tracks import SPLIT_S, TrackData, circle_track, get_track, track_to_warp


@wp.kernel
def crossing_kernel(
    track: TrackData, p0: wp.array(dtype=wp.vec3), p1: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)
):
    i = wp.tid()
    out[i] = K.gate_crossing(track, 0, p0[i], p1[i])


def classify(track, segments):
    p0 = wp.array(np.array([s[0] for s in segments], dtype=np.float32), dtype=wp.vec3)
    p1 = wp.array(np.array([s[1] for s in segments], dtype=np.float32), dtype=wp.vec3)
    out = wp.zeros(len(segments), dtype=wp.int32)
    wp.launch(crossing_kernel, len(segments), inputs=[track_to_warp(track, "cpu"), p0, p1, out])
    return out.numpy().tolist()


def test_gate_crossing_on_crafted_segments():
    # Split-S gate 1: centre (-0.9, -1.27, 3.48), yaw 90 deg -> normal +y, lateral axis -x, opening 1.5 m.
    c = np.array(SPLIT_S.gate_centers[0])
    y = np.array([0.0, 1.0, 0.0])
    lat = np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    segments = [
        (c - 0.2 * y, c + 0.2 * y),  # through the centre, forward -> pass
        (
            c - 0.2 * y + 0.7 * lat + 0.7 * up,
            c + 0.2 * y + 0.7 * lat + 0.7 * up,
        ),  # near the corner, inside -> pass
        (c + 0.2 * y, c - 0.2 * y),  # backwards through the opening -> nothing
        (c - 0.2 * y + 0.9 * lat, c + 0.2 * y + 0.9 * lat),  # through the frame (0.75..1.05) -> crash
        (c - 0.2 * y + 2.0 * up, c + 0.2 * y + 2.0 * up),  # well above the gate -> nothing
        (c - 0.5 * y, c - 0.1 * y),  # stops short of the plane -> nothing
        (c + 0.2 * y - 0.9 * up, c - 0.2 * y - 0.9 * up),  # backwards through the frame -> crash
    ]
    assert classify(SPLIT_S, segments) == [1, 1, 0, 2, 0, 0, 2]


@pytest.fixture(scope="module")
def env():
    return DroneRacingEnv(DroneEnvConfig(), num_envs=6, track="circle", device="cpu", seed=3)


def hover(env):
    return env.hover_policy_action().repeat(env.num_envs, 1)


def test_nominal_reset_and_observation(env):
    env.reset()
    track = circle_track()
    pos = env.states[:, K.POS : K.POS + 3].numpy()
    assert np.abs(pos - np.array(track.start)).max() <= env.cfg.start_pos_noise + 1e-6
    # Observation corners: rotate back with the drone attitude and compare to the world-frame gate corners.
    q = env.states[0, K.QUAT : K.QUAT + 4].numpy()
    yaw = 2 * math.atan2(q[2], q[3])
    rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    corners_body = env.obs[0, :12].numpy().reshape(4, 3)
    corners_world = corners_body @ rot.T + pos[0]
    g_yaw = math.radians(track.gate_yaws_deg[0])
    g_rot = np.array(
        [[math.cos(g_yaw), -math.sin(g_yaw), 0], [math.sin(g_yaw), math.cos(g_yaw), 0], [0, 0, 1]]
    )
    expected = track.corners_local() @ g_rot.T + np.array(track.gate_centers[0])
    np.testing.assert_allclose(corners_world, expected, atol=1e-5)
    assert env.obs.shape == (6, 18)


def test_crash_on_ground_ends_episode(env):
    env.reset()
    states = env.capture()
    states[:, K.POS + 2] = 0.01
    states[:, K.VEL + 2] = -3.0
    env.restore(states, torch.ones(6, dtype=torch.bool))
    _, rew, dones, extras = env.step(hover(env))
    assert dones.all() and not extras["time_outs"].any()
    assert (extras["episode"]["outcome"] == K.OUTCOME_CRASH).all()
    assert (rew < -env.cfg.crash_penalty + 1.0).all()
    # the env was reset to the nominal start
    assert (env.states[:, K.STEPS] == 0).all() and (env.states[:, K.POS + 2] > 1.0).all()


def test_time_out_is_flagged(env):
    env.reset()
    states = env.capture()
    states[:, K.STEPS] = env.max_episode_length - 1
    env.restore(states, torch.ones(6, dtype=torch.bool))
    _, _, dones, extras = env.step(hover(env))
    assert dones.all() and extras["time_outs"].all()
    assert (extras["episode"]["outcome"] == K.OUTCOME_TIMEOUT).all()
    assert (extras["episode"]["steps"] == env.max_episode_length).all()


def test_gate_pass_and_lap_completion(env):
    """Place the drone just before the last gate with all but one gate passed, flying through it."""
    env.reset()
    track = circle_track()
    last = track.num_gates - 1
    c = np.array(track.gate_centers[last])
    yaw = math.radians(track.gate_yaws_deg[last])
    n = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    states = env.capture()
    states[:, K.POS : K.POS + 3] = torch.tensor(c - 0.05 * n, dtype=torch.float32)
    states[:, K.VEL : K.VEL + 3] = torch.tensor(5.0 * n, dtype=torch.float32)
    states[:, K.GATE] = last
    states[:, K.PASSED] = last
    states[:, K.STEPS] = 150
    states[:, K.PREV_DIST] = 0.05
    env.restore(states, torch.ones(6, dtype=torch.bool))
    _, rew, dones, extras = env.step(hover(env))
    assert dones.all() and not extras["time_outs"].any()
    assert (extras["episode"]["outcome"] == K.OUTCOME_LAP).all()
    assert (rew > env.cfg.w_gate - 0.5).all()
    m = env.episode_metrics(extras["episode"]["outcome"], extras["episode"]["steps"])
    assert m["success"].all()
    np.testing.assert_allclose(m["lap_time"].numpy(), 151 * 0.02, rtol=1e-6)


def test_capture_restore_round_trip(env):
    env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        env.step(torch.rand(6, 4, generator=g) * 0.4 - 0.2 + hover(env))
    snapshot = env.capture()
    obs_snapshot = env.obs.clone()
    actions = [torch.rand(6, 4, generator=g) * 0.4 - 0.2 + hover(env) for _ in range(3)]
    for a in actions:
        env.step(a)
    future = env.capture()
    before = env.capture()
    obs_before = env.obs.clone()
    mask = torch.tensor([True, False, True, False, False, True])
    env.restore(snapshot, mask)
    after = env.capture()
    assert torch.equal(after[mask], snapshot[mask])
    assert torch.equal(after[~mask], before[~mask])
    assert torch.equal(env.obs[mask], obs_snapshot[mask])
    assert torch.equal(env.obs[~mask], obs_before[~mask])
    # replaying the same actions from the restored state reproduces the same future exactly
    env.restore(snapshot, torch.ones(6, dtype=torch.bool))
    for a in actions:
        env.step(a)
    assert torch.equal(env.capture(), future)
    # capture of chosen env ids goes through the gather kernel
    ids = torch.tensor([4, 1])
    assert torch.equal(env.capture(ids), future[ids])


def test_restore_rejects_wrong_shapes(env):
    with pytest.raises(ValueError, match="restore"):
        env.restore(torch.zeros(3, env.state_dim), torch.ones(3, dtype=torch.bool))


@pytest.mark.parametrize(
    "ids, message",
    [
        (torch.tensor([0, 6]), r"\[0, 6\), got 0\.\.6"),
        (torch.tensor([1_000_000]), "must lie in"),
        (torch.tensor([-1]), "must lie in"),
        (torch.tensor([0.0, 1.0]), "integer tensor"),
        (torch.tensor([True, False]), "integer tensor"),
        (torch.tensor([[0, 1]]), "1-D"),
        ([0, 1], "1-D"),
    ],
)
def test_capture_rejects_ids_outside_the_env(env, ids, message):
    """An id past num_envs used to read whatever lay past the arrays (1 000 000: a segmentation fault)."""
    with pytest.raises(ValueError, match=message):
        env.capture(ids)
    assert env.capture(torch.tensor([5, 0], dtype=torch.int64)).shape == (2, env.state_dim)
    assert env.capture(torch.tensor([], dtype=torch.int64)).shape == (0, env.state_dim)


def test_restore_rejects_a_mask_that_is_not_bool(env):
    with pytest.raises(ValueError, match="bool tensor"):
        env.restore(env.capture(), torch.ones(env.num_envs, dtype=torch.int64))
    with pytest.raises(ValueError, match="floating-point"):
        env.restore(env.capture().long(), torch.ones(env.num_envs, dtype=torch.bool))


def test_unknown_track_is_one_line_error():
    with pytest.raises(ValueError, match="unknown track 'nope'"):
        get_track("nope")


def test_outputs_share_warp_memory(env):
    assert env.obs.data_ptr() == env._obs.ptr
    assert env.rewards.data_ptr() == env._reward.ptr
    assert env.states.data_ptr() == env._rows.ptr


def test_tanh_actions_are_the_clipped_env_fed_tanh_of_them():
    """With ``actions="tanh"`` (the default, agile_flight's) a step with actions x is the clip env's step with
    tanh(x): same states and rewards; actions beyond [-1, 1] move the drone differently from their clipped
    value; hover stays hover."""
    env = DroneRacingEnv(DroneEnvConfig(), num_envs=6, track="circle", device="cpu", seed=3)
    clip = DroneRacingEnv(DroneEnvConfig(actions="clip"), num_envs=6, track="circle", device="cpu", seed=3)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        x = torch.randn(6, 4, generator=g) * 2.0
        _, r_tanh, _, _ = env.step(x)
        _, r_clip, _, _ = clip.step(torch.tanh(x))
        torch.testing.assert_close(env.states, clip.states)
        torch.testing.assert_close(r_tanh, r_clip)
    torch.testing.assert_close(torch.tanh(env.hover_policy_action()), clip.hover_policy_action())
    assert (x.abs() > 1.0).any()  # actions the clip would saturate
    with pytest.raises(ValueError, match=r"env\.actions"):
        DroneEnvConfig(actions="sigmoid").validate()
