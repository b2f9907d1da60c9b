"""The learning signal of a quadruped setting, before any training: ``python -m apps.probe_quadruped``.

A random policy (actions ~ N(0, init_std^2), rsl_rl's initial policy) acts for ``--steps`` policy steps; the
probe reports how many episodes end in a fall and the share of steps whose (clipped) reward is > 0 -- with
legged_gym's only-positive rewards that share is all PPO can learn from at the start. Every env setting is a
flag (``--env.actuator pd --env.kd 5``, ``--env.spawn tiles``, ...): settings can be compared on a CPU before
a GPU minute is spent on them.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field

import torch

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
    seed: int = 0
    device: str = "cpu"
    env: QuadrupedEnvConfig = field(default_factory=lambda: QuadrupedEnvConfig(spawn="tiles"))

    def validate(self) -> None:
        if self.num_envs <= 0 or self.steps <= 0 or self.init_std < 0:
            raise ValueError("need num_envs > 0, steps > 0 and init_std >= 0")
        resolve_device(self.device)
        self.env.validate()


def learning_signal(cfg: ProbeConfig, env: QuadrupedEnv | None = None) -> dict[str, float]:
    """``falls`` (episodes ended by a base contact), ``nonfinite`` resets, ``env_steps`` and
    ``rewarded_share`` (steps with reward > 0) and ``knee_contact_share`` (steps with a thigh or shank on
    something: the collision penalty) of a random policy; ``env``: a built env of that config to
    reuse."""
    cfg.validate()
    env = env if env is not None else QuadrupedEnv(cfg.env, cfg.num_envs, cfg.device, seed=cfg.seed)
    env.reset()
    gen = torch.Generator(device=env.device).manual_seed(cfg.seed)
    falls = torch.zeros((), dtype=torch.int64, device=env.device)
    nonfinite = torch.zeros_like(falls)
    rewarded = torch.zeros_like(falls)
    knee_contact = torch.zeros_like(falls)
    collision = K.REWARD_TERMS.index("collision")
    for _ in range(cfg.steps):
        noise = torch.randn(env.num_envs, env.num_actions, generator=gen, device=env.device)
        actions = cfg.init_std * noise
        _, rewards, dones, _ = env.step(actions)
        falls += (dones & (env.outcome == K.OUTCOME_FALL)).sum()
        nonfinite += (dones & (env.outcome == K.OUTCOME_NONFINITE)).sum()
        rewarded += (rewards > 0).sum()
        knee_contact += (env.reward_terms[:, collision] != 0).sum()
    n = cfg.steps * env.num_envs
    return {
        "env_steps": n,
        "falls": int(falls),
        "nonfinite": int(nonfinite),
        "rewarded_share": int(rewarded) / n,
        "knee_contact_share": int(knee_contact) / n,
    }


def main(argv: list[str] | None = None) -> None:
    cfg = parse_cli(ProbeConfig, argv)
    try:
        print(json.dumps(learning_signal(cfg)))
    except ValueError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
