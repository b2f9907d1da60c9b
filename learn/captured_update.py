"""PPO's update without host syncs, its minibatch step replayed as one CUDA graph (grid issue: the update is
launch-bound, ~220 ms of launches around ~30 ms of kernels at 1024 quadruped envs on an H100).

The eager update (``PPO.update``) reads the device once per minibatch: the KL that sets the learning rate and the
loss's finiteness. Here both stay on the device:
- the adaptive learning rate is a device scalar that Adam reads (``capturable=True`` on CUDA), updated by the same
  rule as ``learn.ppo.adapt_learning_rate``;
- a minibatch whose loss is not finite is stepped and then undone: every parameter and Adam state tensor goes back
  to its value before the step, and so do all later minibatches' steps; the update then raises
  ``FloatingPointError`` with the policy and optimiser as they were before the bad minibatch, as the eager update
  leaves them.
The statistics, the learning rate and the finiteness flag are read once, after the last minibatch.

Capturing needs a few warm-up steps (cuBLAS handles, autograd's buffers); they run on copies' worth of state: the
parameters and Adam's state are saved before and restored after, so the warm-up leaves no trace. On the CPU the
same step runs eagerly (``capture=False``): the tests compare it with the eager update there.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from learn.graph_capture import StepGuard, adam_state_tensors, record_step
from learn.ppo import LOSS_NAMES, UpdateSteps, run_steps

if TYPE_CHECKING:
    from learn.hooks import GradStepHooks
    from learn.ppo import PPO, PPOConfig
    from learn.storage import RolloutStorage


def adapted_learning_rate(lr: torch.Tensor, kl: torch.Tensor, cfg: PPOConfig) -> torch.Tensor:
    """``learn.ppo.adapt_learning_rate`` on device scalars (no host sync)."""
    shrink = (lr / 1.5).clamp_min(cfg.lr_min)
    grow = (lr * 1.5).clamp_max(cfg.lr_max)
    small = (kl > 0.0) & (kl < 0.5 * cfg.desired_kl)
    return torch.where(kl > 2.0 * cfg.desired_kl, shrink, torch.where(small, grow, lr))


class CapturedUpdate:
    """The update of ``ppo`` (its policy, Adam and config) as static-shape device steps; ``capture`` on CUDA."""

    def __init__(self, ppo: PPO, capture: bool):
        self.ppo = ppo
        opt = ppo.optimizer
        self.params = [p for group in opt.param_groups for p in group["params"]]
        self.device = self.params[0].device
        if capture and self.device.type != "cuda":
            raise ValueError(f"a CUDA graph needs the policy on CUDA, it is on {self.device}")
        self.capture = capture
        self.lr = torch.tensor(float(ppo.learning_rate), device=self.device)
        for group in opt.param_groups:
            group["lr"] = self.lr
        self.state = adam_state_tensors(opt, self.device, capture)
        self.guarded = self.params + self.state
        self.guard = StepGuard(self.guarded)
        self.bad = torch.zeros((), dtype=torch.bool, device=self.device)
        self.sums = torch.zeros(len(LOSS_NAMES), dtype=torch.float64, device=self.device)
        self.batch: dict[str, torch.Tensor] | None = None
        self.graph: torch.cuda.CUDAGraph | None = None

    def update(self, storage: RolloutStorage, hooks: GradStepHooks | None = None) -> dict[str, float]:
        """``PPO.update`` (same minibatches, same draws of the PPO's generator) with one host sync at the end.

        ``hooks`` run eagerly around every step, as in the eager update (the CL-Buffer trains its projection
        there): they see the parameters before and after the step; ``ppo.learning_rate`` moves only at the end."""
        return run_steps(self.update_steps(storage, hooks))

    def update_steps(self, storage: RolloutStorage, hooks: GradStepHooks | None = None) -> UpdateSteps:
        """``update``, yielding after every step (``PPO.update_steps``)."""
        ppo, cfg = self.ppo, self.ppo.cfg
        self.bad.zero_()
        self.sums.zero_()
        self.lr.fill_(ppo.learning_rate)
        n = 0
        for batch in storage.minibatches(cfg.num_minibatches, cfg.num_epochs, ppo.generator):
            self._load(batch)
            if self.capture and self.graph is None:
                self._capture()
            if hooks is not None:
                hooks.before_grad_step(ppo)
            if self.graph is not None:
                self.graph.replay()
            else:
                self._step()
            if hooks is not None:
                hooks.after_grad_step(ppo)
            n += 1
            yield
        bad, lr, *totals = torch.cat([self.bad.double()[None], self.lr.double()[None], self.sums]).tolist()
        ppo.learning_rate = lr  # after a bad minibatch: adapted up to the last good one, as the eager update
        if bad:
            raise FloatingPointError("non-finite PPO loss; refusing to step the optimiser")
        return ppo.loss_means(totals, n)

    def _load(self, batch: dict[str, torch.Tensor]) -> None:
        if self.batch is None:
            self.batch = {k: torch.empty_like(v) for k, v in batch.items()}
        for k, v in batch.items():
            if v.shape != self.batch[k].shape:
                raise ValueError(
                    f"minibatch {k} changed shape {tuple(self.batch[k].shape)} -> {tuple(v.shape)}"
                )
            self.batch[k].copy_(v)

    def _step(self) -> None:
        """One minibatch: the loss, the learning rate from its KL, the clipped Adam step, undone if not finite."""
        ppo = self.ppo
        loss, stats = ppo.minibatch_losses(self.batch)
        ok = torch.isfinite(loss) & ~self.bad
        self.bad |= ~ok
        if ppo.cfg.schedule == "adaptive":
            self.lr.copy_(torch.where(ok, adapted_learning_rate(self.lr, stats[3], ppo.cfg), self.lr))
        ppo.optimizer.zero_grad()
        loss.backward()
        ppo.clip_gradients()
        with torch.no_grad():
            self.guard.save()
        ppo.optimizer.step()
        with torch.no_grad():
            self.guard.keep_if(ok)
        self.sums += torch.where(ok, stats, torch.zeros_like(stats))

    def _capture(self) -> None:
        """Record ``_step`` as the graph (``learn.graph_capture.record_step``: warm-up undone, on the stream it
        replays on)."""
        tracked = [*self.guarded, self.lr, self.bad, self.sums]
        self.graph = record_step(self._step, tracked, self.device, self.ppo.optimizer)
