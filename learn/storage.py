"""Rollout storage and generalised advantage estimation (GAE), laid out [time, env, ...]."""

from __future__ import annotations

from collections.abc import Iterator

import torch

from learn.distributed import all_sum


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_values: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages A_t = sum_l (gamma lam)^l delta_{t+l}, delta_t = r_t + gamma V(s_{t+1}) (1 - d_t) - V(s_t).

    rewards, values, dones: (T, N); last_values: (N,) = V of the observation after the last step.
    Time-outs are handled before this call by folding gamma * V(s_t) into r_t (rsl_rl's bootstrap), so here a
    done always cuts the return. Returns (advantages, returns = advantages + values), both (T, N)."""
    T = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    next_adv = torch.zeros_like(last_values)
    next_values = last_values
    not_done = 1.0 - dones.to(rewards.dtype)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values * not_done[t] - values[t]
        next_adv = delta + gamma * lam * not_done[t] * next_adv
        advantages[t] = next_adv
        next_values = values[t]
    return advantages, advantages + values


class RolloutStorage:
    """Holds one rollout of ``num_steps`` transitions for ``num_envs`` envs; optional captured states."""

    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        num_obs: int,
        num_actions: int,
        device: str,
        state_dim: int = 0,
    ):
        self.num_steps, self.num_envs = num_steps, num_envs

        def z(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.zeros(num_steps, num_envs, *shape, dtype=dtype, device=device)

        self.observations = z(num_obs)
        self.actions = z(num_actions)
        self.rewards = z()
        self.dones = z(dtype=torch.bool)
        self.time_outs = z(dtype=torch.bool)
        self.values = z()
        self.log_probs = z()
        self.mu = z(num_actions)
        self.sigma = z(num_actions)
        self.advantages = z()
        self.returns = z()
        self.states = z(state_dim) if state_dim > 0 else None
        self.step = 0

    def add(self, obs, actions, rewards, dones, time_outs, values, log_probs, mu, sigma, states=None) -> None:
        if self.step >= self.num_steps:
            raise RuntimeError("rollout storage overflow: call clear() after each update")
        t = self.step
        self.observations[t].copy_(obs)
        self.actions[t].copy_(actions)
        self.rewards[t].copy_(rewards)
        self.dones[t].copy_(dones)
        self.time_outs[t].copy_(time_outs)
        self.values[t].copy_(values)
        self.log_probs[t].copy_(log_probs)
        self.mu[t].copy_(mu)
        self.sigma[t].copy_(sigma)
        if self.states is not None and states is not None:
            self.states[t].copy_(states)
        self.step += 1

    def clear(self) -> None:
        self.step = 0

    def compute_returns(self, last_values: torch.Tensor, gamma: float, lam: float) -> None:
        """GAE over the rollout; advantages are then normalised over the whole rollout (rsl_rl). Written into the
        storage's own tensors (fixed addresses: ``learn.captured_rollout`` records this into a CUDA graph)."""
        adv, returns = gae(self.rewards, self.values, self.dones, last_values, gamma, lam)
        self.returns.copy_(returns)
        a = adv.double()
        # the count as a fill, not a host-to-device copy: the copy would sync, and a rollout graph records this
        n, s, ss = all_sum(torch.stack([a.new_full((), float(a.numel())), a.sum(), (a * a).sum()])).unbind()
        mean = s / n
        std = ((ss - n * mean * mean) / (n - 1)).clamp_min(0.0).sqrt()  # over all ranks' rollouts
        self.advantages.copy_((a - mean) / (std + 1e-8))

    def minibatches(
        self, num_minibatches: int, num_epochs: int, generator: torch.Generator
    ) -> Iterator[dict]:
        """Shuffled minibatches over all T*N samples, ``num_epochs`` passes."""
        total = self.num_steps * self.num_envs
        size = total // num_minibatches
        flat = {
            "obs": self.observations.flatten(0, 1),
            "actions": self.actions.flatten(0, 1),
            "values": self.values.flatten(0, 1),
            "returns": self.returns.flatten(0, 1),
            "log_probs": self.log_probs.flatten(0, 1),
            "advantages": self.advantages.flatten(0, 1),
            "mu": self.mu.flatten(0, 1),
            "sigma": self.sigma.flatten(0, 1),
        }
        # every epoch's permutation up front, one host-to-device copy: a copy from pageable host memory waits for
        # the device, so one per epoch would stall the update five times (same draws, same order)
        perms = torch.stack([torch.randperm(total, generator=generator) for _ in range(num_epochs)])
        perms = perms.to(self.observations.device)
        for perm in perms:
            for i in range(num_minibatches):
                idx = perm[i * size : (i + 1) * size]
                yield {k: v[idx] for k, v in flat.items()}
