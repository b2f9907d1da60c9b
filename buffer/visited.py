"""The visited-states buffer V: a fixed-capacity FIFO ring of states seen during rollouts, on the training device.

Per entry: the env's captured state, the policy observation, steps since its episode began, the episode's reward
accumulated before that step, whether the episode began at the nominal start, the env id, the global step at which
it was visited and -- once known -- the global step at which its episode ended and whether it ended in a failure
rather than a time-out (for the Terminal buffer).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(kw_only=True)
class VisitFilter:
    """Which visited states enter V (paper: quadruped >= 15 steps and reward >= 0; drone only nominal starts)."""

    min_steps_since_start: int = 0
    min_accumulated_reward: float | None = None
    only_nominal_starts: bool = False

    def passes(self, steps: torch.Tensor, acc: torch.Tensor, from_nominal: torch.Tensor) -> torch.Tensor:
        """Which states pass, from their steps since episode start, reward accumulated before them and whether
        their episode began at the nominal start (tensors of one shape; ``episode_progress`` gives the first two)."""
        keep = steps >= self.min_steps_since_start
        if self.min_accumulated_reward is not None:
            keep &= acc >= self.min_accumulated_reward
        if self.only_nominal_starts:
            keep &= from_nominal
        return keep


@dataclass
class RolloutVisits:
    """One rollout's visited states, laid out [time, env, ...]."""

    states: torch.Tensor  # (T, N, D)
    obs: torch.Tensor  # (T, N, O)
    rewards: torch.Tensor  # (T, N) reward of the step taken from each state, as the reward filter sums it
    dones: torch.Tensor  # (T, N) bool: the step taken from the state ended its episode
    starts: torch.Tensor  # (T, N) bool: the state is the first of its episode
    from_nominal: torch.Tensor  # (T, N) bool: its episode began at the nominal start
    time_outs: torch.Tensor | None = (
        None  # (T, N) bool: the done at this step was a time-out (None: no time-outs)
    )


def episode_progress(
    rewards: torch.Tensor, starts: torch.Tensor, steps_carry: torch.Tensor, reward_carry: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Steps since episode start and reward accumulated before each step, (T, N) each, vectorised over time.

    ``steps_carry`` / ``reward_carry`` (N,) describe episodes already running when the rollout began."""
    T, N = rewards.shape
    t = torch.arange(T, device=rewards.device)[:, None].expand(T, N)
    last_start = torch.where(starts, t, torch.full_like(t, -1)).cummax(0).values
    began_here = last_start >= 0
    steps = torch.where(began_here, t - last_start, t + steps_carry[None, :])
    before = rewards.cumsum(0) - rewards  # exclusive cumulative sum
    at_start = before.gather(0, last_start.clamp_min(0))
    acc = torch.where(began_here, before - at_start, before + reward_carry[None, :])
    return steps, acc


def steps_to_first_done(dones: torch.Tensor) -> torch.Tensor:
    """(N,) index of the first done of each env in the rollout, -1 where none."""
    T = dones.shape[0]
    t = torch.arange(T, device=dones.device)[:, None].expand_as(dones)
    first = torch.where(dones, t, torch.full_like(t, T)).min(0).values
    return torch.where(first < T, first, torch.full_like(first, -1))


def failed_at(index: torch.Tensor, dones: torch.Tensor, time_outs: torch.Tensor | None) -> torch.Tensor:
    """Whether the done at time ``index`` ((T, N) or (N,), T for none) of each env was a failure, not a time-out."""
    T = dones.shape[0]
    failure = dones & ~time_outs if time_outs is not None else dones
    padded = torch.cat([failure, torch.zeros_like(failure[:1])])  # row T: no done
    if index.dim() == 1:
        return padded.gather(0, index.clamp(0, T)[None, :])[0]
    return padded.gather(0, index.clamp(0, T))


def next_done_index(dones: torch.Tensor) -> torch.Tensor:
    """(T, N) index of the next done at or after each step, T where the episode outlives the rollout."""
    T = dones.shape[0]
    t = torch.arange(T, device=dones.device)[:, None].expand_as(dones)
    idx = torch.where(dones, t, torch.full_like(t, T))
    return idx.flip(0).cummin(0).values.flip(0)


class VisitedStates:
    """FIFO ring of capacity ``capacity``; ``size`` valid entries in ``[:size]`` (order: ring order)."""

    _SAVED = (
        "states",
        "obs",
        "steps_since_start",
        "accumulated_reward",
        "from_nominal",
        "env_id",
        "global_step",
        "end_step",
        "end_failed",
        "_steps_carry",
        "_reward_carry",
    )
    """The tensors a checkpoint holds (``state_dict``): each entry's fields, then each env's carries into the next
    rollout."""

    def __init__(
        self, capacity: int, state_dim: int, obs_dim: int, num_envs: int, device: str, filt: VisitFilter
    ):
        if capacity <= 0:
            raise ValueError(f"visited-state capacity must be positive, got {capacity}")
        self.capacity, self.filter, self.device = capacity, filt, device
        self.states = torch.zeros(capacity, state_dim, device=device)
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.steps_since_start = torch.zeros(capacity, dtype=torch.int32, device=device)
        self.accumulated_reward = torch.zeros(capacity, device=device)
        self.from_nominal = torch.zeros(capacity, dtype=torch.bool, device=device)
        self.env_id = torch.zeros(capacity, dtype=torch.int32, device=device)
        self.global_step = torch.zeros(capacity, dtype=torch.int64, device=device)
        self.end_step = torch.full((capacity,), -1, dtype=torch.int64, device=device)
        self.end_failed = torch.zeros(capacity, dtype=torch.bool, device=device)
        self.ptr = 0
        self.size = 0
        self.last_keep: torch.Tensor | None = None  # (T, N) filter mask of the latest rollout
        self.steps_seen = 0  # global step counter (rollout steps so far)
        self._steps_carry = torch.zeros(num_envs, dtype=torch.int64, device=device)
        self._reward_carry = torch.zeros(num_envs, device=device)

    def insert(self, r: RolloutVisits) -> int:
        """Add the rollout's states that pass the filter; resolve episode ends of earlier entries. Returns count."""
        T, N = r.rewards.shape
        steps, acc = episode_progress(r.rewards, r.starts, self._steps_carry, self._reward_carry)
        keep = self.filter.passes(steps, acc, r.from_nominal)
        # a non-finite state (the env resets it at the next step) never enters V, so no restart or clustering sees it
        keep &= torch.isfinite(r.states).all(-1) & torch.isfinite(r.obs).all(-1)
        self.last_keep = keep
        g0 = self.steps_seen
        t = torch.arange(T, device=self.device)[:, None].expand(T, N)
        nd = next_done_index(r.dones)
        end = torch.where(nd < T, g0 + nd, torch.full_like(nd, -1))
        first = steps_to_first_done(r.dones)
        first_failed = failed_at(
            torch.where(first >= 0, first, torch.full_like(first, T)), r.dones, r.time_outs
        )
        self._resolve_open_episodes(g0 + first, first >= 0, first_failed)

        env = torch.arange(N, device=self.device, dtype=torch.int32)[None, :].expand(T, N)
        sel = keep.flatten()
        fields = {
            "states": r.states.flatten(0, 1)[sel],
            "obs": r.obs.flatten(0, 1)[sel],
            "steps_since_start": steps.flatten()[sel].to(torch.int32),
            "accumulated_reward": acc.flatten()[sel],
            "from_nominal": r.from_nominal.flatten()[sel],
            "env_id": env.flatten()[sel],
            "global_step": (g0 + t).flatten()[sel],
            "end_step": end.flatten()[sel],
            "end_failed": failed_at(nd, r.dones, r.time_outs).flatten()[sel],
        }
        n = int(fields["obs"].shape[0])
        if n > self.capacity:  # only the newest `capacity` survive
            fields = {k: v[-self.capacity :] for k, v in fields.items()}
            n = self.capacity
        idx = (self.ptr + torch.arange(n, device=self.device)) % self.capacity
        for name, value in fields.items():
            getattr(self, name)[idx] = value
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.capacity, self.size + n)

        last_steps = steps[-1] + 1
        last_acc = acc[-1] + r.rewards[-1]
        self._steps_carry = torch.where(r.dones[-1], torch.zeros_like(last_steps), last_steps)
        self._reward_carry = torch.where(r.dones[-1], torch.zeros_like(last_acc), last_acc)
        self.steps_seen += T
        return n

    def _resolve_open_episodes(
        self, end_global: torch.Tensor, ended: torch.Tensor, failed: torch.Tensor
    ) -> None:
        """Entries of env e whose episode was still running get the end step (and kind) of e's first done in this
        rollout."""
        if self.size == 0:
            return
        e = self.env_id[: self.size].long()
        open_ = (self.end_step[: self.size] < 0) & ended[e]
        self.end_step[: self.size] = torch.where(open_, end_global[e], self.end_step[: self.size])
        self.end_failed[: self.size] = torch.where(open_, failed[e], self.end_failed[: self.size])

    def steps_to_end(self) -> torch.Tensor:
        """(size,) steps from each entry to the end of its episode; a large value where not yet known."""
        s = self.end_step[: self.size] - self.global_step[: self.size]
        return torch.where(self.end_step[: self.size] >= 0, s, torch.full_like(s, 2**40))

    def terminal_candidates(
        self, lo: int, hi: int, per_episode: int, generator: torch.Generator
    ) -> torch.Tensor:
        """Indices of entries ``lo``..``hi`` steps before the end of an episode that ended in a failure (time-outs
        excluded), at most ``per_episode`` of them (drawn at random) per episode."""
        n = self.size
        ste = self.steps_to_end()
        ok = self.end_failed[:n] & (self.end_step[:n] >= 0) & (ste >= lo) & (ste <= hi)
        idx = ok.nonzero().squeeze(1)
        if idx.numel() == 0:
            return idx
        episode = self.env_id[idx].long() * 2**40 + self.end_step[idx]  # (env, end step) names an episode
        shuffled = torch.randperm(idx.numel(), generator=generator).to(idx.device)
        order = shuffled[torch.argsort(episode[shuffled], stable=True)]  # grouped by episode, random within
        grouped = episode[order]
        pos = torch.arange(order.numel(), device=idx.device)
        new_group = torch.ones_like(grouped, dtype=torch.bool)
        new_group[1:] = grouped[1:] != grouped[:-1]
        rank = pos - torch.where(new_group, pos, torch.zeros_like(pos)).cummax(0).values
        return idx[order[rank < per_episode]]

    def state_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self._SAVED}
        d["meta"] = torch.tensor([self.ptr, self.size, self.steps_seen], dtype=torch.int64)
        return d

    def load_state_dict(self, d: dict) -> None:
        # a checkpoint from before the Terminal buffer knew end kinds: unknown = failed
        if "end_failed" not in d:
            d = {**d, "end_failed": d["end_step"] >= 0}
        for k, v in d.items():
            if k != "meta":
                getattr(self, k).copy_(v)
        self.ptr, self.size, self.steps_seen = (int(x) for x in d["meta"].tolist())
