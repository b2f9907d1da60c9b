"""The initial-state buffer (ISB) as runner hooks: collect visited states, select N of them after each rollout with
the configured strategy, and restart ended episodes from them with probability p.

Task-agnostic: it touches the env only through ``capture``/``restore`` of ``sim.protocol.VecEnv``.
"""

from __future__ import annotations

import io
import time
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from buffer.cl_step import CLStep, padded_length
from buffer.contrastive import Projection, Segments, contrastive_loss, draw_segments, mine, value_improvement
from buffer.kmeans import SEEDINGS, SUMS, KMeansGraphs, KMeansRequest, KMeansResult, cluster_counts
from buffer.restarts import ROWS, Restarts
from buffer.strategies import CLUSTERING, SelectionContext, Strategy, select_steps
from buffer.visited import RolloutVisits, VisitedStates, VisitFilter
from learn import distributed, seeds
from learn.graph_capture import CaptureFailed, eager_adam
from learn.hooks import RunnerHooks, run_alone
from learn.io import atomic_write_bytes
from learn.ppo import PPO
from learn.storage import RolloutStorage
from sim.protocol import (
    EpisodeMetrics,
    NominalOrigins,
    RewardTerms,
    StateGroups,
    StatePositions,
    VecEnv,
    supports,
)


@dataclass(kw_only=True)
class BufferConfig:
    """Initial-state buffer settings; defaults are the paper's (N 256, p 0.8, K 64, CL tau 0.5, |P| = |Nn| = 10)."""

    buffer: Strategy = "none"
    """ISB strategy: none (vanilla) | random | obs | cl | terminal | value."""
    isb_size: int = 256
    """N: states selected after each rollout."""
    isb_prob: float = 0.8
    """p: probability that an ended episode restarts from an ISB state instead of the nominal start."""
    isb_min_visited: int = 0
    """Remedy (ours, beyond the paper): restart from the ISB only once V holds at least this many states (0: as
    soon as it holds N, the paper's rule). Early in training V's filter keeps few states, and N picks of a few
    hundred early states then start most episodes (docs/RESULTS.md)."""
    isb_prob_ramp: int = 0
    """Remedy (ours): after the ISB's first selection, p rises linearly over this many selections from p / ramp
    to ``isb_prob`` (0: p at once, the paper's)."""
    isb_fail_guard: float = 0.0
    """Remedy (ours): p scaled down while the episodes begun from the ISB fail (fall, crash; laps and time-outs
    are no failures) more often per step than nominal ones: p * clip(guard * f_nominal / f_restarted,
    ``GUARD_FLOOR``, 1), the failure rates f from the recent rollouts' counts (``FOLLOW_DECAY``), one failure added
    to each kind's (0: off, the paper's). The drone's lost CL seeds were the runs whose restarts crashed more
    often than nominal episodes (docs/RESULTS.md)."""
    isb_follow_success: bool = False
    """Remedy (ours): p scaled by the share of the recent rollouts' ended nominal episodes that succeeded (the
    drone's laps, the quadruped's time-outs; ``FOLLOW_DECAY``): restarts grow as the policy masters the nominal
    start."""
    isb_mode: Literal["replace", "accumulate"] = "replace"
    """replace: the ISB is the latest selection (the authors' code); accumulate: selections are appended to a FIFO
    of isb_capacity states (the paper's wording). Default replace: the ISB then follows the current policy's
    frontier instead of restarting from states that were hard many iterations ago."""
    isb_capacity: int = 2048
    """ISB capacity in accumulate mode."""
    visited_capacity: int = 50_000
    """Capacity of the visited-states FIFO V."""
    num_clusters: int = 64
    """K of the k-means of the Obs- and CL-Buffer."""
    kmeans_iters: int = 100
    kmeans_tol: float = 1e-4
    kmeans_max_points: int = 16384
    """k-means runs on a uniform subsample of V of at most this many states (the N/K nearest states are then
    taken from all of V); bounds the clustering cost on large buffers and on the CPU."""
    kmeans_seeding: Literal["kmeans++", "random"] = "kmeans++"
    """How the k-means picks its first centres: k-means++ (ours) or K distinct states of the sample drawn
    uniformly (the authors' code); ``buffer.kmeans.SEEDINGS``."""
    kmeans_sums: Literal["sorted", "onehot"] = "sorted"
    """How a Lloyd step sums each cluster's states (``buffer.kmeans.SUMS``): sorted (the default; fastest on the
    CPU) or onehot (one GEMM: 1.6x faster a selection on an H100, docs/BENCHMARKS.md; other rounding, so other
    picks than sorted's). Both repeat bit for bit."""
    kmeans_warm_start: bool = False
    """Start each selection's k-means from the previous selection's centres instead of a seeding (beyond the
    paper: V changes by a rollout's states between selections, so the clustering moves little and converges in a
    few Lloyd iterations, the cost of a selection; ``buffer.kmeans.kmeans``' ``init``). The centres are in the
    checkpoint."""
    kmeans_graph: bool = True
    """On CUDA, replay the k-means' seeding and Lloyd iterations from CUDA graphs once V is full (the clustering
    is launch-bound at these sizes; ``buffer.kmeans.KMeansGraphs``); a pack then runs its runs' clusterings side
    by side (``buffer.kmeans.kmeans_many``). On the CPU the same steps run eagerly on the graphs' buffers (the
    same numbers)."""
    min_steps_since_start: int = 0
    """Filter: only states at least this many steps into their episode enter V (paper, quadruped: 15)."""
    min_accumulated_reward: float | None = None
    """Filter: only states whose episode has earned at least this much so far enter V (paper, quadruped: 0). The
    sum is over the unclipped reward terms where the task exposes them (``env.reward_terms``, the quadruped), else
    over the rewards PPO sees."""
    only_nominal_starts: bool = False
    """Filter: only states of episodes that began at the nominal start enter V (paper, drone)."""
    terminal_window: tuple[int, int] = (10, 50)
    """Terminal buffer: states this many policy steps (lo, hi) before an episode's failure end (time-outs are not
    failures) are candidates -- the paper's "states close to the terminal states"."""
    terminal_per_episode: int = 4
    """Terminal buffer: at most this many candidates per failed episode, so that no single crash dominates."""
    cl_lr: float = 1e-4
    """Adam learning rate of the projection network."""
    cl_tau: float = 0.5
    """Temperature of the contrastive loss."""
    cl_num_pos: int = 10
    """|P| = |Nn|: positives and negatives mined per gradient step."""
    cl_num_segments: int = 256
    """Sub-trajectories drawn per policy update to measure value improvements."""
    cl_min_len: int = 16
    """Shortest sub-trajectory."""
    cl_max_len: int | None = None
    """Longest sub-trajectory; None: to the episode's end (the authors'), or one step before the rollout's end. A
    cap (e.g. 64) saves critic passes on long rollouts (the drone's are 250 steps) at the cost of truncated value
    improvements."""
    cl_authors_argpartition: bool = False
    """Ablation: mine as the authors' np.argpartition(g, k)[-k:] does on a plain introselect (positives drawn from
    outside the bottom k, negatives from outside the top k) instead of the true top-k / bottom-k."""
    cl_graph: bool = True
    """On CUDA, the projection step after each PPO step on segments padded to a fixed length, replayed from a
    CUDA graph (``buffer.cl_step``; not with the argpartition ablation, nor under torchrun)."""
    cl_anchors: Literal["single", "all"] = "single"
    """single: the paper's loss, one anchor (the positive of largest improvement) against the other positives and
    the negatives; all: our SupCon-style ablation, the mean over every positive as anchor."""
    isb_log_every: int = 100
    """Save the ISB (states, positions, clusters) every this many iterations to RUN/isb/; 0 disables."""


def validate_buffer(cfg: BufferConfig) -> None:
    """A one-line ValueError for ISB settings that cannot work (the app checks before anything compiles; the
    ISB again when built directly)."""
    if not 0.0 <= cfg.isb_prob <= 1.0:
        raise ValueError(f"isb_prob must be in [0, 1], got {cfg.isb_prob}")
    if cfg.isb_min_visited < 0 or cfg.isb_prob_ramp < 0:
        raise ValueError(
            f"isb_min_visited and isb_prob_ramp must be >= 0, got {cfg.isb_min_visited}, {cfg.isb_prob_ramp}"
        )
    if not cfg.isb_fail_guard >= 0.0:
        raise ValueError(f"isb_fail_guard must be >= 0 (0: off), got {cfg.isb_fail_guard}")
    if cfg.isb_min_visited > cfg.visited_capacity:
        raise ValueError(
            f"isb_min_visited {cfg.isb_min_visited} exceeds visited_capacity {cfg.visited_capacity}: "
            "the ISB would never be used"
        )
    if cfg.isb_size <= 0 or cfg.visited_capacity < cfg.isb_size:
        raise ValueError(
            f"need 0 < isb_size <= visited_capacity (got {cfg.isb_size}, {cfg.visited_capacity})"
        )
    if cfg.buffer in CLUSTERING and not 0 < cfg.num_clusters <= cfg.isb_size:
        raise ValueError(
            f"need 0 < num_clusters (K) <= isb_size (N), got K={cfg.num_clusters}, N={cfg.isb_size}"
        )
    if cfg.kmeans_seeding not in SEEDINGS:
        raise ValueError(f"kmeans_seeding must be one of {', '.join(SEEDINGS)}, got {cfg.kmeans_seeding!r}")
    if cfg.kmeans_sums not in SUMS:
        raise ValueError(f"kmeans_sums must be one of {', '.join(SUMS)}, got {cfg.kmeans_sums!r}")
    if cfg.isb_mode == "accumulate" and cfg.isb_capacity < cfg.isb_size:
        raise ValueError("isb_capacity must be >= isb_size in accumulate mode")
    lo, hi = cfg.terminal_window
    if not 0 <= lo <= hi or cfg.terminal_per_episode < 1:
        raise ValueError(
            f"need 0 <= terminal_window lo <= hi and terminal_per_episode >= 1, got {cfg.terminal_window}, "
            f"{cfg.terminal_per_episode}"
        )
    if cfg.cl_min_len < 1 or (cfg.cl_max_len is not None and cfg.cl_max_len < cfg.cl_min_len):
        raise ValueError("need 1 <= cl_min_len <= cl_max_len")


CLUSTERING_SETTINGS = (
    "num_clusters",
    "kmeans_iters",
    "kmeans_tol",
    "kmeans_max_points",
    "kmeans_seeding",
    "kmeans_sums",
)
"""The ``BufferConfig`` fields a strategy's ``SelectionContext`` takes under the same names."""


def selection_context(
    cfg: BufferConfig, obs: torch.Tensor, generator: torch.Generator, **lazy
) -> SelectionContext:
    """What a strategy selects from (``buffer.strategies.SelectionContext``): V's observations ``obs``, the clustering
    settings of ``cfg`` and ``generator``; ``lazy``: the context's other fields (``terminal_candidates``,
    ``values``, ``embed``, ``kmeans_graphs``; None where a caller has none)."""
    fields = {"terminal_candidates": None, "values": None, "embed": None, **lazy}
    clustering = {name: getattr(cfg, name) for name in CLUSTERING_SETTINGS}
    return SelectionContext(obs=obs, generator=generator, **clustering, **fields)


class RolloutRows:
    """Per-step bookkeeping of the current rollout (which episodes began from the ISB), in buffers allocated once
    and written in place (a CUDA graph of the rollout records them: ``learn.captured_rollout``).

    ``from_nominal`` (steps, N) bool: the step's episode began at the nominal start; ``unclipped`` (steps, N): the
    sum of the env's reward terms before any clipping (tasks that expose them, else None); ``succeeded`` (steps, N)
    bool: the episode ended at this step with the task's success (a lap, a quadruped's time-out: tasks with
    ``EpisodeMetrics``, else None). How many episodes ended and how many of them restarted from the ISB is read off
    these after the rollout (``restart_counts``), not counted per step."""

    def __init__(self, steps: int, num_envs: int, device: str, terms: bool, outcomes: bool = False):
        self.from_nominal = torch.zeros(steps, num_envs, dtype=torch.bool, device=device)
        self.unclipped = torch.zeros(steps, num_envs, device=device) if terms else None
        self.succeeded = torch.zeros(steps, num_envs, dtype=torch.bool, device=device) if outcomes else None
        self.t = 0
        """The next step's row (host-side; a replayed rollout writes the rows its capture counted)."""

    def reserve(self, steps: int) -> None:
        """Room for ``steps`` rows: the runner's rollout length from ``bind``; more only for hooks driven by hand."""
        grow = steps - self.from_nominal.shape[0]
        if grow > 0:
            for name in ROWS:
                t = getattr(self, name)
                if t is not None:
                    setattr(self, name, torch.cat([t, t.new_zeros(grow, *t.shape[1:])]))

    def clear(self) -> None:
        self.t = 0


def restart_counts(
    dones: torch.Tensor, from_nominal: torch.Tensor, from_isb_now: torch.Tensor
) -> torch.Tensor:
    """[episodes ended, of which restarted from the ISB] in a rollout, from its dones (T, N), the rows of
    ``from_nominal`` (T, N) and which envs' episodes run from the ISB after its last step (N,): an env that ended
    at step t restarted from the ISB exactly where the episode of step t + 1 does not begin at the nominal start."""
    restarted = dones[:-1] & ~from_nominal[1:]
    return torch.stack([dones.sum(), restarted.sum() + (dones[-1] & from_isb_now).sum()])


def group_share(groups: torch.Tensor, n_groups: int) -> torch.Tensor:
    """(n_groups,): the share of ``groups`` (M,) group indices in each group (0 for none), without a host sync."""
    return cluster_counts(groups, n_groups).float() / max(groups.numel(), 1)


def group_shares(groups: torch.Tensor, picked: torch.Tensor, n_groups: int) -> torch.Tensor:
    """(2, n_groups): the shares of V's states (``groups`` (M,), each state's group index) and of the picked ones
    (``picked``: indices into V, repeats counted) in every group (``group_share``)."""
    return torch.stack([group_share(groups, n_groups), group_share(groups[picked], n_groups)])


START_SUMS = ("steps", "reward", "failures", "ends", "successes")
"""What ``start_sums`` adds up for each kind of start, in its order."""


def start_sums(
    rewards: torch.Tensor,
    dones: torch.Tensor,
    time_outs: torch.Tensor | None,
    from_nominal: torch.Tensor,
    succeeded: torch.Tensor | None = None,
) -> torch.Tensor:
    """(10,) a rollout's ``START_SUMS`` -- steps, reward, failures, ended episodes, successes -- of the episodes
    begun at the nominal start, then of those begun from the ISB (rewards, dones, time_outs, from_nominal and
    ``succeeded`` (T, N), the last the episodes that ended with the task's success, None: no outcomes). A failure
    is a done that is neither a time-out nor a success: the quadruped's falls, the drone's crashes (not its
    completed laps). What restarted episodes earn, how often they fail and succeed, against nominal ones. No host
    sync."""
    failed = dones & ~time_outs if time_outs is not None else dones.clone()
    won = succeeded if succeeded is not None else torch.zeros_like(dones)
    failed &= ~won
    rewards = rewards.reshape(from_nominal.shape)
    sums = []
    for kind in (from_nominal, ~from_nominal):
        w = kind.to(rewards.dtype)
        counts = [
            (flags.reshape(kind.shape) & kind).sum().to(rewards.dtype) for flags in (failed, dones, won)
        ]
        sums += [w.sum(), (rewards * w).sum(), *counts]
    return torch.stack(sums)


def start_figures(sums: list[float]) -> dict[str, float]:
    """``start_sums`` as logged figures for kind nominal and restarted, where that kind ran any step:
    ``buffer/reward_per_step_<kind>``, ``buffer/falls_per_1k_steps_<kind>`` (failures) and, where such episodes
    ended, ``buffer/success_share_<kind>`` (of the ended episodes, those that succeeded)."""
    out = {}
    n = len(START_SUMS)
    for kind, (steps, reward, falls, ends, wins) in zip(
        ("nominal", "restarted"), (sums[:n], sums[n:]), strict=True
    ):
        if steps > 0:
            out[f"buffer/reward_per_step_{kind}"] = reward / steps
            out[f"buffer/falls_per_1k_steps_{kind}"] = 1000.0 * falls / steps
        if ends > 0:
            out[f"buffer/success_share_{kind}"] = wins / ends
    return out


GUARD_FLOOR = 0.1
"""The least share of p that ``isb_fail_guard`` leaves: some episodes still restart, so their rate is measured."""
FOLLOW_DECAY = 0.8
"""The weight of the past in the counts that ``isb_fail_guard`` and ``isb_follow_success`` follow (per rollout: a
memory of about five rollouts), so that a rollout of few ended episodes does not swing p."""


def follow_sums(previous: list[float] | None, sums: list[float]) -> list[float]:
    """The decayed ``start_sums`` after a rollout with ``sums``: FOLLOW_DECAY * previous + sums."""
    if previous is None:
        return list(sums)
    return [FOLLOW_DECAY * a + b for a, b in zip(previous, sums, strict=True)]


def prob_scale(cfg: BufferConfig, sums: list[float] | None) -> float:
    """The factor (in [0, 1]) that the remedies ``isb_fail_guard`` and ``isb_follow_success`` put on p, from
    ``follow_sums``' counts; 1 where neither is on or nothing was counted yet, each factor 1 where its counts are
    empty."""
    if sums is None:
        return 1.0
    n = len(START_SUMS)
    (steps_n, _, fails_n, ends_n, wins_n), (steps_r, _, fails_r, _, _) = sums[:n], sums[n:]
    scale = 1.0
    if cfg.isb_fail_guard > 0 and steps_n > 0 and steps_r > 0:
        ratio = ((fails_n + 1.0) / steps_n) / ((fails_r + 1.0) / steps_r)
        scale *= min(1.0, max(GUARD_FLOOR, cfg.isb_fail_guard * ratio))
    if cfg.isb_follow_success and ends_n > 0:
        scale *= wins_n / ends_n
    return scale


def reach_figures(env, states: torch.Tensor, env_ids: torch.Tensor, picked: torch.Tensor) -> torch.Tensor:
    """(4,) how far from their env's nominal start [m, horizontal] V's states lie (mean, 90th percentile) and the
    picked ones (``picked``: indices into V) -- the paper's exploration radius (Fig. 3a). No host sync."""
    origins = env.nominal_origins()[env_ids.long()]
    dist = torch.linalg.vector_norm(env.positions(states)[:, :2] - origins[:, :2], dim=1)
    sample = dist[:: max(1, dist.numel() // 65536)]  # torch.quantile takes at most 16M values; 64k suffice
    q, picks = torch.tensor(0.9, device=dist.device), dist[picked]
    return torch.stack([dist.mean(), torch.quantile(sample, q), picks.mean(), torch.quantile(picks, q)])


def visit_filter(cfg: BufferConfig) -> VisitFilter:
    """The filter of V that the settings ``cfg`` describe."""
    return VisitFilter(
        min_steps_since_start=cfg.min_steps_since_start,
        min_accumulated_reward=cfg.min_accumulated_reward,
        only_nominal_starts=cfg.only_nominal_starts,
    )


SNAPSHOT_VISITED = 8192
"""V's states whose positions an ISB snapshot keeps (``InitialStateBuffer.save_snapshot``)."""


class InitialStateBuffer(RunnerHooks):
    """The ISB as runner hooks: fills V during rollouts, selects N states after each and restarts envs from them.

    ``gamma`` / ``lam``: the discount and GAE lambda of the PPO it trains beside (the CL-Buffer's value
    improvement uses them; ``bind`` checks that they match the runner's)."""

    needs_states = True

    def __init__(
        self,
        cfg: BufferConfig,
        env: VecEnv,
        run_dir: Path | None = None,
        seed: int = 0,
        *,
        gamma: float,
        lam: float,
    ):
        validate_buffer(cfg)
        if not (0.0 < gamma <= 1.0 and 0.0 <= lam <= 1.0):
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= lam <= 1, got {gamma}, {lam}")
        self.gamma, self.lam = gamma, lam
        self.cfg, self.env, self.device = cfg, env, env.device
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.generator = torch.Generator().manual_seed(seed + seeds.ISB_HOST)
        self.device_generator = torch.Generator(device=self.device).manual_seed(seed + seeds.ISB_DEVICE)
        self.visited = VisitedStates(
            cfg.visited_capacity, env.state_dim, env.num_obs, env.num_envs, self.device, visit_filter(cfg)
        )
        self.isb = torch.zeros(0, env.state_dim, device=self.device)
        self.isb_labels = torch.zeros(0, dtype=torch.long, device=self.device)
        self.centers: torch.Tensor | None = None
        self.on_cuda = torch.device(self.device).type == "cuda"
        self.kmeans_graphs = KMeansGraphs(capture=self.on_cuda) if cfg.kmeans_graph else None
        self.selected_obs: torch.Tensor | None = None
        self.last_isb_starts: torch.Tensor | None = None
        self.episode_from_isb = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        self.projection = None
        if cfg.buffer == "cl":
            # initialise from the run's seed, not the global RNG state
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed + seeds.PROJECTION)
                self.projection = Projection(env.num_obs).to(self.device)
        self.proj_optimizer = (
            torch.optim.Adam(self.projection.parameters(), lr=cfg.cl_lr)
            if self.projection is not None
            else None
        )
        self.policy = None
        self.iteration = 0
        self.selections = 0
        """Selections made so far (the ramp of ``isb_prob_ramp`` counts them)."""
        self.followed: list[float] | None = None
        """The decayed ``start_sums`` that ``prob_scale`` reads (``follow_sums``; None before the first rollout)."""
        self.rows = RolloutRows(
            0, env.num_envs, self.device, supports(env, RewardTerms), supports(env, EpisodeMetrics)
        )
        """The current rollout's per-step rows; in a pack views of the pack's (``buffer.restarts.Restarts``)."""
        self.restarts: Restarts
        """The per-step restarts (``buffer.restarts``): this run's alone, or in a pack those of all its ISB runs
        (``use_restarts``), which the pack steps (kept current by every member's ``_set_isb``)."""
        self._reserve(0)  # rows come with bind (hooks driven by hand grow them as they go)
        self._timing: dict[str, float] = {}
        self._kmeans_iterations: int | None = None  # Lloyd iterations of the latest selection's clustering
        self._group_shares: torch.Tensor | None = None  # (2, G): V's, the latest picks' shares per group
        self._last_rollout = (0, 0)  # (episodes ended, of which restarted from the ISB) in the latest rollout
        self._filter_stats = [0.0, 0.0]  # the latest rollout's mean filter reward and share of states V kept
        self._by_start: dict[
            str, float
        ] = {}  # the latest rollout's figures by start kind (``start_figures``)
        self._reach: torch.Tensor | None = None  # V's and the latest picks' reach (``reach_figures``)
        self._cl_time = 0.0
        self._cl_loss: list[float] = []
        self._segments = None
        self._d_before = None
        self._cl_step: CLStep | None = None
        self.cl_graph_failed: str | None = None

    def bind(self, runner) -> None:
        self.policy = runner.policy
        self._reserve(runner.storage.num_steps)
        if self.projection is not None:
            distributed.broadcast_module(self.projection)  # one projection net, kept in sync like the policy
        if (self.gamma, self.lam) != (runner.ppo_cfg.gamma, runner.ppo_cfg.lam):
            raise ValueError(
                f"the buffer's gamma/lam {self.gamma}/{self.lam} differ from PPO's "
                f"{runner.ppo_cfg.gamma}/{runner.ppo_cfg.lam}"
            )

    def _reserve(self, steps: int) -> None:
        """Rollout rows for ``steps`` steps, and this run's own restarts on them (``Restarts`` adopts the rows as
        views, so it is built again whenever they are reallocated)."""
        self.rows.reserve(steps)
        self.restarts = Restarts([(0, self)], 1, self.env.num_envs)

    # --- during the rollout ----------------------------------------------------------------------------------
    def before_rollout(self) -> None:
        self.rows.t = 0
        self.restarts.begin()

    def after_env_step(self, env: VecEnv, dones: torch.Tensor, extras: dict) -> None:
        """The step's rows, then restarts of ended episodes from the ISB with probability p (``Restarts.step``)."""
        if self.restarts.runs != 1:
            raise RuntimeError("this run restarts through its pack (learn.pack), not on its own")
        self.restarts.step(env, dones, extras)

    @classmethod
    def packed_steps(cls, members, runs: int, n: int, writer) -> Restarts | None:
        """The members' restarts as one ``Restarts`` over the pack's env, which every member then keeps current (its
        own is dropped); None for a subclass with per-step work of its own."""
        if cls.after_env_step is not InitialStateBuffer.after_env_step:
            return None
        packed = Restarts(members, runs, n, writer)
        for _, isb in members:
            isb.use_restarts(packed)
        return packed

    def use_restarts(self, restarts: Restarts) -> None:
        """Restart through ``restarts`` (a pack's, over all its ISB runs, which has adopted this run's rows and
        flags as views of its own) instead of this run's own."""
        self.restarts = restarts

    def steps_graph_safe(self) -> bool:
        """The per-step work above is device-only; a subclass that adds its own is not known to be."""
        return type(self).after_env_step is InitialStateBuffer.after_env_step

    def graph_key(self) -> tuple:
        """What the per-step work was recorded with: whether it restarts envs, and the ISB tensor it draws from."""
        return (
            self.cfg.buffer != "none" and self.isb.shape[0] > 0,
            tuple(self.isb.shape),
            self.isb.data_ptr(),
        )

    def graph_generators(self) -> list[torch.Generator]:
        return [self.device_generator]

    # --- after the rollout -------------------------------------------------------------------------------------
    def after_rollout(self, storage: RolloutStorage, episode_starts: torch.Tensor) -> None:
        run_alone(self.after_rollout_steps(storage, episode_starts))

    def after_rollout_steps(self, storage: RolloutStorage, episode_starts: torch.Tensor):
        """The rollout's states into V, then the selection, whose k-means is a request (``select_steps``). In a
        pack ``buffer/select_s`` spans from this run's selection to its end, the other runs' work in between
        included (their inserts and selections, the clusterings side by side): there the pack's ``time/rollout_s``
        minus ``time/collect_s`` is the fair figure."""
        t0 = time.perf_counter()
        # the reward filter sums the unclipped reward terms where the env has them: with only-positive rewards the
        # clipped sum is never negative, and the paper drops states whose commands were not being followed
        r, steps = self.rows, storage.num_steps  # not r.t: a replayed rollout does not count on the host
        visits = RolloutVisits(
            states=storage.states,
            obs=storage.observations,
            rewards=r.unclipped[:steps] if r.unclipped is not None else storage.rewards,
            dones=storage.dones,
            starts=episode_starts,
            time_outs=storage.time_outs,
            from_nominal=r.from_nominal[:steps],
        )
        self.visited.insert(visits)
        self.last_isb_starts = episode_starts & ~visits.from_nominal  # (T, N): episodes begun from the ISB
        t1 = time.perf_counter()
        enough = self.visited.size >= max(self.cfg.isb_size, self.cfg.isb_min_visited)
        if self.cfg.buffer != "none" and enough:
            yield from self._select()
        t2 = time.perf_counter()
        self._timing = {"buffer/insert_s": t1 - t0, "buffer/select_s": t2 - t1}
        counts = restart_counts(storage.dones, r.from_nominal[:steps], self.episode_from_isb)
        # the filter's inputs as logged figures: a reward filter that sees clipped rewards keeps every state
        filtered = torch.stack([visits.rewards.mean(), self.visited.last_keep.float().mean()])
        succeeded = r.succeeded[:steps] if r.succeeded is not None else None
        by_start = start_sums(
            storage.rewards, storage.dones, storage.time_outs, visits.from_nominal, succeeded
        )
        stats = torch.cat([counts.to(filtered.dtype), filtered, by_start]).tolist()  # one host read for all
        self._last_rollout, self._filter_stats = (int(stats[0]), int(stats[1])), stats[2:4]
        self._by_start = start_figures(stats[4:])
        if self.cfg.isb_fail_guard > 0 or self.cfg.isb_follow_success:
            self.followed = follow_sums(self.followed, stats[4:])
            self.restarts.refresh_prob()
        r.clear()
        self.restarts.begin()  # rows from 0 again, also where hooks are driven by hand
        self.iteration += 1
        if (
            self.cfg.isb_log_every > 0
            and self.run_dir is not None
            and self.iteration % self.cfg.isb_log_every == 0
        ):
            self.save_snapshot()

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """The space the strategy clusters in: CL embedding, or L2-normalised observations."""
        if self.projection is not None:
            return self._embed(obs)
        return torch.nn.functional.normalize(obs.float(), dim=1)

    def _embed(self, obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.projection(self.policy.normalize(obs))

    def _select(self) -> Generator[KMeansRequest, KMeansResult, None]:
        v = self.visited
        ctx = selection_context(
            self.cfg,
            v.obs[: v.size],
            self.generator,
            terminal_candidates=lambda: v.terminal_candidates(
                *self.cfg.terminal_window, self.cfg.terminal_per_episode, self.generator
            ),
            values=lambda: self._critic_values(v.obs[: v.size]),
            embed=(lambda: self._embed(v.obs[: v.size])) if self.projection is not None else None,
            kmeans_graphs=self.kmeans_graphs,
            warm_centers=self.centers if self.cfg.kmeans_warm_start else None,
        )
        idx, labels = yield from select_steps(self.cfg.buffer, ctx, self.cfg.isb_size)
        self.centers, self._kmeans_iterations = ctx.centers, ctx.kmeans_iterations
        self.selected_obs = v.obs[idx]
        chosen = v.states[idx]
        if supports(self.env, StateGroups):  # read with the iteration's other figures (no host sync here)
            groups = self.env.state_groups(v.states[: v.size])
            self._group_shares = group_shares(groups, idx, len(self.env.state_group_names))
        if supports(self.env, NominalOrigins):
            self._reach = reach_figures(self.env, v.states[: v.size], v.env_id[: v.size], idx)
        self.selections += 1
        if self.cfg.isb_mode == "replace":
            self._set_isb(chosen, labels)
        else:
            self._set_isb(
                torch.cat([self.isb, chosen])[-self.cfg.isb_capacity :],
                torch.cat([self.isb_labels, labels])[-self.cfg.isb_capacity :],
            )

    def restart_prob(self) -> float:
        """p in force: ``isb_prob``, ramped over the first ``isb_prob_ramp`` selections and scaled by the remedies
        that follow the rollouts (``prob_scale``; ``BufferConfig``)."""
        ramp = self.cfg.isb_prob_ramp
        ramped = self.cfg.isb_prob * (min(1.0, max(self.selections, 1) / ramp) if ramp else 1.0)
        return ramped * prob_scale(self.cfg, self.followed)

    def _set_isb(self, states: torch.Tensor, labels: torch.Tensor) -> None:
        """The ISB's new states and labels, into the same tensors while the size stays (a recorded rollout reads
        them there; a new size is a new ``graph_key``), and into the restarts' copy."""
        states, labels = states.to(self.device), labels.to(self.device)
        if states.shape == self.isb.shape:
            self.isb.copy_(states)
            self.isb_labels.copy_(labels)
        else:
            self.isb, self.isb_labels = states.clone(), labels.clone()
        self.restarts.sync(self)

    def _critic_values(self, obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([self.policy.evaluate(chunk) for chunk in obs.split(65536)])

    # --- around the PPO update (CL only) -----------------------------------------------------------------------
    def before_update(self, ppo: PPO, storage: RolloutStorage) -> None:
        self._segments = None
        self._cl_loss = []
        self._cl_time = 0.0
        if self.projection is None:
            return
        t0 = time.perf_counter()
        c = self.cfg
        static = self._static_cl_step()
        self._segments = draw_segments(
            storage.observations,
            storage.rewards,
            storage.dones,
            self.visited.last_keep,
            c.cl_num_segments,
            c.cl_min_len,
            c.cl_max_len,
            self.generator,
            pad_to=padded_length(storage.num_steps, c.cl_max_len) if static else None,
        )
        if self._segments is not None and static:
            if self._cl_step is None:
                self._cl_step = CLStep(self, self._segments, capture=self.on_cuda)
            self._cl_step.begin(self._segments)
        elif self._segments is not None:
            self._d_before = value_improvement(self.policy.evaluate, self._segments, self.gamma, self.lam)
        self._cl_time += time.perf_counter() - t0

    def _static_cl_step(self) -> bool:
        """Whether the projection step runs as ``buffer.cl_step.CLStep`` (a CUDA graph): on CUDA, one process,
        the paper's mining, unless turned off or given up."""
        wanted = self.cfg.cl_graph and not self.cfg.cl_authors_argpartition
        possible = self.on_cuda and self.cl_graph_failed is None and not distributed.active()
        return wanted and possible

    def after_grad_step(self, ppo: PPO) -> None:
        """One Adam step of the projection on the states whose value this PPO step improved most / least.
        Under torchrun every rank takes part (a rank without segments contributes zero gradients)."""
        if self.projection is None or (self._segments is None and not distributed.active()):
            return
        t0 = time.perf_counter()
        if self._segments is not None and self._cl_step is not None and self._graph_cl_step():
            self._cl_time += time.perf_counter() - t0
            return
        self.proj_optimizer.zero_grad()
        if self._segments is not None:
            k = min(self.cfg.cl_num_pos, self._segments.lengths.numel() // 2)
            if k >= 2:
                loss, self._d_before = self.projection_loss(self._segments, self._d_before, k)
                loss.backward()
                self._cl_loss.append(loss.detach())  # read once per iteration, not per step (no host sync)
        distributed.average_gradients(self.projection.parameters())
        if any(p.grad is not None for p in self.projection.parameters()):
            self.proj_optimizer.step()
        self._cl_time += time.perf_counter() - t0

    def projection_loss(
        self, segments: Segments, d_before: torch.Tensor, k: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The contrastive loss of the projection on ``segments`` after a PPO step, and D(s) after it: positives
        and negatives are the ``k`` segments whose value improvement D(s) rose most / least since ``d_before``
        (the eager step and ``buffer.cl_step.CLStep`` both take it)."""
        c = self.cfg
        d_after = value_improvement(self.policy.evaluate, segments, self.gamma, self.lam)
        pos, neg = mine(d_after - d_before, k, c.cl_authors_argpartition, self.generator)
        with torch.no_grad():
            x = self.policy.normalize(segments.first_obs)
        return contrastive_loss(self.projection(x), pos, neg, c.cl_tau, c.cl_anchors), d_after

    def _graph_cl_step(self) -> bool:
        """The step through ``CLStep``; False (after a note) when its capture failed: the eager step then takes
        over from its state, for good."""
        try:
            self._cl_step.step()
            return True
        except CaptureFailed as e:
            self.cl_graph_failed = str(e)
            print(f"note: no CUDA graph of the CL projection step ({e}); it runs eagerly", flush=True)
            self._d_before = self._cl_step.d_before.clone()
            self._cl_step = None
            eager_adam(self.proj_optimizer)
            return False

    # --- reporting ---------------------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        episodes, from_isb = self._last_rollout
        out = {
            "buffer/isb_start_fraction": from_isb / episodes if episodes else 0.0,
            "buffer/visited": float(self.visited.size),
            "buffer/isb_size": float(self.isb.shape[0]),
            "buffer/filter_reward": self._filter_stats[0],
            "buffer/filter_kept": self._filter_stats[1],
            **self._timing,
        }
        if self._kmeans_iterations is not None:
            out["buffer/kmeans_iterations"] = float(self._kmeans_iterations)
        out["buffer/isb_prob"] = self.restart_prob() if self.isb.shape[0] else 0.0
        out.update(self._by_start)
        if self._reach is not None:
            names = ("visited_reach_mean", "visited_reach_p90", "isb_reach_mean", "isb_reach_p90")
            out.update({f"buffer/{k}": v for k, v in zip(names, self._reach.tolist(), strict=True)})
        if self._group_shares is not None:
            visited, picked = self._group_shares.tolist()
            for name, v, p in zip(self.env.state_group_names, visited, picked, strict=True):
                out[f"buffer/visited_share/{name}"], out[f"buffer/isb_share/{name}"] = v, p
        if self.projection is not None:
            out["buffer/cl_train_s"] = self._cl_time
            if self._cl_loss:
                out["buffer/cl_loss"] = torch.stack(self._cl_loss).mean().item()
            elif self._cl_step is not None and self._cl_step.steps:
                out["buffer/cl_loss"] = self._cl_step.loss_sum.item() / self._cl_step.steps
        out["buffer/time_s"] = sum(v for k, v in out.items() if k.endswith("_s") and k != "buffer/time_s")
        return out

    def save_snapshot(self) -> Path | None:
        """RUN/isb/iter_XXXXXX.npz: the ISB's states, world positions and cluster labels (where the ISB lies), and
        the world positions of at most ``SNAPSHOT_VISITED`` of V's states, every k-th (where the rollouts went:
        ``apps.report --maps``)."""
        if self.run_dir is None or self.isb.shape[0] == 0:
            return None
        folder = self.run_dir / "isb"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"iter_{self.iteration:06d}.npz"
        v = self.visited
        every = -(-v.size // SNAPSHOT_VISITED)  # a stride, not a draw: the run's generators stay untouched
        data = io.BytesIO()
        arrays = {
            "states": self.isb,
            "positions": self._positions(self.isb),
            "labels": self.isb_labels,
            "visited_positions": self._positions(v.states[: v.size : max(every, 1)]),
        }
        np.savez(data, iteration=self.iteration, **{k: t.cpu().numpy() for k, t in arrays.items()})
        atomic_write_bytes(path, data.getvalue())
        return path

    def _positions(self, states: torch.Tensor) -> torch.Tensor:
        return self.env.positions(states) if supports(self.env, StatePositions) else states[:, :3]

    def state_dict(self) -> dict:
        d = {
            "visited": self.visited.state_dict(),
            "isb": self.isb,
            "isb_labels": self.isb_labels,
            "episode_from_isb": self.episode_from_isb.clone(),  # in a pack a view of all runs' flags
            "generator": self.generator.get_state(),
            "device_generator": self.device_generator.get_state(),
            "iteration": torch.tensor(self.iteration),
            "selections": torch.tensor(self.selections),
        }
        if self.followed is not None:
            d["followed"] = torch.tensor(self.followed, dtype=torch.float64)
        if self.cfg.kmeans_warm_start and self.centers is not None:  # where the next k-means starts
            d["centers"] = self.centers.clone()
        if self.projection is not None:
            d["projection"] = self.projection.state_dict()
            d["proj_optimizer"] = self.proj_optimizer.state_dict()
        return d

    def load_state_dict(self, d: dict) -> None:
        self.iteration = int(d["iteration"])
        # a checkpoint from before the ramp existed: as many selections as iterations after V first held N
        self.selections = int(d.get("selections", self.iteration))
        self.followed = d["followed"].tolist() if "followed" in d else None
        if "centers" in d:
            self.centers = d["centers"].to(self.device)
        self.visited.load_state_dict(d["visited"])
        self._set_isb(d["isb"], d["isb_labels"])  # the restarts take in the ISB and the p in force
        self.episode_from_isb.copy_(d["episode_from_isb"])
        self.generator.set_state(d["generator"].cpu())
        self.device_generator.set_state(d["device_generator"].cpu())
        if self.projection is not None:
            self.projection.load_state_dict(d["projection"])
            self.proj_optimizer.load_state_dict(d["proj_optimizer"])
            # a CUDA run's graphed Adam then loads anywhere; CLStep puts it in its form again
            eager_adam(self.proj_optimizer)
            self._cl_step = None
