"""The runner's extension points: what an initial-state buffer (or any other plug-in) may do during training.

``RunnerHooks`` is called by ``learn.runner.OnPolicyRunner`` around the rollout and the update, and (as a
``GradStepHooks``) by ``learn.ppo.PPO`` around every optimiser step. Every method is a no-op here; a plug-in
overrides what it needs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from learn.ppo import PPO
    from learn.runner import OnPolicyRunner
    from learn.storage import RolloutStorage
    from sim.protocol import VecEnv


class GradStepHooks:
    """Called around every optimiser step of the PPO update (the CL buffer measures the critic here)."""

    def before_grad_step(self, ppo: PPO) -> None: ...

    def after_grad_step(self, ppo: PPO) -> None: ...


class RunnerHooks(GradStepHooks):
    """No-op hooks; a buffer overrides what it needs.

    ``needs_states``: the runner captures every env's state at every rollout step into ``storage.states``."""

    needs_states: bool = False

    def bind(self, runner: OnPolicyRunner) -> None:
        """Called once by the runner after it built the policy (hooks may keep a reference to it)."""

    def after_env_step(self, env: VecEnv, dones: torch.Tensor) -> None:
        """After each env.step (resets already applied to nominal); may restore some envs from stored states."""

    def after_rollout(self, storage: RolloutStorage, episode_starts: torch.Tensor) -> None:
        """After returns/advantages are computed. ``episode_starts`` (T, N) bool marks steps that began an
        episode (the first step of the rollout counts as a start only where it truly began one)."""

    def before_update(self, ppo: PPO, storage: RolloutStorage) -> None: ...

    def after_update(self, ppo: PPO) -> None: ...

    def metrics(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
