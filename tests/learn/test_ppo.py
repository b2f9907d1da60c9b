"""PPO pieces checked by hand: GAE with dones and time-outs, the adaptive learning rate, the KL, normaliser."""

import pytest
import torch

from learn.modules import EmpiricalNormalization
from learn.ppo import PPOConfig, adapt_learning_rate, gaussian_kl
from learn.storage import gae


def test_gae_against_hand_computed_reference():
    gamma, lam = 0.9, 0.8
    # one env, T = 3; the episode ends after step 1 (terminal), a new one runs steps 2..3
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[False], [True], [False]])
    last = torch.tensor([2.0])
    adv, ret = gae(rewards, values, dones, last, gamma, lam)
    d2 = 3.0 + 0.9 * 2.0 - 1.5  # 3.3
    d1 = 2.0 - 1.0  # terminal: no bootstrap -> 1.0
    d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    a2 = d2
    a1 = d1  # the done cuts the trace
    a0 = d0 + 0.9 * 0.8 * a1  # 2.12
    torch.testing.assert_close(adv.squeeze(1), torch.tensor([a0, a1, a2]))
    torch.testing.assert_close(ret, adv + values)


def test_time_out_bootstrap_folds_value_into_reward():
    """rsl_rl's rule: on a time-out the stored reward is r + gamma * V(s_t); GAE then treats it as terminal."""
    gamma, lam = 0.99, 0.95
    values = torch.tensor([[2.0]])
    r = torch.tensor([[1.0]])
    boot = r + gamma * values * torch.tensor([[1.0]])
    adv, ret = gae(boot, values, torch.tensor([[True]]), torch.tensor([100.0]), gamma, lam)
    torch.testing.assert_close(ret, torch.tensor([[1.0 + 0.99 * 2.0]]))  # last_values (100) is not used
    torch.testing.assert_close(adv, torch.tensor([[1.0 + 0.99 * 2.0 - 2.0]]))


def test_adaptive_learning_rate_rule():
    cfg = PPOConfig(desired_kl=0.01, lr_min=1e-5, lr_max=1e-2)
    assert adapt_learning_rate(1e-3, 0.03, cfg) == pytest.approx(1e-3 / 1.5)
    assert adapt_learning_rate(1e-3, 0.004, cfg) == pytest.approx(1.5e-3)
    assert adapt_learning_rate(1e-3, 0.01, cfg) == 1e-3
    assert adapt_learning_rate(1.2e-5, 0.5, cfg) == 1e-5  # floor
    assert adapt_learning_rate(9e-3, 1e-4, cfg) == 1e-2  # ceiling


def test_gaussian_kl_closed_form():
    mu0, s0 = torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.5]])
    mu1, s1 = torch.tensor([[0.5, 1.0]]), torch.tensor([[2.0, 0.5]])
    expected = (torch.log(torch.tensor(2.0)) + (1 + 0.25) / 8 - 0.5) + 0.0
    torch.testing.assert_close(gaussian_kl(mu0, s0, mu1, s1), expected.reshape(1), atol=1e-4, rtol=0)
    p = torch.distributions.Normal(mu0, s0)
    q = torch.distributions.Normal(mu1, s1)
    torch.testing.assert_close(
        gaussian_kl(mu0, s0, mu1, s1), torch.distributions.kl_divergence(p, q).sum(-1), atol=1e-4, rtol=0
    )


def test_running_normaliser_matches_batch_statistics():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1000, 3, generator=g) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    norm = EmpiricalNormalization(3)
    for chunk in x.split(137):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean, x.mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(norm.var, x.var(0, unbiased=False), atol=1e-4, rtol=1e-4)


def filled_storage(num_steps=4, num_envs=8, num_obs=3, num_actions=2):
    from learn.storage import RolloutStorage

    g = torch.Generator().manual_seed(0)
    s = RolloutStorage(num_steps, num_envs, num_obs, num_actions, "cpu")
    for _ in range(num_steps):
        z = torch.randn(num_envs, generator=g)
        obs = torch.randn(num_envs, num_obs, generator=g)
        actions = torch.randn(num_envs, num_actions, generator=g)
        rewards, dones, values, log_probs = z, z > 1.0, z * 0.5, -z.abs()
        no_time_outs = torch.zeros(num_envs, dtype=torch.bool)
        mu, sigma = torch.zeros(num_envs, num_actions), torch.ones(num_envs, num_actions)
        s.add(obs, actions, rewards, dones, no_time_outs, values, log_probs, mu, sigma)
    s.compute_returns(torch.zeros(num_envs), 0.99, 0.95)
    return s


def test_update_reads_the_device_once_per_minibatch(monkeypatch):
    """The update's host syncs (each one idles a GPU): one per minibatch for the KL and the loss's finiteness,
    plus one for the statistics at the end -- counted as Tensor.item / tolist / bool calls outside torch.optim
    (Adam's step counters are host tensors: reading them costs no sync)."""
    import traceback

    from learn.ppo import PPO, build_policy

    cfg = PPOConfig(num_epochs=2, num_minibatches=3, actor_hidden=[8], critic_hidden=[8])
    ppo = PPO(build_policy(3, 2, cfg), cfg, torch.Generator().manual_seed(1))
    storage = filled_storage()
    reads = []

    def counting(name, original):
        def read(self, *args, **kwargs):
            caller = traceback.extract_stack()[-2].filename
            if "torch/optim" not in caller:
                reads.append((name, caller))
            return original(self, *args, **kwargs)

        return read

    for name in ("item", "tolist", "__bool__"):
        monkeypatch.setattr(torch.Tensor, name, counting(name, getattr(torch.Tensor, name)))
    out = ppo.update(storage)
    monkeypatch.undo()
    assert len(reads) == 2 * 3 + 1, reads
    assert set(out) == {"value_loss", "surrogate_loss", "entropy", "kl", "learning_rate"}
    assert all(v == v for v in out.values()) and out["value_loss"] > 0.0


def test_minibatch_permutations_are_drawn_per_epoch_in_order():
    """The permutations, drawn up front, are the ones a per-epoch draw from the same generator gives."""
    storage = filled_storage()
    g = torch.Generator().manual_seed(5)
    seen = [b["obs"] for b in storage.minibatches(2, 3, g)]
    g2 = torch.Generator().manual_seed(5)
    flat = storage.observations.flatten(0, 1)
    expected = []
    for _ in range(3):
        perm = torch.randperm(flat.shape[0], generator=g2)
        expected += [flat[perm[:16]], flat[perm[16:]]]
    for a, b in zip(seen, expected, strict=True):
        torch.testing.assert_close(a, b)


def test_storage_take_copies_a_block_and_refuses_a_block_of_another_size():
    """A pack's storage hands each run its block of envs (learn.pack); a block that does not match the run's
    env count is a one-line error, not a broadcast copy."""
    from learn.storage import RolloutStorage

    pack = RolloutStorage(3, 6, 2, 1, "cpu", state_dim=2)
    pack._steps.copy_(torch.arange(pack._steps.numel(), dtype=torch.float32).view_as(pack._steps))
    pack._flags[:, 4] = True
    pack.step = 3
    run = RolloutStorage(3, 2, 2, 1, "cpu")  # no states: the pack's last columns are left out
    run.take(pack, slice(4, 6))
    width = run._steps.shape[-1]
    assert torch.equal(run._steps, pack._steps[:, 4:6, :width]) and run.dones[:, 0].all() and run.step == 3
    with pytest.raises(ValueError, match="is not this storage's 2"):
        run.take(pack, slice(4, 5))
