"""Proximal Policy Optimisation as rsl_rl runs it for legged_gym (Schulman et al. 2017; Rudin et al. 2021)."""

from __future__ import annotations

import copy
from collections.abc import Generator
from dataclasses import dataclass
from typing import Literal, TypeVar

import torch
from torch import nn

from learn.distributed import active as distributed_active
from learn.distributed import all_mean, average_gradients
from learn.graph_capture import eager_adam
from learn.hooks import GradStepHooks
from learn.modules import ActorCritic
from learn.storage import RolloutStorage


@dataclass(kw_only=True)
class PPOConfig:
    """PPO hyper-parameters; defaults are rsl_rl's (legged_gym) unless noted."""

    num_steps_per_env: int = 24
    """Rollout length per env per iteration."""
    num_epochs: int = 5
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate (adapted from the KL when schedule='adaptive')."""
    schedule: Literal["adaptive", "fixed"] = "adaptive"
    desired_kl: float = 0.01
    """KL target of the adaptive schedule: lr /= 1.5 above 2x, lr *= 1.5 below 0.5x."""
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    gamma: float = 0.99
    """Discount factor."""
    lam: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """PPO ratio clip epsilon (also clips the value update)."""
    value_loss_coef: float = 1.0
    use_clipped_value_loss: bool = True
    entropy_coef: float = 0.01
    max_grad_norm: float = 1.0
    actor_hidden: tuple[int, ...] = (512, 256, 128)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    activation: Literal["elu", "relu", "tanh"] = "elu"
    init_std: float = 1.0
    """Initial action standard deviation."""
    normalize_obs: bool = True
    """Running mean/std observation normalisation."""
    cuda_graph: bool = True
    """On CUDA, replay the update's minibatch step as one CUDA graph without host syncs (the update is
    launch-bound: 4.6x faster at 1024 quadruped envs on an H200, docs/BENCHMARKS.md); not under torchrun (the
    gradients are averaged across ranks between backward and step); a failed capture falls back to eager."""

    def validate(self) -> None:
        """One-line errors for settings PPO cannot run with."""
        from sim.checks import integers, non_negative, positive, require

        p = "ppo."
        rates = ("learning_rate", "desired_kl", "lr_min", "lr_max", "clip", "max_grad_norm", "init_std")
        positive(self, *rates, prefix=p)
        non_negative(self, "value_loss_coef", "entropy_coef", prefix=p)
        require(p + "gamma", self.gamma, 0.0 < self.gamma <= 1.0, "in (0, 1]")
        require(p + "lam", self.lam, 0.0 <= self.lam <= 1.0, "in [0, 1]")
        require(p + "lr_max", self.lr_max, self.lr_min <= self.lr_max, f">= lr_min ({self.lr_min})")
        integers(self, "num_steps_per_env", "num_epochs", "num_minibatches", prefix=p)
        for name in ("actor_hidden", "critic_hidden"):
            v = getattr(self, name)
            require(p + name, v, len(v) >= 1 and all(isinstance(w, int) and w >= 1 for w in v), "widths >= 1")


LOSS_NAMES = ("value_loss", "surrogate_loss", "entropy", "kl")
"""The update's statistics, averaged over its minibatches."""

T = TypeVar("T")
UpdateSteps = Generator[None, None, dict[str, float]]
"""An update that yields after every optimiser step and returns its mean losses (``PPO.update_steps``)."""


def run_steps(steps: Generator[None, None, T]) -> T:
    """Run a generator of steps (``PPO.update_steps``, ``OnPolicyRunner.update_steps``) to its end; its result."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def adapt_learning_rate(lr: float, kl: float, cfg: PPOConfig) -> float:
    """rsl_rl's adaptive rule: shrink lr by 1.5 when KL > 2 desired, grow by 1.5 when KL < desired / 2."""
    if kl > 2.0 * cfg.desired_kl:
        return max(cfg.lr_min, lr / 1.5)
    if 0.0 < kl < 0.5 * cfg.desired_kl:
        return min(cfg.lr_max, lr * 1.5)
    return lr


def gaussian_kl(mu_old, sigma_old, mu_new, sigma_new) -> torch.Tensor:
    """KL(old || new) of diagonal Gaussians, summed over action dims: shape (batch,)."""
    return torch.sum(
        torch.log(sigma_new / sigma_old + 1e-5)
        + (sigma_old.square() + (mu_old - mu_new).square()) / (2.0 * sigma_new.square())
        - 0.5,
        dim=-1,
    )


def build_policy(num_obs: int, num_actions: int, cfg: PPOConfig) -> ActorCritic:
    """The actor-critic that ``cfg`` describes."""
    return ActorCritic(
        num_obs,
        num_actions,
        cfg.actor_hidden,
        cfg.critic_hidden,
        cfg.activation,
        cfg.init_std,
        cfg.normalize_obs,
    )


class PPO:
    """rsl_rl's PPO update (clipped surrogate, clipped value loss, entropy bonus, adaptive or fixed learning
    rate) on a policy."""

    def __init__(self, policy: ActorCritic, cfg: PPOConfig, generator: torch.Generator):
        self.policy = policy
        self.cfg = cfg
        self.learning_rate = cfg.learning_rate
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate)
        self.generator = generator
        self.captured = None  # learn.captured_update.CapturedUpdate, built at the first graphed update
        self.graph_failed: str | None = None
        """Why the update's capture failed (it then stays eager)."""

    def update(self, storage: RolloutStorage, hooks: GradStepHooks | None = None) -> dict[str, float]:
        """Minibatch epochs of the clipped surrogate + clipped value loss - entropy bonus; returns mean losses.

        One host sync per minibatch (the KL that sets the learning rate and the loss's finiteness, read
        together); the loss statistics are summed on the device and read once at the end. On CUDA with
        ``cfg.cuda_graph`` (one process) the steps replay as one CUDA graph without host syncs instead
        (``learn.captured_update``)."""
        return run_steps(self.update_steps(storage, hooks))

    def update_steps(self, storage: RolloutStorage, hooks: GradStepHooks | None = None) -> UpdateSteps:
        """``update`` as a generator that yields after every optimiser step and returns the mean losses: a pack
        (``learn.pack``) interleaves its runs' updates with it, one minibatch of each run in turn."""
        if self._use_graph():
            from learn.captured_update import CapturedUpdate
            from learn.graph_capture import CaptureFailed

            try:
                if self.captured is None:
                    self.captured = CapturedUpdate(self, capture=True)
                return (yield from self.captured.update_steps(storage, hooks))
            # raised before the first step: this update and the later ones run eagerly
            except CaptureFailed as e:
                self.graph_failed = str(e)
                self.eager_optimizer()
                print(
                    f"note: CUDA graph capture of the PPO update failed ({e}); the update runs eagerly",
                    flush=True,
                )
        cfg = self.cfg
        sums = None  # (4,) float64 on the device, in the order of LOSS_NAMES
        n = 0
        for batch in storage.minibatches(cfg.num_minibatches, cfg.num_epochs, self.generator):
            loss, stats = self.minibatch_losses(batch)
            kl_value, finite = torch.stack([stats[3], torch.isfinite(loss).to(stats.dtype)]).tolist()
            if not finite:
                raise FloatingPointError("non-finite PPO loss; refusing to step the optimiser")
            if cfg.schedule == "adaptive":
                self.learning_rate = adapt_learning_rate(self.learning_rate, kl_value, cfg)
                for group in self.optimizer.param_groups:
                    group["lr"] = self.learning_rate
            if hooks is not None:
                hooks.before_grad_step(self)
            self.optimizer.zero_grad()
            loss.backward()
            average_gradients(self.policy.parameters())
            self.clip_gradients()
            self.optimizer.step()
            if hooks is not None:
                hooks.after_grad_step(self)
            sums = stats if sums is None else sums + stats
            n += 1
            yield
        totals = sums.tolist() if sums is not None else [0.0] * len(LOSS_NAMES)
        return self.loss_means(totals, n)

    def minibatch_losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The minibatch's PPO loss and its statistics (LOSS_NAMES, float64 on the device)."""
        cfg = self.cfg
        dist = self.policy.distribution(batch["obs"])
        log_prob = dist.log_prob(batch["actions"]).sum(-1)
        values = self.policy.evaluate(batch["obs"])
        entropy = dist.entropy().sum(-1)
        with torch.no_grad():
            kl = all_mean(gaussian_kl(batch["mu"], batch["sigma"], dist.mean, dist.stddev).mean())

        ratio = torch.exp(log_prob - batch["log_probs"])
        adv = batch["advantages"]
        surrogate = -torch.min(ratio * adv, torch.clamp(ratio, 1.0 - cfg.clip, 1.0 + cfg.clip) * adv).mean()
        if cfg.use_clipped_value_loss:
            clipped = batch["values"] + (values - batch["values"]).clamp(-cfg.clip, cfg.clip)
            value_loss = torch.max(
                (values - batch["returns"]).square(), (clipped - batch["returns"]).square()
            )
            value_loss = value_loss.mean()
        else:
            value_loss = (values - batch["returns"]).square().mean()
        loss = surrogate + cfg.value_loss_coef * value_loss - cfg.entropy_coef * entropy.mean()
        stats = torch.stack([value_loss.detach(), surrogate.detach(), entropy.mean().detach(), kl]).double()
        return loss, stats

    def clip_gradients(self) -> None:
        """Actor and critic clipped separately (rsl-rl-lib 5): the value loss's large gradients must not shrink
        the policy's step."""
        nn.utils.clip_grad_norm_(self.policy.actor_parameters(), self.cfg.max_grad_norm)
        nn.utils.clip_grad_norm_(self.policy.critic.parameters(), self.cfg.max_grad_norm)

    def loss_means(self, totals: list[float], n: int) -> dict[str, float]:
        out = {name: total / max(n, 1) for name, total in zip(LOSS_NAMES, totals, strict=True)}
        out["learning_rate"] = self.learning_rate
        return out

    def _use_graph(self) -> bool:
        on_cuda = next(self.policy.parameters()).device.type == "cuda"
        return self.cfg.cuda_graph and on_cuda and not distributed_active() and self.graph_failed is None

    def eager_optimizer(self) -> None:
        """Adam back in its eager form (float lr, host step counts), its state kept; a captured update is
        dropped."""
        self.load_optimizer(copy.deepcopy(self.optimizer.state_dict()), self.learning_rate)

    def load_optimizer(self, state: dict, learning_rate: float) -> None:
        """Adam's state from a checkpoint, in the eager form (float lr, host step counts) whichever form saved
        it; a captured update is rebuilt around the new state tensors at its next use."""
        self.optimizer.load_state_dict(state)
        self.learning_rate = float(learning_rate)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate
        eager_adam(self.optimizer)
        self.captured = None
