"""The ISB's work between env steps, for one run or for the runs of a pack at once (``learn.pack``).

After every env step, for the R runs whose envs lie in blocks of n of one env, laid out [R * n]: record which
episodes began at the nominal start (and the step's unclipped reward, where the env has reward terms), then
restart each ended episode of a run with an ISB from a random state of that ISB with probability p (the paper's
restart rule). A run alone is R = 1 (``InitialStateBuffer.after_env_step``); in a pack the runs' ISBs restart
together: per step two draws per run with a non-empty ISB (each from the run's own generator, so that a run
draws in a pack exactly what it draws alone) and ~9 ops for all runs, instead of ~11 ops per ISB run.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch

from sim.protocol import step_outcomes

ROWS = ("from_nominal", "unclipped", "succeeded")
"""The per-step rows of a member's rollout (``buffer.isb.RolloutRows``) that these restarts write, [R, T, n] each."""


def ended_with_success(env, dones: torch.Tensor, extras: dict) -> torch.Tensor:
    """(N,) bool: the episodes that ended at the step (``dones``) with the task's success
    (``sim.protocol.step_outcomes``); none where the step reports no outcomes."""
    m = step_outcomes(env, extras)
    return torch.zeros_like(dones) if m is None else dones & m["success"]


class RestoreWriter(Protocol):
    """Where a pack's restarts go (``sim.env_slice.SharedRestore``, applied once per step for all runs)."""

    def write(self, rows: slice, states: torch.Tensor, mask: torch.Tensor) -> None: ...


class Restarts:
    """The per-step restart work of ``members`` ((block index, ``InitialStateBuffer``) pairs) over ``runs``
    blocks of ``n`` envs. The members' ``episode_from_isb`` and rollout rows (``rows.from_nominal``,
    ``rows.unclipped``) become views of this object's [R * n] tensors; a block without a member (a Vanilla run
    of a pack) only takes up room. ``writer`` None: restores go to the env ``step`` gets (a run alone);
    else into the writer (a pack's shared restore)."""

    def __init__(
        self, members: Sequence[tuple[int, object]], runs: int, n: int, writer: RestoreWriter | None = None
    ):
        if (
            not members
            or len({k for k, _ in members}) != len(members)
            or not all(0 <= k < runs for k, _ in members)
        ):
            raise ValueError("restarts need distinct members, each in one of the blocks")
        self.members, self.runs, self.n, self.writer = list(members), runs, n, writer
        first = self.members[0][1]
        self.device = first.episode_from_isb.device
        steps = first.rows.from_nominal.shape[0]
        if any(isb.rows.from_nominal.shape[0] != steps for _, isb in self.members):
            raise ValueError("the members' rollouts must have one length")
        rows = {}
        for name in ROWS:
            present = {getattr(isb.rows, name) is not None for _, isb in self.members}
            if len(present) != 1:
                raise ValueError(f"the members' rollouts must all keep {name} rows, or none")
            rows[name] = (
                self._adopt([getattr(isb.rows, name) for _, isb in self.members]) if True in present else None
            )
        self.episode_from_isb = self._adopt([isb.episode_from_isb for _, isb in self.members])
        """[R, n] bool: the env's current episode began from the ISB."""
        self.from_nominal = rows["from_nominal"]
        """[R, T, n] bool: the step's episode began at the nominal start (run k's rows: ``[k]``, contiguous)."""
        self.unclipped = rows["unclipped"]
        """[R, T, n]: the sum of the env's reward terms before any clipping (tasks that have them)."""
        self.succeeded = rows["succeeded"]
        """[R, T, n] bool: the episode ended at the step with the task's success (tasks with ``EpisodeMetrics``)."""
        if runs > 1:  # the members read and checkpoint theirs through views of these
            for k, isb in self.members:
                isb.episode_from_isb = self.episode_from_isb[k]
                for name, t in rows.items():
                    if t is not None:
                        setattr(isb.rows, name, t[k])
        self.prob = torch.zeros(runs, n, device=self.device)
        """[R, n]: each env's run's restart probability p in force (``InitialStateBuffer.restart_prob``)."""
        self.draws = torch.zeros(runs, n, device=self.device)
        self.picks = torch.zeros(runs, n, dtype=torch.long, device=self.device)
        self.active = torch.zeros(runs, n, dtype=torch.bool, device=self.device)
        """[R, n]: the env's run restarts from an ISB (a member whose ISB holds states)."""
        self.offsets = torch.zeros(runs, n, dtype=torch.long, device=self.device)
        """[R, n]: where the env's run's ISB begins in ``states``."""
        self.states = torch.zeros(0, first.isb.shape[1], device=self.device)
        """The active members' ISBs one after another (copied in by ``sync``)."""
        self.sizes: list[int] | None = None
        """Per member, the ISB size it restarts from (0: none)."""
        self.t = 0
        """The next step's row (host-side, like ``rows.t``, which it keeps in step)."""
        self.sync()

    def _adopt(self, tensors: list[torch.Tensor]) -> torch.Tensor:
        """The members' tensors stacked by block, [R, ...] (zeros where a block has no member); for a run alone a
        view of its own tensor, not a copy."""
        if self.runs == 1:
            return tensors[0][None]
        out = torch.zeros(self.runs, *tensors[0].shape, dtype=tensors[0].dtype, device=tensors[0].device)
        for (k, _), t in zip(self.members, tensors, strict=True):
            out[k] = t
        return out

    def sync(self, changed: object | None = None) -> None:
        """Take in the members' current ISBs (after a selection, a resume): p in force, sizes, offsets, the states.
        With the sizes as before, only ``changed``'s states are copied when it is given (a member's own selection);
        otherwise every member's. A new total size allocates anew (the hooks' graph key moved with it: a rollout
        graph records again)."""
        self.refresh_prob()
        sizes = [isb.isb.shape[0] if isb.cfg.buffer != "none" else 0 for _, isb in self.members]
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        if sizes == self.sizes and changed is not None:
            i = next(i for i, (_, isb) in enumerate(self.members) if isb is changed)
            if sizes[i]:
                self.states[starts[i] : starts[i] + sizes[i]] = changed.isb
            return
        self.sizes = sizes
        self._every_block = len(self.members) == self.runs and all(sizes)  # no envs to mask out
        if sum(sizes) != self.states.shape[0]:
            self.states = torch.zeros(sum(sizes), self.states.shape[1], device=self.device)
        for (k, isb), size, start in zip(self.members, sizes, starts, strict=True):
            self.active[k] = size > 0
            self.offsets[k] = start if size else 0
            if size:
                self.states[start : start + size] = isb.isb
            else:  # not drawn while empty: its masked-out rows gather row 0, never past the end
                self.picks[k].zero_()

    def refresh_prob(self) -> None:
        """Every member's p in force (``InitialStateBuffer.restart_prob``) into ``prob``, in place: a recorded
        rollout reads it there."""
        for k, isb in self.members:
            self.prob[k].fill_(isb.restart_prob())

    def begin(self) -> None:
        """Before a rollout's first step."""
        self.t = 0
        for _, isb in self.members:
            isb.rows.t = 0

    def step(self, env, dones: torch.Tensor, extras: dict) -> None:
        """After env step t: the rows of step t, then the restarts of the envs that ended (``dones`` [R * n] and the
        step's ``extras``: the env's, all blocks')."""
        t, runs = self.t, self.runs
        if t >= self.from_nominal.shape[1]:
            self._grow(t + 1)
        dones = dones.view(runs, -1)
        torch.logical_not(self.episode_from_isb, out=self.from_nominal[:, t])
        if self.unclipped is not None:  # the step's terms, computed before the env reset any ended episode
            terms = torch.nan_to_num(env.reward_terms.sum(dim=1), nan=0.0, posinf=0.0, neginf=0.0)
            self.unclipped[:, t] = terms.view(runs, -1)
        if self.succeeded is not None:
            self.succeeded[:, t] = ended_with_success(env, dones.view(-1), extras).view(runs, -1)
        self.t = t + 1
        for _, isb in self.members:
            isb.rows.t = self.t
        if not any(self.sizes):
            self.episode_from_isb &= ~dones
            return
        for (k, isb), size in zip(self.members, self.sizes, strict=True):
            if size:
                gen, dev = isb.device_generator, self.device
                torch.rand(self.n, generator=gen, device=dev, out=self.draws[k])
                torch.randint(size, (self.n,), generator=gen, device=dev, out=self.picks[k])
        use = dones & (self.draws < self.prob)
        if not self._every_block:
            use &= self.active
        picks = self.picks if len(self.members) == 1 else self.picks + self.offsets  # one ISB: no offsets
        states = self.states[picks.view(-1)]
        if self.writer is None:
            env.restore(states, use.view(-1), new_episode=True)
        else:
            self.writer.write(slice(None), states, use.view(-1))
        torch.where(dones, use, self.episode_from_isb, out=self.episode_from_isb)

    def _grow(self, steps: int) -> None:
        """Room for ``steps`` rows: only for a run alone driven by hand past its runner's rollout length."""
        if self.runs != 1:
            raise ValueError(
                f"a pack's restarts hold {self.from_nominal.shape[1]} steps, the rollout's length"
            )
        (_, isb) = self.members[0]
        isb.rows.reserve(steps)
        for name in ROWS:
            t = getattr(isb.rows, name)
            setattr(self, name, None if t is None else t[None])
