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
    out: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages A_t = sum_l (gamma lam)^l delta_{t+l}, delta_t = r_t + gamma V(s_{t+1}) (1 - d_t) - V(s_t).

    rewards, values, dones: (T, N); last_values: (N,) = V of the observation after the last step.
    Time-outs are handled before this call by folding gamma * V(s_t) into r_t (rsl_rl's bootstrap), so here a
    done always cuts the return. Returns (advantages, returns = advantages + values), both (T, N); the advantages
    are written into ``out`` when given. The deltas of all steps come first, in one pass; the recursion
    A_t = delta_t + gamma lam (1 - d_t) A_{t+1} is then one fused multiply-add per step, written in place: on a GPU
    a rollout's device work is its kernel count (250 drone steps), and this is 1 kernel a step instead of 6."""
    T = rewards.shape[0]
    not_done = 1.0 - dones.to(rewards.dtype)
    next_values = torch.cat([values[1:], last_values[None]])
    delta = rewards + gamma * next_values * not_done - values
    decay = (gamma * lam) * not_done
    advantages = torch.empty_like(rewards) if out is None else out
    advantages[T - 1].copy_(delta[T - 1])
    for t in range(T - 2, -1, -1):
        torch.addcmul(delta[t], decay[t], advantages[t + 1], out=advantages[t])
    return advantages, advantages + values


class RolloutStorage:
    """Holds one rollout of ``num_steps`` transitions for ``num_envs`` envs; optional captured states.

    The fields are views of three packed tensors: what a step adds (observations, actions, rewards, values,
    log-probs, mu, sigma, states: float, [T, N, F]), the step's flags (dones, time-outs: bool, [T, N, 2]), and the
    returns' results (advantages, returns: [T, N, 2]). A step is then written by two kernels and a minibatch
    gathered by two, instead of one per field: on a GPU the drone's small rollout costs what its kernels count."""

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
        widths = {
            "observations": num_obs,
            "actions": num_actions,
            "rewards": 0,
            "values": 0,
            "log_probs": 0,
            "mu": num_actions,
            "sigma": num_actions,
        }
        if state_dim > 0:
            widths["states"] = state_dim
        self._steps = torch.zeros(num_steps, num_envs, sum(max(w, 1) for w in widths.values()), device=device)
        self._flags = torch.zeros(num_steps, num_envs, 2, dtype=torch.bool, device=device)
        self._targets = torch.zeros(num_steps, num_envs, 2, device=device)
        self._columns: dict[str, slice | int] = {}
        """Each field's columns in ``_steps``: a slice for a vector field, an index for a scalar one."""
        self.states: torch.Tensor | None = None
        at = 0
        for name, width in widths.items():
            self._columns[name] = slice(at, at + width) if width else at
            setattr(self, name, self._steps[..., self._columns[name]])
            at += max(width, 1)
        self.dones, self.time_outs = self._flags.unbind(-1)
        self.advantages, self.returns = self._targets.unbind(-1)
        self.step = 0

    def add(self, obs, actions, rewards, dones, time_outs, values, log_probs, mu, sigma, states=None) -> None:
        """One step of every env. Per-env scalars are shaped like the envs (N,) and vectors (N, width); a pack of
        runs may give them as (R, N / R) and (R, N / R, width) instead (``learn.stacked``)."""
        if self.step >= self.num_steps:
            raise RuntimeError("rollout storage overflow: call clear() after each update")
        if (states is None) != (self.states is None):
            raise ValueError("the storage holds states exactly when it was made with a state_dim")
        t, lead = self.step, dones.shape
        parts = [obs, actions, rewards[..., None], values[..., None], log_probs[..., None], mu, sigma]
        if states is not None:
            parts.append(states)
        torch.cat([p.view(*lead, -1) for p in parts], dim=-1, out=self._steps[t].view(*lead, -1))
        torch.stack([dones, time_outs], dim=-1, out=self._flags[t].view(*lead, 2))
        self.step += 1

    def clear(self) -> None:
        self.step = 0

    def compute_returns(self, last_values: torch.Tensor, gamma: float, lam: float, groups: int = 1) -> None:
        """GAE over the rollout; advantages are then normalised over the whole rollout (rsl_rl), or, for a pack of
        ``groups`` runs whose envs lie in blocks of N / groups, over each run's block. Written into the storage's own
        tensors (fixed addresses: ``learn.captured_rollout`` records this into a CUDA graph)."""
        adv, returns = gae(
            self.rewards, self.values, self.dones, last_values.reshape(-1), gamma, lam, out=self.advantages
        )
        self.returns.copy_(returns)
        # each run's advantages as one contiguous row, summed along it: the same sums for a run alone or in a pack
        a = adv.double().view(self.num_steps, groups, -1).transpose(0, 1).reshape(groups, -1)
        # the count as a fill, not a host-to-device copy: the copy would sync, and a rollout graph records this
        count = a.new_full((groups,), float(a.shape[1]))
        n, s, ss = all_sum(torch.stack([count, a.sum(-1), (a * a).sum(-1)])).unbind()
        mean = s / n
        std = ((ss - n * mean * mean) / (n - 1)).clamp_min(0.0).sqrt()  # over all ranks' rollouts
        normalized = (a - mean[:, None]) / (std[:, None] + 1e-8)
        self.advantages.view(self.num_steps, groups, -1).copy_(
            normalized.view(groups, self.num_steps, -1).transpose(0, 1)
        )

    def take(self, source: RolloutStorage, envs: slice) -> None:
        """This storage's envs as ``source``'s block ``envs`` of a whole rollout (a pack's storage, whose columns
        begin with this one's: the same fields, and states only where both hold them)."""
        width = self._steps.shape[-1]
        if (
            any(source._columns.get(k) != v for k, v in self._columns.items())
            or source.num_steps != self.num_steps
        ):
            raise ValueError("take: the source storage holds other fields or another rollout length")
        if len(range(source.num_envs)[envs]) != self.num_envs:
            raise ValueError(
                f"take: block {envs} of {source.num_envs} envs is not this storage's {self.num_envs}"
            )
        self._steps.copy_(source._steps[:, envs, :width])
        self._flags.copy_(source._flags[:, envs])
        self._targets.copy_(source._targets[:, envs])
        self.step = source.step

    def minibatches(
        self, num_minibatches: int, num_epochs: int, generator: torch.Generator
    ) -> Iterator[dict]:
        """Shuffled minibatches over all T*N samples, ``num_epochs`` passes; a minibatch's fields are views of two
        gathers (the steps' packed fields and the returns' results)."""
        total = self.num_steps * self.num_envs
        size = total // num_minibatches
        steps, targets = self._steps.flatten(0, 1), self._targets.flatten(0, 1)
        # every epoch's permutation up front, one host-to-device copy: a copy from pageable host memory waits for
        # the device, so one per epoch would stall the update five times (same draws, same order)
        perms = torch.stack([torch.randperm(total, generator=generator) for _ in range(num_epochs)])
        perms = perms.to(self._steps.device)
        cols = self._columns
        for perm in perms:
            for i in range(num_minibatches):
                idx = perm[i * size : (i + 1) * size]
                rows, done = steps[idx], targets[idx]
                yield {
                    "obs": rows[:, cols["observations"]],
                    "actions": rows[:, cols["actions"]],
                    "values": rows[:, cols["values"]],
                    "returns": done[:, 1],
                    "log_probs": rows[:, cols["log_probs"]],
                    "advantages": done[:, 0],
                    "mu": rows[:, cols["mu"]],
                    "sigma": rows[:, cols["sigma"]],
                }
