"""The rollout's stacked policy (learn.stacked): one run's stack is its ActorCritic's distribution and value, and a
stack of R runs gives each run exactly what its stack of one gives -- the ground of a pack's runs equalling the
runs alone."""

from __future__ import annotations

import pytest
import torch

from learn.modules import ActorCritic
from learn.stacked import StackedPolicy

OBS, ACT, N = 9, 3, 16


def _policy(seed: int, normalize: bool = True) -> ActorCritic:
    torch.manual_seed(seed)
    p = ActorCritic(OBS, ACT, (32, 16), (24, 16), normalize_obs=normalize, init_std=0.5 + seed)
    if normalize:
        p.update_normalizer(torch.randn(64, OBS) * (seed + 1) + seed)
    return p


@pytest.mark.parametrize("normalize", [True, False])
def test_a_stack_of_one_is_the_policy_sampled_from_its_generator(normalize):
    policy = _policy(0, normalize)
    obs = torch.randn(N, OBS) * 3
    actions, log_prob, mu, sigma, values = StackedPolicy([policy], N).act_and_value(
        obs, [torch.Generator().manual_seed(5)]
    )
    dist = policy.distribution(obs)
    eps = torch.randn(N, ACT, generator=torch.Generator().manual_seed(5))
    assert torch.equal(mu[0], dist.mean) and torch.equal(sigma[0], dist.stddev)
    assert torch.equal(actions, dist.mean + dist.stddev * eps)
    torch.testing.assert_close(log_prob[0], dist.log_prob(actions).sum(-1))
    torch.testing.assert_close(values[0], policy.evaluate(obs))  # BLAS paths may round differently


def test_each_run_of_a_stack_gets_what_its_stack_of_one_gives_bit_for_bit():
    policies = [_policy(s) for s in range(3)]
    stack = StackedPolicy(policies, N)
    with torch.no_grad():  # a run's update moves its parameters; refresh copies them in
        policies[1].actor[0].weight.mul_(1.5)
        policies[2].obs_normalizer.mean.add_(0.25)
        policies[0].log_std.sub_(0.1)
    stack.refresh()
    obs = torch.randn(3 * N, OBS) * 2
    together = stack.act_and_value(obs, [torch.Generator().manual_seed(10 + r) for r in range(3)])
    for r, policy in enumerate(policies):
        rows = slice(r * N, (r + 1) * N)
        alone = StackedPolicy([policy], N).act_and_value(obs[rows], [torch.Generator().manual_seed(10 + r)])
        assert torch.equal(together[0][rows], alone[0])
        for k in range(1, 5):
            assert torch.equal(together[k][r], alone[k][0]), k
        assert torch.equal(stack.evaluate(obs)[r], StackedPolicy([policy], N).evaluate(obs[rows])[0])
    assert not torch.equal(together[0][:N], together[0][N : 2 * N])  # the runs' own parameters and noise


def test_a_stack_refuses_mixed_architectures_and_missing_generators():
    other = ActorCritic(OBS, ACT, (32, 16), (24, 8))
    with pytest.raises(ValueError, match="architecture"):
        StackedPolicy([_policy(0), other], N)
    stack = StackedPolicy([_policy(0), _policy(1)], N)
    with pytest.raises(ValueError, match="one generator per run"):
        stack.act_and_value(torch.zeros(2 * N, OBS), [torch.Generator()])
    with pytest.raises(ValueError, match="2 x 16 observations"):
        stack.act_and_value(torch.zeros(N, OBS), [torch.Generator(), torch.Generator()])
