"""Networks of PPO: a Gaussian actor, a critic and a running observation normaliser (rsl_rl's modules)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.distributions import Normal

from learn.distributed import all_sum

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}
LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "elu") -> nn.Sequential:
    """Fully connected network in_dim -> hidden... -> out_dim with ``activation`` between layers."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose from {sorted(ACTIVATIONS)}")
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden]
    for a, b in itertools.pairwise(dims):
        layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class EmpiricalNormalization(nn.Module):
    """Running mean / variance of observations (Chan's parallel update); normalises (x - mean) / (std + eps)."""

    def __init__(self, dim: int, eps: float = 1e-2, until: int | None = None):
        super().__init__()
        self.eps = eps
        self.until = until
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / (self.var.sqrt() + self.eps)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if self.until is not None and self.count >= self.until:
            return
        # batch statistics over all ranks (identical normalisers everywhere under torchrun)
        x64 = x.double()
        stats = all_sum(torch.cat([x64.new_tensor([x.shape[0]]), x64.sum(0), (x64 * x64).sum(0)]))
        d = x.shape[1]
        n = int(stats[0].item())
        batch_mean = (stats[1 : 1 + d] / n).to(x.dtype)
        batch_var = (stats[1 + d :] / n - (stats[1 : 1 + d] / n) ** 2).clamp_min(0.0).to(x.dtype)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * (n / total)
        self.var.copy_((self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total)
        self.count += n


class ActorCritic(nn.Module):
    """Gaussian policy N(mu(o), diag(sigma^2)) with a state-independent learned std, and a value network.

    Both nets see the normalised observation when ``normalize_obs`` is on (the normaliser belongs to the policy,
    so an exported actor carries it)."""

    def __init__(
        self,
        num_obs: int,
        num_actions: int,
        actor_hidden: Sequence[int] = (256, 256),
        critic_hidden: Sequence[int] = (256, 256),
        activation: str = "elu",
        init_std: float = 1.0,
        normalize_obs: bool = True,
    ):
        super().__init__()
        self.actor = mlp(num_obs, actor_hidden, num_actions, activation)
        self.critic = mlp(num_obs, critic_hidden, 1, activation)
        self.log_std = nn.Parameter(torch.full((num_actions,), float(torch.tensor(init_std).log())))
        self.obs_normalizer = EmpiricalNormalization(num_obs) if normalize_obs else nn.Identity()

    def actor_parameters(self) -> list[nn.Parameter]:
        """The policy's parameters (mean network and std)."""
        return [*self.actor.parameters(), self.log_std]

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return self.obs_normalizer(obs)

    def distribution(self, obs: torch.Tensor) -> Normal:
        """N(actor(obs), exp(log_std)) without torch's argument checks (as rsl_rl): each check reads the device,
        three host syncs per rollout step on a GPU. Non-finite losses are stopped in ``PPO.update``."""
        return self._distribution(self.normalize(obs))

    def _distribution(self, x: torch.Tensor) -> Normal:
        """``distribution`` of an already normalised observation."""
        mu = self.actor(x)
        return Normal(mu, self.log_std.exp().expand_as(mu), validate_args=False)

    def act_inference(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic (mean) action."""
        return self.actor(self.normalize(obs))

    def evaluate(self, obs: torch.Tensor) -> torch.Tensor:
        """V(o), shape (batch,)."""
        return self.critic(self.normalize(obs)).squeeze(-1)

    def update_normalizer(self, obs: torch.Tensor) -> None:
        if isinstance(self.obs_normalizer, EmpiricalNormalization):
            self.obs_normalizer.update(obs)


def load_weights(module: nn.Module, state: dict, source: str) -> None:
    """``module.load_state_dict(state)``, a mismatch (a checkpoint of another task or network) as a one-line
    ValueError naming ``source`` and the first differing tensor instead of torch's many-line RuntimeError."""
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        detail = next(
            (line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e).splitlines()[0]
        )
        raise ValueError(
            f"{source} does not fit this run's network (another task or network?): {detail}"
        ) from None
