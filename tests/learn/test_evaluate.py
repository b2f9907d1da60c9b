"""learn.evaluate: every evaluation starts from the env as built, and a batched evaluation (a pack's runs, one
block each) gives every block the numbers its run gets alone, also when other blocks keep stepping past the end
of its episodes."""

import dataclasses
import math

import pytest
import torch

from apps.train_drone import drone_ppo
from learn.evaluate import evaluate_blocks
from learn.ppo import build_policy
from learn.stacked import StackedPolicy
from sim.drone.env import DroneEnvConfig, DroneRacingEnv

N = 8
CFG = dataclasses.replace(DroneEnvConfig(), episode_length_s=3.0)


def _same(a: list[dict], b: list[dict]) -> bool:
    """Equal summaries, NaN (no successful lap) equal to NaN."""
    same = lambda x, y: x == y or (math.isnan(x) and math.isnan(y))  # noqa: E731
    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(same(x[k], y[k]) for k in x) for x, y in zip(a, b, strict=True)
    )


def _policy(env: DroneRacingEnv, action: torch.Tensor, seed: int):
    """An actor whose mean action is ``action`` plus a little of the observation (so the envs differ)."""
    torch.manual_seed(seed)
    policy = build_policy(env.num_obs, env.num_actions, drone_ppo())
    last = policy.actor[-1]
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.copy_(action)
    return policy


@pytest.fixture(scope="module")
def policies():
    env = DroneRacingEnv(CFG, N, "circle", "cpu", seed=0)
    hover = env.hover_policy_action()
    falling = hover.clone()
    falling[0] = -3.0  # no thrust: every drone falls within a few steps
    return _policy(env, hover, 1), _policy(env, falling, 2)


def test_every_evaluation_starts_from_the_env_as_built(policies):
    env = DroneRacingEnv(CFG, N, "circle", "cpu", seed=5)
    start, stack = env.state_dict(), StackedPolicy([policies[0]], N)
    first = evaluate_blocks(env, stack, 1, start)
    for _ in range(7):  # the env moves on (its random streams too), as training between evaluations would
        env.step(torch.randn(N, env.num_actions))
    assert _same(evaluate_blocks(env, stack, 1, start), first)


def test_a_batched_evaluation_gives_each_block_its_alone_numbers(policies):
    hovering, falling = policies
    alone = []
    for policy, seed in ((falling, 3), (hovering, 4)):
        env = DroneRacingEnv(CFG, N, "circle", "cpu", seed=seed)
        start, stack = env.state_dict(), StackedPolicy([policy], N)
        alone.append([evaluate_blocks(env, stack, 1, start)[0] for _ in range(2)])
    env = DroneRacingEnv(CFG, 2 * N, "circle", "cpu", seed=(3, 4))
    start, stack = env.state_dict(), StackedPolicy([falling, hovering], N)
    batched = [evaluate_blocks(env, stack, 2, start) for _ in range(2)]
    assert alone[0][0]["eval/episode_length"] + 8 < alone[1][0]["eval/episode_length"]  # block 0 ends early
    for i in range(2):  # the second evaluation follows one that stepped block 0 past its episodes' end
        assert _same(batched[i], [alone[0][i], alone[1][i]])
    with pytest.raises(ValueError, match="do not split into 3 blocks"):
        evaluate_blocks(env, stack, 3, start)
