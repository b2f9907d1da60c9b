"""The learning signal of a quadruped setting, before any training: ``python -m apps.probe_quadruped``.

A random policy (actions ~ N(0, init_std^2), rsl_rl's initial policy) acts for ``--steps`` policy steps; the
probe reports how many episodes end in a fall and the share of steps whose (clipped) reward is > 0 -- with
legged_gym's only-positive rewards that share is all PPO can learn from at the start. Every env setting is a
flag (``--env.actuator pd --env.kd 5``, ``--env.spawn tiles``, ...): settings can be compared on a CPU before
a GPU minute is spent on them.

``--policy RUN_DIR`` acts with a trained quadruped run's policy instead (stochastic actions, as in training). The
probe then also says which states the ISB's reward filter (the paper's: >= 15 steps into the episode, accumulated
unclipped reward >= 0) lets into V and how fast their velocity commands are against the dropped ones': a filter
that prefers slow commands is why an ISB restart draws a new command (``--env.restore-keeps-command``).
"""

from __future__ import annotations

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
    env: QuadrupedEnvConfig = field(default_factory=lambda: QuadrupedEnvConfig(spawn="tiles"))

    def validate(self) -> None:
        if self.num_envs <= 0 or self.steps <= 0 or self.init_std < 0:
            raise ValueError("need num_envs > 0, steps > 0 and init_std >= 0")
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


def filter_figures(speed: torch.Tensor, steps: torch.Tensor, acc: torch.Tensor) -> dict[str, float]:
    """What the paper's quadruped filter (``apps.train_quadruped.quadruped_buffer``, applied as V applies it:
    ``buffer.visited.VisitFilter.passes``) makes of the states of a run, from each state's planar command speed
    [m/s], steps since its episode start and unclipped reward accumulated before it (tensors of one shape):
    ``filter_kept_share`` of the states old enough to be considered, and the mean command speed of those states
    (``command_speed``), of the kept ones and of the dropped ones (NaN where there are none)."""
    from apps.train_quadruped import quadruped_buffer
    from buffer.isb import visit_filter

    f = visit_filter(quadruped_buffer())
    old = steps >= f.min_steps_since_start
    kept = f.passes(steps, acc, torch.ones_like(old))
    dropped = old & ~kept

    def mean(mask: torch.Tensor) -> float:
        return float(speed[mask].mean()) if bool(mask.any()) else float("nan")

    return {
        "filter_kept_share": int(kept.sum()) / max(int(old.sum()), 1),
        "command_speed": mean(old),
        "command_speed_kept": mean(kept),
        "command_speed_dropped": mean(dropped),
    }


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
    with torch.no_grad():
        for _ in range(cfg.steps):
            speeds.append(env.planar_command().norm(dim=1))
            episode_starts.append(starts)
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
    return {
        "env_steps": n,
        "falls": int(falls),
        "nonfinite": int(nonfinite),
        "rewarded_share": int(rewarded) / n,
        "knee_contact_share": int(knee_contact) / n,
        **filter_figures(torch.stack(speeds), steps, acc),
    }


def main(argv: list[str] | None = None) -> None:
    cfg = parse_cli(ProbeConfig, argv)
    try:
        print(json.dumps(learning_signal(cfg)))
    except ValueError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
