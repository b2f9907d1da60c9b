"""The learning signal of a quadruped setting, before any training: ``python -m apps.probe.quadruped``.

A random policy (actions ~ N(0, init_std^2), rsl_rl's initial policy) acts for ``--steps`` policy steps; the
probe reports how many episodes end in a fall and the share of steps whose (clipped) reward is > 0 -- with
legged_gym's only-positive rewards that share is all PPO can learn from at the start. Every env setting is a
flag (``--env.actuator pd --env.kd 5``, ``--env.spawn tiles``, ...): settings can be compared on a CPU before
a GPU minute is spent on them.

``--policy RUN_DIR`` acts with a trained quadruped run's policy instead (stochastic actions, as in training). The
probe then also says which states the ISB's reward filter (the paper's: >= 15 steps into the episode, accumulated
unclipped reward >= 0) lets into V and how fast their velocity commands are against the dropped ones': a filter
that prefers slow commands is why an ISB restart draws a new command (``--env.restore-keeps-command``), and per
terrain type how much of it the filter keeps (``filter_kept_share_<type>``, ``_border`` off the tiles).

``--select random obs`` then runs those ISB strategies on that V (every state the filter kept, no FIFO limit) as
the buffer would after a rollout, ``--select-draws`` times, and says where their picks stand: their median
distance from the middle of the tiles (where the training robots spawn) against V's, and the share of distinct
states among them (the Obs-Buffer takes the N/K nearest states of every centre, so a state may serve several),
and the terrain under V's states and under the picks (``v_share_<type>``, ``select_<method>_share_<type>``).
``obs+randomseeding`` is the Obs-Buffer with its k-means seeded at random, as the authors' code seeds it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

from buffer.visited import episode_progress
from learn.config import parse_cli
from sim.protocol import resolve_device
from sim.quadruped import kernels as K
from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig

SELECTABLE = ("random", "obs", "obs+randomseeding")
"""What ``--select`` runs: the strategies that need no trained projection or critic (method names as
``apps.experiment`` takes them)."""


@dataclass(kw_only=True)
class ProbeConfig:
    """A random policy in the quadruped task (defaults: 32 robots at random tile centres for 3 s)."""

    num_envs: int = 32
    steps: int = 150
    """Policy steps (50 Hz)."""
    init_std: float = 1.0
    """Standard deviation of the random actions (rsl_rl's initial policy std)."""
    policy: Path | None = None
    """A quadruped run directory: act with its newest checkpoint's policy (sampled) instead of random actions, in
    the probe's env (its ``--env.*`` flags, e.g. ``--env.spawn middle`` for the training robots), not the run's."""
    seed: int = 0
    device: str = "cpu"
    select: list[str] = field(default_factory=list)
    """ISB strategies (``SELECTABLE``) to run on the states the paper's filter keeps (see the module docstring)."""
    select_draws: int = 4
    """Selections per strategy, each from its own generator seed."""
    env: QuadrupedEnvConfig = field(default_factory=lambda: QuadrupedEnvConfig(spawn="tiles"))

    def validate(self) -> None:
        if self.num_envs <= 0 or self.steps <= 0 or self.init_std < 0:
            raise ValueError("need num_envs > 0, steps > 0 and init_std >= 0")
        unknown = [s for s in self.select if s not in SELECTABLE]
        if unknown or self.select_draws < 1:
            raise ValueError(
                f"select takes {', '.join(SELECTABLE)} and select_draws >= 1, got {self.select}, "
                f"{self.select_draws}"
            )
        resolve_device(self.device)
        self.env.validate()
        if self.policy is not None and not (self.policy / "config.json").is_file():
            raise ValueError(f"policy must be a run directory with a config.json, got {self.policy}")


def load_actor(run_dir: Path, device: str):
    """The run's policy (a ``learn.modules.ActorCritic`` in eval mode); a one-line ValueError for a drone run."""
    from apps.play import load_policy

    task, _, policy = load_policy(run_dir, device)
    if task.name != "quadruped":
        raise ValueError(f"policy must be a quadruped run, {run_dir} is a {task.name} run")
    return policy


def paper_filter():
    """V's filter of the paper's quadruped buffer (``apps.train_quadruped.quadruped_buffer``)."""
    from apps.train_quadruped import quadruped_buffer
    from buffer.isb import visit_filter

    return visit_filter(quadruped_buffer())


def kept_by_filter(steps: torch.Tensor, acc: torch.Tensor) -> torch.Tensor:
    """Which states V would keep (``buffer.visited.VisitFilter.passes``) from their steps since the episode's start
    and the unclipped reward accumulated before them."""
    return paper_filter().passes(steps, acc, torch.ones_like(steps, dtype=torch.bool))


def filter_figures(
    speed: torch.Tensor,
    steps: torch.Tensor,
    acc: torch.Tensor,
    groups: torch.Tensor | None = None,
    names: tuple[str, ...] = (),
) -> dict[str, float]:
    """What the paper's quadruped filter (``apps.train_quadruped.quadruped_buffer``, applied as V applies it:
    ``buffer.visited.VisitFilter.passes``) makes of the states of a run, from each state's planar command speed
    [m/s], steps since its episode start and unclipped reward accumulated before it (tensors of one shape):
    ``filter_kept_share`` of the states old enough to be considered, and the mean command speed of those states
    (``command_speed``), of the kept ones and of the dropped ones (NaN where there are none). With ``groups``
    (each state's index into ``names``, e.g. the terrain type under it): ``filter_kept_share_<name>`` per group,
    whether the filter keeps some terrain's states less than others (NaN for a group without such states)."""
    old = steps >= paper_filter().min_steps_since_start
    kept = kept_by_filter(steps, acc)
    dropped = old & ~kept

    def mean(mask: torch.Tensor) -> float:
        return float(speed[mask].mean()) if bool(mask.any()) else float("nan")

    out = {
        "filter_kept_share": int(kept.sum()) / max(int(old.sum()), 1),
        "command_speed": mean(old),
        "command_speed_kept": mean(kept),
        "command_speed_dropped": mean(dropped),
    }
    for g, name in enumerate(names):
        considered = int((old & (groups == g)).sum())
        out[f"filter_kept_share_{name}"] = (
            int((kept & (groups == g)).sum()) / considered if considered else float("nan")
        )
    return out


def selection_figures(
    obs: torch.Tensor,
    planar: torch.Tensor,
    middle: torch.Tensor,
    cfg: ProbeConfig,
    isb_size: int = 256,
    groups: torch.Tensor | None = None,
    names: tuple[str, ...] = (),
) -> dict[str, float]:
    """Where the ``cfg.select`` strategies' picks from V stand: V's observations ``obs`` (M, O) and base positions
    ``planar`` (M, 2) [m]; ``middle`` (2,) the middle of the tiles. ``v_distance_m`` and ``v_distance_p90_m``:
    V's median and 90th percentile distance from the middle; per method ``select_<method>_distance_m`` and
    ``select_<method>_distance_p90_m`` (the same over the pooled picks of ``cfg.select_draws`` selections of
    N = ``isb_size`` states: whether a strategy favours the far states, its tail, that a new episode may take
    off the field) and ``select_<method>_unique_share`` (the share of distinct states among each selection's
    picks). With ``groups`` (each V state's index into ``names``): ``v_share_<name>`` and
    ``select_<method>_share_<name>``, the shares of V and of the pooled picks in every group
    (``buffer.isb.group_share``, as training logs them)."""
    from apps.train_quadruped import quadruped_buffer
    from buffer.isb import group_share, selection_context
    from buffer.strategies import select

    distance = (planar - middle).norm(dim=1)
    m = obs.shape[0]
    nan = float("nan")
    out = {
        "v_states": m,
        "v_distance_m": float(distance.median()) if m else nan,
        "v_distance_p90_m": float(distance.quantile(0.9)) if m else nan,
    }
    if groups is not None:
        shares = group_share(groups, len(names)).tolist()
        out.update({f"v_share_{n}": share for n, share in zip(names, shares, strict=True)})
    for method in cfg.select:
        strategy, _, tag = method.partition("+")
        if m < isb_size:  # the ISB selects once V holds N states
            for figure in ("distance_m", "distance_p90_m", "unique_share", *(f"share_{n}" for n in names)):
                out[f"select_{method}_{figure}"] = nan
            continue
        isb_cfg = dataclasses.replace(
            quadruped_buffer(), kmeans_seeding="random" if tag == "randomseeding" else "kmeans++"
        )
        picks = []
        for draw in range(cfg.select_draws):
            ctx = selection_context(isb_cfg, obs, torch.Generator().manual_seed(cfg.seed + draw))
            picks.append(select(strategy, ctx, isb_size)[0])
        idx = torch.cat(picks)
        out[f"select_{method}_distance_m"] = float(distance[idx].median())
        out[f"select_{method}_distance_p90_m"] = float(distance[idx].quantile(0.9))
        out[f"select_{method}_unique_share"] = sum(p.unique().numel() for p in picks) / idx.numel()
        if groups is not None:
            shares = group_share(groups[idx], len(names)).tolist()
            out.update({f"select_{method}_share_{n}": s for n, s in zip(names, shares, strict=True)})
    return out


def learning_signal(cfg: ProbeConfig, env: QuadrupedEnv | None = None) -> dict[str, float]:
    """``falls`` (episodes ended by a base contact), ``nonfinite`` resets, ``env_steps`` and
    ``rewarded_share`` (steps with reward > 0) and ``knee_contact_share`` (steps with a thigh or shank on
    something: the collision penalty) of a random policy; ``env``: a built env of that config to
    reuse."""
    cfg.validate()
    policy = load_actor(cfg.policy, cfg.device) if cfg.policy is not None else None
    env = env if env is not None else QuadrupedEnv(cfg.env, cfg.num_envs, cfg.device, seed=cfg.seed)
    obs = env.reset()
    gen = torch.Generator(device=env.device).manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # the policy's samples
    falls = torch.zeros((), dtype=torch.int64, device=env.device)
    nonfinite = torch.zeros_like(falls)
    rewarded = torch.zeros_like(falls)
    knee_contact = torch.zeros_like(falls)
    collision = K.REWARD_TERMS.index("collision")
    # the envs whose episode begins at this step: all at the probe's start, then those ended by the last step
    starts = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
    # per step, of every env's state: its command speed, the unclipped reward it earns, whether its episode began
    speeds, unclipped, episode_starts = [], [], []
    observed, planar = [], []  # for --select: what V would hold of every state
    groups = []  # the terrain type under every state (sim.protocol.StateGroups)
    with torch.no_grad():
        for _ in range(cfg.steps):
            speeds.append(env.planar_command().norm(dim=1))
            episode_starts.append(starts)
            state = env.capture()
            groups.append(env.state_groups(state))
            if cfg.select:
                observed.append(obs.clone())
                planar.append(env.positions(state)[:, :2])
            if policy is None:
                noise = torch.randn(env.num_envs, env.num_actions, generator=gen, device=env.device)
                actions = cfg.init_std * noise
            else:
                actions = policy.distribution(obs).sample()
            obs, rewards, dones, _ = env.step(actions)
            falls += (dones & (env.outcome == K.OUTCOME_FALL)).sum()
            nonfinite += (dones & (env.outcome == K.OUTCOME_NONFINITE)).sum()
            rewarded += (rewards > 0).sum()
            knee_contact += (env.reward_terms[:, collision] != 0).sum()
            unclipped.append(env.reward_terms.sum(dim=1))
            starts = dones.clone()
    n = cfg.steps * env.num_envs
    none = torch.zeros(env.num_envs, device=env.device)
    steps, acc = episode_progress(torch.stack(unclipped), torch.stack(episode_starts), none.long(), none)
    out = {
        "env_steps": n,
        "falls": int(falls),
        "nonfinite": int(nonfinite),
        "rewarded_share": int(rewarded) / n,
        "knee_contact_share": int(knee_contact) / n,
        **filter_figures(torch.stack(speeds), steps, acc, torch.stack(groups), env.state_group_names),
    }
    if cfg.select:
        kept = kept_by_filter(steps, acc)
        middle = torch.as_tensor(env.terrain.tiles_middle(), device=env.device)
        kept_obs, kept_planar, kept_groups = (torch.stack(x)[kept] for x in (observed, planar, groups))
        names = env.state_group_names
        out.update(selection_figures(kept_obs, kept_planar, middle, cfg, groups=kept_groups, names=names))
    return out


def main(argv: list[str] | None = None) -> None:
    """The probe's CLI: the learning-signal figures as one JSON line, or a one-line error."""
    cfg = parse_cli(ProbeConfig, argv)
    try:
        print(json.dumps(learning_signal(cfg)))
    except ValueError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
