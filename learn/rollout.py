"""A rollout step of R runs whose envs lie in blocks of one batched env: the device work a run alone
(``learn.runner``, R = 1) and a pack of runs (``learn.pack``) share, so that a run gives the same numbers either way.

Per step: ``act`` (observations, the policy's actions and values, the state capture the buffer asks for), the env
step, then ``observe`` (storage, the episodes' running figures, the sums over the episodes that ended). Every
tensor is laid out [R * n] in run order and written in place (fixed addresses for a rollout graph); on a GPU each
op here is one launch for all R runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import torch

from learn.stacked import StackedPolicy
from learn.storage import RolloutStorage
from sim.protocol import RewardTerms, step_outcomes, supports


def timed(device_work: Callable[[], None], device: torch.device | str) -> float:
    """Seconds that ``device_work`` (a rollout's collect or its graph's replay) takes until the device has done it.

    On a GPU the host queues the rollout's kernels ahead of the device; without the wait, the rest would land in
    whatever reads the device first afterwards (a buffer's insert), and its time would read as the buffer's. The
    wait costs nothing: the end of a rollout reads the device straight after it anyway."""
    t0 = time.perf_counter()
    device_work()
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0


def _finite(x: torch.Tensor) -> torch.Tensor:
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


class EpisodeTally:
    """The running figures of every env's episode and what a rollout sums, for ``runs`` runs of ``n`` envs.

    Per env [R * n]: episode return, length, whether its current episode began at this step (``started``), and
    each reward term's episode sum [R * n, K]. Per rollout: the steps that began an episode ``starts`` [T, R * n],
    the steps with reward > 0 per env ``rewarded``, and per run ``sums`` [R, 5 + K] over the episodes that ended:
    episodes, return, length, successes, non-finite resets, then each term's rate. ``group(r)`` is run r's part,
    as views (a run of a pack reads and checkpoints its own figures through them)."""

    def __init__(self, runs: int, n: int, num_steps: int, term_names: Sequence[str], device):
        envs = runs * n
        self.runs, self.n, self.term_names = runs, n, tuple(term_names)
        self.ep_return = torch.zeros(envs, device=device)
        self.ep_length = torch.zeros(envs, device=device)
        self.ep_started = torch.ones(envs, dtype=torch.bool, device=device)
        self.ep_terms = torch.zeros(envs, len(self.term_names), device=device)
        self.starts = torch.zeros(num_steps, envs, dtype=torch.bool, device=device)
        self.sums = torch.zeros(runs, 5 + len(self.term_names), device=device)
        self.rewarded = torch.zeros(envs, device=device)
        # constant columns of ``columns``: the episode count's ones, and the outcomes of an env that reports none
        # (success NaN: no success rate is logged; no non-finite resets)
        self.ones = torch.ones(envs, device=device)
        self.no_success = torch.full((envs,), float("nan"), device=device)
        self.no_nonfinite = torch.zeros(envs, device=device)
        self.t = 0
        self.pending: tuple = ()
        """(obs, actions, log_prob, mu, sigma, values, states) of the step ``act`` began."""

    def group(self, r: int) -> EpisodeTally:
        """Run r's figures as views of this tally's (a tally of one run)."""
        part = object.__new__(EpisodeTally)
        envs = slice(r * self.n, (r + 1) * self.n)
        vars(part).update(
            {
                k: (v[:, envs] if k == "starts" else v[r : r + 1] if k == "sums" else v[envs])
                for k, v in vars(self).items()
                if isinstance(v, torch.Tensor)
            }
        )
        part.runs, part.n, part.term_names, part.t, part.pending = 1, self.n, self.term_names, 0, ()
        return part

    def adopt(self, runs: Sequence[EpisodeTally]) -> list[EpisodeTally]:
        """Take over the runs' current figures (their episodes go on where they are); run r's part as views."""
        for k, v in vars(self).items():
            if isinstance(v, torch.Tensor):
                parts = [getattr(t, k) for t in runs]
                torch.cat(parts, dim=1 if k == "starts" else 0, out=v)
        return [self.group(r) for r in range(self.runs)]

    def begin(self) -> None:
        """Zero the rollout's sums (in place) before its first step."""
        self.starts.zero_()
        self.sums.zero_()
        self.rewarded.zero_()
        self.t, self.pending = 0, ()

    def columns(self, env, extras: dict) -> torch.Tensor:
        """Per env (R * n, 5 + K): 1, episode return, length, success, non-finite reset, then each reward term's
        rate (its episode sum per second of the episode)."""
        m = step_outcomes(env, extras)
        if m is not None:
            outcome = [m["success"], m.get("nonfinite", self.no_nonfinite)]
        else:
            outcome = [self.no_success, self.no_nonfinite]
        columns = torch.stack([self.ones, self.ep_return, self.ep_length, *outcome], dim=-1)
        if not self.term_names:
            return columns
        seconds = (self.ep_length * env.policy_dt).clamp_min(1e-9)
        return torch.cat([columns, self.ep_terms / seconds[:, None]], dim=-1)

    def episode_stats(self) -> dict[str, float]:
        """The logged figures of the episodes that ended in this rollout (a tally of one run); {} if none did."""
        n, ret, length, success, nonfinite, *terms = self.sums[0].tolist()
        if n == 0:
            return {}
        stats = {
            "train/episode_return": ret / n,
            "train/episode_length": length / n,
            "train/episodes": n,
            "train/nonfinite_resets": nonfinite,
        }
        if success == success:  # NaN: the env reports no outcomes
            stats["train/success_rate"] = success / n
        for name, total in zip(self.term_names, terms, strict=True):
            stats[f"rew/{name}"] = total / n  # mean over finished episodes, per second of episode
        return stats


@torch.no_grad()
def act(tally: EpisodeTally, env, policy: StackedPolicy, generators, needs_states: bool) -> torch.Tensor:
    """The step's first half: the policy's actions [R * n, A] for the env's current observations (non-finite
    entries read as 0: the env resets such an env at its next step)."""
    obs = _finite(env.get_observations())
    tally.starts[tally.t] = tally.ep_started
    states = env.capture() if needs_states else None
    actions, log_prob, mu, sigma, values = policy.act_and_value(obs, generators)
    tally.pending = (obs, actions, log_prob, mu, sigma, values, states)
    return actions


@torch.no_grad()
def observe(tally: EpisodeTally, storage: RolloutStorage, env, gamma: float, rewards, dones, extras) -> None:
    """The step's second half, for the env step's result of ``act`` 's actions: storage and episode figures."""
    obs, actions, log_prob, mu, sigma, values, states = tally.pending
    runs = tally.runs
    time_outs = extras["time_outs"]
    rewards = _finite(rewards)
    tally.rewarded.add_(rewards > 0)
    tally.ep_return += rewards
    if tally.term_names:
        tally.ep_terms += _finite(env.reward_terms)
    # rsl_rl's bootstrap of time-outs: r += gamma * V(s_t) where the episode was cut by the time limit.
    boot = rewards.view(runs, -1) + gamma * values * time_outs.view(runs, -1)
    # the storage takes a pack's per-env tensors per run: (R, N / R) and (R, N / R, width)
    obs = obs.view(runs, -1, obs.shape[-1])
    states = None if states is None else states.view(runs, -1, states.shape[-1])
    flags = dones.view(runs, -1), time_outs.view(runs, -1)
    storage.add(obs, actions.view(mu.shape), boot, *flags, values, log_prob, mu, sigma, states)
    tally.ep_length += 1
    # each run's sums over its ended episodes: one batched matrix-vector product for all runs
    columns = tally.columns(env, extras).view(runs, -1, tally.sums.shape[1])
    done = dones.view(runs, -1, 1).to(tally.sums.dtype)
    tally.sums[:, :, None].baddbmm_(columns.transpose(1, 2), done)
    tally.ep_return.masked_fill_(dones, 0.0)
    tally.ep_length.masked_fill_(dones, 0.0)
    if tally.term_names:
        tally.ep_terms.masked_fill_(dones[:, None], 0.0)
    tally.ep_started.copy_(dones)


@torch.no_grad()
def compute_returns(storage: RolloutStorage, env, policy: StackedPolicy, gamma: float, lam: float) -> None:
    """Returns and advantages of the rollout in the storage, bootstrapped from V of the last observation; the
    advantages normalised per run."""
    last_values = policy.evaluate(_finite(env.get_observations()))
    storage.compute_returns(last_values, gamma, lam, groups=policy.num_runs)


def reward_term_names(env) -> tuple[str, ...]:
    """The env's reward terms (the quadruped's, for legged_gym's per-term episode log), or none."""
    return tuple(env.reward_term_names) if supports(env, RewardTerms) else ()
