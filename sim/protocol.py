"""The contract between a task and the learner (and the initial-state buffer).

Like rsl_rl's ``VecEnv``: ``step`` returns observations, rewards (num_envs,), dones (num_envs,) and extras with
``time_outs`` (episodes cut by the time limit, to be bootstrapped). Envs reset themselves when an episode ends and
``step`` returns the first observation of the new episode. On top of that, every task implements a capture/restore
pair over a flat per-env state vector so that a buffer can snapshot visited states and restart envs from them
without knowing anything about the task.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda:0' when a CUDA device is present, else 'cpu'; 'cuda' -> 'cuda:0'; 'cpu' and 'cuda:N' of an
    existing device pass; anything else is a one-line error."""
    if device == "auto":
        return "cuda:0" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    index = device[5:] if device.startswith("cuda:") else ("0" if device == "cuda" else None)
    if index is None or not index.isdigit():
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but no CUDA device is available")
    if int(index) >= torch.cuda.device_count():
        raise ValueError(f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist")
    return f"cuda:{int(index)}"


@runtime_checkable
class VecEnv(Protocol):
    num_envs: int
    num_obs: int
    num_actions: int
    state_dim: int
    """Length of the flat float32 state vector of one env (see ``capture``)."""
    max_episode_length: int
    """Steps after which an episode times out."""
    device: str
    """Torch device string of all returned tensors."""

    def reset(self) -> torch.Tensor:
        """Reset every env to the nominal initial distribution; returns observations (num_envs, num_obs)."""
        ...

    def get_observations(self) -> torch.Tensor:
        """Current observations (num_envs, num_obs)."""
        ...

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        """Apply actions (num_envs, num_actions); returns (obs, rewards, dones, extras).

        extras["time_outs"] (num_envs,) bool marks dones caused by the time limit; extras["episode"] holds
        per-env outcome tensors of the episodes that ended at this step (task-specific keys).
        """
        ...

    def capture(self, env_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Snapshot the complete dynamic state of env_ids (all envs when None): (len(env_ids), state_dim) float32.

        Restoring a captured row reproduces the env's future exactly (given the same actions and RNG)."""
        ...

    def restore(self, states: torch.Tensor, mask: torch.Tensor, new_episode: bool = False) -> None:
        """Write states[i] (num_envs, state_dim) into env i wherever mask[i] (num_envs,) is true, and refresh
        those envs' observations. Envs with mask false are left bit-identical.

        ``new_episode``: the restored state begins a new episode (episode timer and per-episode progress are
        reset; the physical state is restored exactly) -- how the initial-state buffer restarts envs."""
        ...
