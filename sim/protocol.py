"""The contract between a task and the learner (and the initial-state buffer).

Like rsl_rl's ``VecEnv``: ``step`` returns observations, rewards (num_envs,), dones (num_envs,) and extras with
``time_outs`` (episodes cut by the time limit, to be bootstrapped). Envs reset themselves when an episode ends and
``step`` returns the first observation of the new episode. On top of that, every task implements a capture/restore
pair over a flat per-env state vector so that a buffer can snapshot visited states and restart envs from them
without knowing anything about the task.
"""

from __future__ import annotations

import functools
from typing import Protocol, runtime_checkable

import torch


def supports(obj: object, capability: type) -> bool:
    """Whether ``obj`` has every member of ``capability`` (one of the optional protocols below), looked up as
    attribute access looks them up -- ``__getattr__`` included, so an env block (``sim.env_slice.EnvSlice``) has
    what its batched env has.

    Not ``isinstance``: since Python 3.12 a runtime-checkable protocol looks attributes up statically and misses
    ``__getattr__``, so on 3.12 every run of a pack lost what its block forwards -- the per-term reward log, the
    env's figures and, worst, the reward terms of the ISB's filter, which then summed the clipped reward and let
    every state into V. These protocols are therefore not runtime-checkable: ``isinstance`` on one raises."""
    members = _members(capability)
    return bool(members) and all(hasattr(obj, name) for name in members)


@functools.cache
def _members(capability: type) -> frozenset[str]:
    """The attributes and public methods a capability declares (once per capability: the rollout asks per step)."""
    own = vars(capability)
    return frozenset(
        {*own.get("__annotations__", {}), *(n for n, v in own.items() if callable(v) and n[0] != "_")}
    )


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
        raise ValueError(
            f"device {device!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist"
        )
    return f"cuda:{int(index)}"


@runtime_checkable
class VecEnv(Protocol):
    """What every env offers the learner and the ISB: batched reset and step, and the state capture / restore
    the ISB restarts from."""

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
        reset, a task may draw the episode's goal anew -- the quadruped's velocity command; the physical state is
        restored exactly) -- how the initial-state buffer restarts envs."""
        ...


# --- optional capabilities -------------------------------------------------------------------------------------
# What a task may offer beyond ``VecEnv``; the runner, the evaluation, the ISB and the recordings ask for a
# capability with ``supports(env, <capability>)`` and fall back to the behaviour each docstring names.


class EpisodeMetrics(Protocol):
    """Per-episode outcomes of the task (without it: no success rate is logged)."""

    def episode_metrics(self, outcome: torch.Tensor, steps: torch.Tensor) -> dict[str, torch.Tensor]:
        """From extras["episode"]'s ``outcome`` / ``steps`` (M,) of ended episodes: ``success`` (M,) bool, and
        optionally ``nonfinite`` (M,) bool (reset because the state blew up) and ``lap_time`` (M,) [s]."""
        ...


def step_outcomes(env, extras: dict) -> dict[str, torch.Tensor] | None:
    """``EpisodeMetrics.episode_metrics`` of a step's ``extras["episode"]`` for every env (meaningful where the
    env's episode ended at the step), or None where the env or the step reports no outcomes."""
    ep = extras.get("episode", {})
    if "outcome" not in ep or not supports(env, EpisodeMetrics):
        return None
    return env.episode_metrics(ep["outcome"], ep["steps"])


class RewardTerms(Protocol):
    """The reward split into named terms (without it: no per-term episode log, and the ISB's reward filter uses
    the env's returned reward)."""

    reward_term_names: tuple[str, ...]
    reward_terms: torch.Tensor
    """(num_envs, len(reward_term_names)) the scaled terms of the last step, before any clipping."""


class StatePositions(Protocol):
    """Where captured states lie in the world (without it: the first three state entries are taken)."""

    def positions(self, states: torch.Tensor) -> torch.Tensor:
        """(M, state_dim) captured states -> (M, 3) world positions [m]."""
        ...


class NominalOrigins(Protocol):
    """Where each env's nominal start lies (without it: the ISB logs no reach of V's states and its picks)."""

    def nominal_origins(self) -> torch.Tensor:
        """(num_envs, 3) world position [m] of each env's nominal start."""
        ...


class StateGroups(Protocol):
    """Named groups of captured states, e.g. the terrain type under a robot (without it: the ISB logs no shares
    of its picks per group)."""

    state_group_names: tuple[str, ...]

    def state_groups(self, states: torch.Tensor) -> torch.Tensor:
        """(M, state_dim) captured states -> (M,) int64 index into ``state_group_names``."""
        ...


class Bodies(Protocol):
    """Rigid bodies to animate in recordings, and per-step markers beside them (without it: a recording shows the
    base trajectories only; ``viz.bodies``)."""

    def body_geometry(self) -> dict:
        """One env's bodies: ``names`` (B,) and ``shapes``, kind -> {"body" (S,) index into names, "size" (S, 3),
        "position" (S, 3) [m] and "quaternion" (S, 4) xyzw in the body's frame}; kinds: box (half extents),
        sphere (radius, 0, 0), cylinder (radius, half length along the local z axis, 0)."""
        ...

    def body_poses(self) -> torch.Tensor:
        """(num_envs, B, 7) each body's world pose now: position [m], then the quaternion xyzw."""
        ...

    def state_body_poses(self, states: torch.Tensor) -> torch.Tensor:
        """(M, B, 7) the body poses of captured states (M, state_dim), as ``body_poses`` would give them there."""
        ...

    def body_markers(self) -> dict:
        """Markers of this step: ``arrows``: name -> (origins, vectors), each (num_envs, A, 3) [m]; ``points``:
        name -> (positions (num_envs, P, 3) [m], active (num_envs, P) bool)."""
        ...


class Scene(Protocol):
    """Static geometry for recordings (without it: a recording shows no scene)."""

    def scene(self) -> dict:
        """{"boxes": {centers, half_sizes, quaternions, labels}} and/or {"mesh": (vertices, faces, colours)}."""
        ...


class EvalGroups(Protocol):
    """Subsets of the evaluation envs reported separately (without it: only the overall return)."""

    def eval_groups(self) -> dict[str, torch.Tensor]:
        """name -> (num_envs,) bool mask; the evaluation logs eval/return_<name> per group."""
        ...


class LogMetrics(Protocol):
    """Task figures logged once per training iteration (without it: none), of all envs or of the block ``envs``
    (a pack's run: each block's counters reported apart)."""

    def log_metrics(self, envs: slice = slice(None)) -> dict[str, float]: ...


class Stateful(Protocol):
    """Everything that determines the env's future, for exact resume (without it: a resumed run restarts the
    envs from ``reset``)."""

    def state_dict(self) -> dict[str, torch.Tensor]: ...

    def load_state_dict(self, d: dict[str, torch.Tensor]) -> None: ...


class GraphSafeStep(Protocol):
    """``step`` does no host work -- no reads of the device, no Python-side state that later steps depend on, every
    output written into the same buffers -- so a CUDA graph may record many steps and replay them
    (``learn.captured_rollout``; without it, or when it is False: the rollout runs eagerly)."""

    graph_safe_step: bool
