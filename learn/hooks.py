"""The runner's extension points: what an initial-state buffer (or any other plug-in) may do during training.

``RunnerHooks`` is called by ``learn.runner.OnPolicyRunner`` around the rollout and the update, and (as a
``GradStepHooks``) by ``learn.ppo.PPO`` around every optimiser step. Every method is a no-op here; a plug-in
overrides what it needs.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import TYPE_CHECKING, Any, Protocol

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


class PackedSteps(Protocol):
    """The between-step work of several runs' hooks of one class done at once in a pack
    (``RunnerHooks.packed_steps``): ``begin`` before a rollout's first step, ``step`` after every env step of
    the pack's env (its dones for all blocks). The members keep it current with what it holds of theirs (the
    ISB: its states, after every selection and resume)."""

    def begin(self) -> None: ...

    def step(self, env: VecEnv, dones: torch.Tensor, extras: dict) -> None: ...


class RunnerHooks(GradStepHooks):
    """No-op hooks; a buffer overrides what it needs.

    ``needs_states``: the runner captures every env's state at every rollout step into ``storage.states``."""

    needs_states: bool = False

    def bind(self, runner: OnPolicyRunner) -> None:
        """Called once by the runner after it built the policy (hooks may keep a reference to it)."""

    def before_rollout(self) -> None:
        """At the start of every rollout, before its first step (host-side resets of per-rollout counters)."""

    def after_env_step(self, env: VecEnv, dones: torch.Tensor, extras: dict) -> None:
        """After each env.step (resets already applied to nominal), with the step's ``dones`` and ``extras``
        (``time_outs``, ``episode`` outcomes: ``sim.protocol.VecEnv.step``); may restore some envs from stored
        states.
        Draw from generators of your own, not torch's global RNG: in a pack (``learn.pack``) this runs for every
        run's block in one rollout, outside the runs' RNG states."""

    @classmethod
    def packed_steps(
        cls, members: list[tuple[int, RunnerHooks]], runs: int, n: int, writer
    ) -> PackedSteps | None:
        """The ``after_env_step`` of ``members`` ((block, hooks of this class) of a pack of ``runs`` runs of ``n``
        envs each) done at once, restores written into ``writer`` (the pack's shared restore); None (the
        default): every run's hooks step on their own block. The ISB packs its restarts (``buffer.restarts``)."""
        return None

    def steps_graph_safe(self) -> bool:
        """Whether ``after_env_step`` (and the state capture ``needs_states`` asks for) is device work only, writing
        fixed buffers, so that a CUDA graph may record the rollout (``learn.captured_rollout``). True only where
        there is no per-step work; a plug-in with device-only steps says so itself."""
        return type(self).after_env_step is RunnerHooks.after_env_step and not self.needs_states

    def graph_key(self) -> tuple:
        """What the per-step work depends on beyond fixed buffers; a recorded rollout is recorded again when it
        changes (the ISB: whether it restarts envs, and the tensor it draws from)."""
        return ()

    def graph_generators(self) -> list[torch.Generator]:
        """CUDA generators the per-step work draws from (a graph must know them to advance them per replay)."""
        return []

    def after_rollout(self, storage: RolloutStorage, episode_starts: torch.Tensor) -> None:
        """After returns/advantages are computed. ``episode_starts`` (T, N) bool marks steps that began an
        episode (the first step of the rollout counts as a start only where it truly began one)."""

    def after_rollout_steps(
        self, storage: RolloutStorage, episode_starts: torch.Tensor
    ) -> Generator[Any, Any, None]:
        """``after_rollout`` as a generator that yields requests and takes back their results, so that a pack
        answers its runs' requests together (``learn.pack``; a request has ``run()`` and a static
        ``run_many(requests)``, e.g. ``buffer.kmeans.KMeansRequest``); ``run_alone`` answers them one at a time.
        Here: ``after_rollout``, without requests."""
        self.after_rollout(storage, episode_starts)
        yield from ()

    def before_update(self, ppo: PPO, storage: RolloutStorage) -> None: ...

    def after_update(self, ppo: PPO) -> None: ...

    def metrics(self) -> dict[str, float]:
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def run_alone(steps: Generator) -> Any:
    """``steps`` (e.g. ``RunnerHooks.after_rollout_steps``) run to its end, each request it yields answered at
    once (``request.run()``); its return value."""
    result = None
    while True:
        try:
            request = steps.send(result)
        except StopIteration as done:
            return done.value
        result = request.run()


def answer_together(requests: list) -> list:
    """Each request's result, the requests of one type answered in one call (``type(request).run_many``)."""
    out: list = [None] * len(requests)
    by_type: dict[type, list[int]] = {}
    for i, request in enumerate(requests):
        by_type.setdefault(type(request), []).append(i)
    for cls, indices in by_type.items():
        for i, result in zip(indices, cls.run_many([requests[i] for i in indices]), strict=True):
            out[i] = result
    return out


class HookGroup:
    """The hooks of a pack's runs (``learn.pack``) as one, for what a rollout graph asks of them
    (``learn.captured_rollout``): graph-safe steps where every run's are, the runs' keys and generators."""

    def __init__(self, hooks: list[RunnerHooks]):
        self.members = list(hooks)
        self.needs_states = any(h.needs_states for h in self.members)

    def steps_graph_safe(self) -> bool:
        return all(h.steps_graph_safe() for h in self.members)

    def graph_key(self) -> tuple:
        return tuple(h.graph_key() for h in self.members)

    def graph_generators(self) -> list[torch.Generator]:
        return [g for h in self.members for g in h.graph_generators()]
