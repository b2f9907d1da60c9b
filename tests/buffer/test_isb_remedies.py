"""The ISB's remedies (a V-size gate, a ramped p) and the figures that measure its mechanism: what restarted
episodes earn and how often they fall against nominal ones, and how far V's states and the picks lie from the
nominal start."""

from types import SimpleNamespace

import pytest
import torch

from buffer.isb import (
    BufferConfig,
    InitialStateBuffer,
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


def _storage(T, N, value=1.0):
    states = torch.full((T, N, 3), value)
    z = torch.zeros(T, N, dtype=torch.bool)
    return SimpleNamespace(
        states=states,
        observations=states.clone(),
        rewards=torch.ones(T, N),
        dones=z,
        time_outs=z.clone(),
        num_steps=T,
    )


def _rollout(isb, T, value=1.0):
    env = isb.env
    isb.before_rollout()
    for _ in range(T):
        isb.after_env_step(env, torch.zeros(env.num_envs, dtype=torch.bool))
    starts = torch.zeros(T, env.num_envs, dtype=torch.bool)
    isb.after_rollout(_storage(T, env.num_envs, value), starts)


def test_start_sums_split_steps_reward_and_falls_by_how_the_episode_began():
    rewards = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    dones = torch.tensor([[0, 1], [1, 0], [1, 1]], dtype=torch.bool)
    time_outs = torch.tensor([[0, 0], [0, 0], [1, 0]], dtype=torch.bool)
    nominal = torch.tensor([[1, 1], [1, 0], [0, 0]], dtype=torch.bool)
    sums = start_sums(rewards, dones, time_outs, nominal)
    # nominal: steps (0,0) (0,1) (1,0): reward 1+2+3, falls at (0,1) and (1,0); restarted: (1,1) (2,0) (2,1):
    # reward 4+5+6, falls at (2,1) only ((2,0) timed out)
    assert sums.tolist() == [3.0, 6.0, 2.0, 3.0, 15.0, 1.0]
    figures = start_figures(sums.tolist())
    assert (
        figures["buffer/reward_per_step_nominal"] == 2.0
        and figures["buffer/reward_per_step_restarted"] == 5.0
    )
    assert figures["buffer/falls_per_1k_steps_nominal"] == pytest.approx(2000 / 3)
    assert figures["buffer/falls_per_1k_steps_restarted"] == pytest.approx(1000 / 3)
    assert start_figures([2.0, 1.0, 0.0, 0.0, 0.0, 0.0]).keys() == {
        "buffer/reward_per_step_nominal",
        "buffer/falls_per_1k_steps_nominal",
    }  # no restarted step: no restarted figures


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
    torch.testing.assert_close(isb._restarts.prob, torch.full((1, 4), 0.8))
    fresh = InitialStateBuffer(cfg, _PlaneEnv(), gamma=0.99, lam=0.95)
    state = isb.state_dict()
    state["selections"] = torch.tensor(1)
    fresh.load_state_dict(state)
    assert fresh.selections == 1
    torch.testing.assert_close(fresh._restarts.prob, torch.full((1, 4), 0.8 / 3))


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
    ],
)
def test_bad_remedy_settings_are_one_line_errors(change, message):
    with pytest.raises(ValueError, match=message):
        validate_buffer(BufferConfig(buffer="random", **change))
