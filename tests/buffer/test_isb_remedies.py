"""The ISB's remedies (a V-size gate, a ramped p) and the figures that measure its mechanism: what restarted
episodes earn and how often they fall against nominal ones, and how far V's states and the picks lie from the
nominal start; and the clustering's warm start across selections."""

from types import SimpleNamespace

import pytest
import torch

from buffer.isb import (
    FOLLOW_DECAY,
    GUARD_FLOOR,
    BufferConfig,
    InitialStateBuffer,
    follow_sums,
    prob_scale,
    reach_figures,
    start_figures,
    start_sums,
    validate_buffer,
)


class _PlaneEnv:
    """States are (x, y, z); env e starts at (e, 0, 0). No reward terms: the filter sums the rewards PPO sees."""

    num_envs, state_dim, num_obs, device = 4, 3, 3, "cpu"

    def positions(self, states):
        return states[:, :3]

    def restore(self, states, mask, new_episode=False):
        pass  # no episode ends in these rollouts: the restarts never pick an env

    def nominal_origins(self):
        return torch.stack([torch.arange(4.0), torch.zeros(4), torch.zeros(4)], dim=1)


def _storage(T, N, value=1.0, states=None):
    states = torch.full((T, N, 3), value) if states is None else states
    z = torch.zeros(T, N, dtype=torch.bool)
    return SimpleNamespace(
        states=states,
        observations=states.clone(),
        rewards=torch.ones(T, N),
        dones=z,
        time_outs=z.clone(),
        num_steps=T,
    )


def _rollout(isb, T, value=1.0, outcome=None, states=None):
    """T steps of the ISB's hooks. ``outcome`` None: no episode ends; else (num_envs,) outcome codes every env's
    episode ends with at the last step (the extras report them). ``states`` (T, num_envs, 3): the rollout's
    states (default: all ``value``)."""
    env, n = isb.env, isb.env.num_envs
    dones = torch.zeros(T, n, dtype=torch.bool)
    if outcome is not None:
        dones[-1] = True
    isb.before_rollout()
    for t in range(T):
        extras = {}
        if outcome is not None:
            extras = {
                "time_outs": torch.zeros(n, dtype=torch.bool),
                "episode": {"outcome": outcome, "steps": None},
            }
        isb.after_env_step(env, dones[t], extras)
    storage = _storage(T, n, value, states)
    storage.dones = dones
    isb.after_rollout(storage, torch.zeros(T, n, dtype=torch.bool))


def test_start_sums_split_steps_reward_failures_and_successes_by_how_the_episode_began():
    rewards = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    dones = torch.tensor([[0, 1], [1, 0], [1, 1]], dtype=torch.bool)
    time_outs = torch.tensor([[0, 0], [0, 0], [1, 0]], dtype=torch.bool)
    nominal = torch.tensor([[1, 1], [1, 0], [0, 0]], dtype=torch.bool)
    succeeded = torch.tensor([[0, 1], [0, 0], [0, 0]], dtype=torch.bool)  # (0, 1) ended with a lap
    sums = start_sums(rewards, dones, time_outs, nominal, succeeded)
    # nominal: steps (0,0) (0,1) (1,0): reward 1+2+3, 2 ends, of them 1 a success and 1 a failure ((1,0));
    # restarted: (1,1) (2,0) (2,1): reward 4+5+6, 2 ends, a failure at (2,1) only ((2,0) timed out)
    assert sums.tolist() == [3.0, 6.0, 1.0, 2.0, 1.0, 3.0, 15.0, 1.0, 2.0, 0.0]
    assert start_sums(rewards, dones, time_outs, nominal).tolist()[:5] == [
        3.0,
        6.0,
        2.0,
        2.0,
        0.0,
    ]  # no outcomes
    figures = start_figures(sums.tolist())
    assert figures == {
        "buffer/reward_per_step_nominal": 2.0,
        "buffer/falls_per_1k_steps_nominal": pytest.approx(1000 / 3),
        "buffer/success_share_nominal": 0.5,
        "buffer/reward_per_step_restarted": 5.0,
        "buffer/falls_per_1k_steps_restarted": pytest.approx(1000 / 3),
        "buffer/success_share_restarted": 0.0,
    }
    assert start_figures([2.0, 1.0, 0.0, 0.0, 0.0, *[0.0] * 5]).keys() == {
        "buffer/reward_per_step_nominal",
        "buffer/falls_per_1k_steps_nominal",
    }  # no restarted step and no ended episode: neither's figures


def test_the_guard_cuts_p_by_the_failure_ratio_and_follow_by_the_nominal_success_share():
    # [steps, reward, failures, ends, successes] nominal, then restarted
    sums = [100.0, 0.0, 1.0, 4.0, 3.0, 100.0, 0.0, 9.0, 9.0, 0.0]
    off = BufferConfig(buffer="random")
    assert prob_scale(off, sums) == 1.0 and prob_scale(BufferConfig(isb_fail_guard=1.0), None) == 1.0
    assert prob_scale(BufferConfig(isb_fail_guard=1.0), sums) == pytest.approx(0.2)  # (1+1)/(9+1)
    assert prob_scale(BufferConfig(isb_fail_guard=10.0), sums) == 1.0  # ten times the nominal rate tolerated
    many = [*sums[:7], 99.0, *sums[8:]]
    assert prob_scale(BufferConfig(isb_fail_guard=1.0), many) == GUARD_FLOOR
    assert prob_scale(BufferConfig(isb_follow_success=True), sums) == pytest.approx(0.75)
    both = BufferConfig(isb_fail_guard=1.0, isb_follow_success=True)
    assert prob_scale(both, sums) == pytest.approx(0.15)
    no_restarts = [*sums[:5], 0.0, 0.0, 0.0, 0.0, 0.0]
    assert prob_scale(both, no_restarts) == pytest.approx(0.75)  # the guard has nothing to compare
    assert follow_sums(None, sums) == sums
    assert follow_sums([1.0] * 10, sums) == [FOLLOW_DECAY + s for s in sums]


class _OutcomeEnv(_PlaneEnv):
    """The plane env whose ended episodes report outcomes: code 3 is a success (as the drone's lap)."""

    def episode_metrics(self, outcome, steps):
        return {"success": outcome == 3}


def test_follow_sets_the_p_in_force_from_the_outcomes_the_steps_report_and_a_checkpoint_keeps_it():
    cfg = BufferConfig(buffer="random", isb_size=8, isb_prob=0.8, isb_follow_success=True)
    isb = InitialStateBuffer(cfg, _OutcomeEnv(), gamma=0.99, lam=0.95)
    _rollout(isb, 5, outcome=torch.tensor([3, 3, 3, 1]))  # 3 of the 4 nominal episodes succeed
    m = isb.metrics()
    assert m["buffer/success_share_nominal"] == 0.75 and m["buffer/falls_per_1k_steps_nominal"] == 50.0
    assert m["buffer/isb_prob"] == pytest.approx(0.6)
    torch.testing.assert_close(isb.restarts.prob, torch.full((1, 4), 0.6))
    _rollout(isb, 5, outcome=torch.tensor([1, 1, 1, 1]))  # all crash: (3 decayed) / (4 decayed + 4)
    p = 0.8 * (3 * FOLLOW_DECAY) / (4 * FOLLOW_DECAY + 4)
    assert isb.restart_prob() == pytest.approx(p)
    fresh = InitialStateBuffer(cfg, _OutcomeEnv(), gamma=0.99, lam=0.95)
    fresh.load_state_dict(isb.state_dict())
    torch.testing.assert_close(fresh.restarts.prob, torch.full((1, 4), p))


def test_reach_is_the_horizontal_distance_from_each_states_own_envs_start():
    env = _PlaneEnv()
    states = torch.tensor([[3.0, 4.0, 9.0], [1.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
    env_ids = torch.tensor([0, 1, 2])  # distances 5 (z ignored), 0, 2
    v_mean, v_p90, p_mean, p_p90 = reach_figures(env, states, env_ids, torch.tensor([0, 0, 2])).tolist()
    assert v_mean == pytest.approx(7 / 3) and v_p90 == pytest.approx(2 + 0.8 * 3)
    assert p_mean == pytest.approx(4.0) and p_p90 == pytest.approx(5.0)


def test_the_gate_waits_for_v_to_hold_enough_states_and_the_ramp_raises_p_per_selection():
    """4 envs x 5 steps = 20 states per rollout; gate 50: the first selection comes with the third rollout (60
    states), and p climbs 0.8/3, 0.8*2/3, 0.8 over three selections; the restarts draw with the p in force, and a
    checkpoint carries the count."""
    cfg = BufferConfig(buffer="random", isb_size=8, isb_min_visited=50, isb_prob_ramp=3, isb_prob=0.8)
    isb = InitialStateBuffer(cfg, _PlaneEnv(), gamma=0.99, lam=0.95)
    seen = []
    for _ in range(5):
        _rollout(isb, 5)
        seen.append((isb.isb.shape[0], round(isb.metrics()["buffer/isb_prob"], 6)))
    assert seen == [(0, 0.0), (0, 0.0), (8, round(0.8 / 3, 6)), (8, round(1.6 / 3, 6)), (8, 0.8)]
    torch.testing.assert_close(isb.restarts.prob, torch.full((1, 4), 0.8))
    fresh = InitialStateBuffer(cfg, _PlaneEnv(), gamma=0.99, lam=0.95)
    state = isb.state_dict()
    state["selections"] = torch.tensor(1)
    fresh.load_state_dict(state)
    assert fresh.selections == 1
    torch.testing.assert_close(fresh.restarts.prob, torch.full((1, 4), 0.8 / 3))


def test_without_remedies_p_is_the_papers_from_the_first_selection():
    isb = InitialStateBuffer(BufferConfig(buffer="random", isb_size=8), _PlaneEnv(), gamma=0.99, lam=0.95)
    _rollout(isb, 5)
    assert isb.isb.shape[0] == 8 and isb.metrics()["buffer/isb_prob"] == pytest.approx(0.8)
    m = isb.metrics()  # every state of this rollout began at the nominal start, none fell
    assert m["buffer/reward_per_step_nominal"] == 1.0 and m["buffer/falls_per_1k_steps_nominal"] == 0.0
    assert "buffer/reward_per_step_restarted" not in m
    # every state at (1, 1), env e's start at (e, 0): distances sqrt 2, 1, sqrt 2, sqrt 5, five states each
    assert m["buffer/visited_reach_mean"] == pytest.approx((2 * 2**0.5 + 1 + 5**0.5) / 4)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"isb_min_visited": -1}, "isb_min_visited"),
        ({"isb_prob_ramp": -2}, "isb_prob_ramp"),
        ({"isb_min_visited": 60_000}, "never be used"),
        ({"isb_fail_guard": -1.0}, "isb_fail_guard must be >= 0"),
    ],
)
def test_bad_remedy_settings_are_one_line_errors(change, message):
    with pytest.raises(ValueError, match=message):
        validate_buffer(BufferConfig(buffer="random", **change))


def test_a_warm_started_isb_clusters_from_its_last_centres_and_a_checkpoint_keeps_them():
    """``kmeans_warm_start``: each selection's k-means starts from the previous one's centres (the obs strategy,
    K = 4, on 40 random states a rollout), and a buffer loaded from the checkpoint picks what the original picks."""
    cfg = BufferConfig(buffer="obs", isb_size=8, num_clusters=4, kmeans_warm_start=True, kmeans_graph=False)
    isb = InitialStateBuffer(cfg, _PlaneEnv(), gamma=0.99, lam=0.95)
    g = torch.Generator().manual_seed(0)
    seen = []
    from buffer import strategies

    real = strategies._cluster_select

    def spy(x, n, ctx):
        seen.append(None if ctx.warm_centers is None else ctx.warm_centers.clone())
        return (yield from real(x, n, ctx))

    strategies._cluster_select = spy
    try:
        for _ in range(3):
            _rollout(isb, 10, states=torch.rand(10, 4, 3, generator=g))
            if len(seen) >= 2:
                assert seen[-2] is None or seen[-1] is not None
        first_centres = isb.centers.clone()
        fresh = InitialStateBuffer(cfg, _PlaneEnv(), gamma=0.99, lam=0.95)
        fresh.load_state_dict(isb.state_dict())
        torch.testing.assert_close(fresh.centers, first_centres, rtol=0, atol=0)
        states = torch.rand(10, 4, 3, generator=g)
        _rollout(isb, 10, states=states)
        torch.testing.assert_close(seen[-1], first_centres, rtol=0, atol=0)  # started from the last centres
        _rollout(fresh, 10, states=states)
    finally:
        strategies._cluster_select = real
    torch.testing.assert_close(fresh.isb, isb.isb, rtol=0, atol=0)
    torch.testing.assert_close(fresh.centers, isb.centers, rtol=0, atol=0)
    assert seen[0] is None  # the first selection seeds: no centres yet
