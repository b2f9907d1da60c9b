"""The rollout's policy for R runs at once: R actor-critics of one architecture as stacked weights.

Each linear layer of the R runs is one batched matrix product (``torch.baddbmm`` over weights [R, out, in]), so a
rollout step of R runs launches the policy's ~24 kernels once instead of R times: on a GPU a step of small
envs costs what its launches count, and a pack of runs (``learn.pack``) would otherwise pay R times the launches of
one. A run alone is the case R = 1, with views of its own parameters (nothing copied), so a run gives the same
numbers alone and in a pack (on the CPU, bit for bit: a batch's slice of ``baddbmm`` does not depend on how many
batches there are -- for the counts of envs per run the tests and the defaults use; a review found MKL rounding
some small counts, e.g. 3, 5-7 and 9-11 rows per run, differently for R > 1 than for R = 1). The rollout and
evaluation go through here; the update trains each run's own ``ActorCritic``.

Shapes: observations [R * n, O] in run order (run r owns rows r * n .. (r + 1) * n - 1), actions [R * n, A].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from learn.modules import LOG_SQRT_2PI, ActorCritic, EmpiricalNormalization


class StackedPolicy:
    """R ``ActorCritic`` s of one architecture, evaluated together on the observations of ``n`` envs per run.

    ``refresh`` copies the runs' current parameters in (after their updates; nothing to do for R = 1, whose
    stacked tensors are views of the parameters)."""

    def __init__(self, policies: Sequence[ActorCritic], n: int):
        if not policies:
            raise ValueError("a stacked policy needs at least one policy")
        shapes = [[(k, tuple(v.shape)) for k, v in p.state_dict().items()] for p in policies]
        kinds = [[type(m) for m in (*p.actor, *p.critic, p.obs_normalizer)] for p in policies]
        if any(s != shapes[0] for s in shapes) or any(k != kinds[0] for k in kinds):
            raise ValueError("the policies of a stack must share their architecture")
        self.num_runs = len(policies)
        first = policies[0]
        self.normalized = isinstance(first.obs_normalizer, EmpiricalNormalization)
        self.eps = first.obs_normalizer.eps if self.normalized else 0.0
        self.num_actions = first.log_std.numel()
        # (stacked tensor, the runs' tensors it holds): refreshed by one torch.stack each
        self._sources: list[tuple[torch.Tensor, list[torch.Tensor]]] = []
        self.actor = self._stack_mlp([p.actor for p in policies])
        self.critic = self._stack_mlp([p.critic for p in policies])
        self.log_std = self._stack([p.log_std for p in policies])
        if self.normalized:
            self.mean = self._stack([p.obs_normalizer.mean for p in policies])
            self.var = self._stack([p.obs_normalizer.var for p in policies])
        # the action noise [R, n, A], allocated once: fixed addresses for a rollout graph
        self._noise = torch.empty(self.num_runs, n, self.num_actions, device=first.log_std.device)
        self.refresh()

    def _stack(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """[R, ...] of the runs' tensors: a view for R = 1, else a tensor of its own that ``refresh`` fills."""
        if len(tensors) == 1:
            return tensors[0].detach()[None]
        out = torch.empty((len(tensors), *tensors[0].shape), dtype=tensors[0].dtype, device=tensors[0].device)
        self._sources.append((out, [t.detach() for t in tensors]))
        return out

    def _stack_mlp(self, nets: list[nn.Sequential]) -> list[tuple[torch.Tensor, torch.Tensor] | nn.Module]:
        """Per layer: (weights [R, out, in], biases [R, out]) or the activation module."""
        layers: list[tuple[torch.Tensor, torch.Tensor] | nn.Module] = []
        for parts in zip(*nets, strict=True):
            if isinstance(parts[0], nn.Linear):
                layers.append((self._stack([m.weight for m in parts]), self._stack([m.bias for m in parts])))
            else:
                layers.append(parts[0])
        return layers

    def own_tensors(self) -> list[torch.Tensor]:
        """The stacked tensors ``refresh`` fills (none for R = 1: those are views of the parameters)."""
        return [out for out, _ in self._sources]

    @torch.no_grad()
    def refresh(self) -> None:
        """Copy the runs' current parameters and normaliser statistics into the stacked tensors."""
        for out, tensors in self._sources:
            torch.stack(tensors, out=out)

    @staticmethod
    def _mlp(layers, x: torch.Tensor) -> torch.Tensor:
        """x [R, n, in] through the stacked layers. A one-wide layer (the value head) is computed as
        w [R, 1, in] @ x^T: the CPU's BLAS takes a matrix-vector path for x @ w^T when R = 1 and a batched
        product when R > 1, which round differently; this form rounds the same for any R (and as ``nn.Linear``)."""
        for layer in layers:
            if not isinstance(layer, tuple):
                x = layer(x)
                continue
            weight, bias = layer
            if weight.shape[1] == 1:
                x = torch.baddbmm(bias[:, :, None], weight, x.transpose(1, 2)).transpose(1, 2)
            else:
                x = torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))
        return x

    def _normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """[R * n, O] -> [R, n, O], normalised by each run's own statistics (as ``EmpiricalNormalization``)."""
        x = obs.view(self.num_runs, -1, obs.shape[-1])
        if not self.normalized:
            return x
        return (x - self.mean[:, None]) / (self.var.sqrt() + self.eps)[:, None]

    @torch.no_grad()
    def act_and_value(self, obs: torch.Tensor, generators: Sequence[torch.Generator]):
        """Sampled actions a = mu + sigma * eps, eps ~ N(0, 1) from run r's ``generators[r]``, for every run.

        Returns (actions [R * n, A], log-probs [R, n], mu [R, n, A], sigma [R, n, A] (an expanded view),
        values [R, n]). The log-probability is in closed form from the drawn noise: with (a - mu) / sigma = eps,
        log N(a; mu, sigma) = -|eps|^2 / 2 - sum(log sigma) - A log sqrt(2 pi) (4 kernels where
        ``Normal.log_prob`` takes 10; the same numbers to float rounding). No device reads: torch.normal's check
        that sigma >= 0 would read the device every step, which a CUDA graph cannot record."""
        runs, n, actions = self._noise.shape
        if len(generators) != runs or obs.shape[0] != runs * n:
            raise ValueError(
                f"need one generator per run ({runs}) and {runs} x {n} observations, got "
                f"{len(generators)} and {obs.shape[0]}"
            )
        x = self._normalize(obs)
        mu = self._mlp(self.actor, x)
        for noise, generator in zip(self._noise, generators, strict=True):
            torch.randn((n, actions), generator=generator, out=noise)
        eps = self._noise
        sigma = self.log_std.exp()[:, None, :].expand_as(mu)
        action = mu + sigma * eps
        log_norm = torch.rsub(self.log_std.sum(-1), -LOG_SQRT_2PI * actions)
        log_prob = torch.add(log_norm[:, None], torch.linalg.vecdot(eps, eps), alpha=-0.5)
        values = self._mlp(self.critic, x).squeeze(-1)
        return action.view(runs * n, actions), log_prob, mu, sigma, values

    @torch.no_grad()
    def act_inference(self, obs: torch.Tensor) -> torch.Tensor:
        """Every run's deterministic (mean) action, [R * m, A] for observations [R * m, O] of any m envs per run
        (evaluation: ``learn.evaluate``)."""
        return self._mlp(self.actor, self._normalize(obs)).reshape(obs.shape[0], -1)

    @torch.no_grad()
    def evaluate(self, obs: torch.Tensor) -> torch.Tensor:
        """V(o) of every run's observations, [R, n]."""
        return self._mlp(self.critic, self._normalize(obs)).squeeze(-1)
