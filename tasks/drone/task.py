"""The drone-racing task (a quadrotor through gates, ``sim.drone``): its train config with agile_flight's PPO and
the paper's buffer filter as defaults, validation, and the env factories (``tasks.base.Task``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from buffer.isb import BufferConfig
from learn.ppo import PPOConfig
from learn.seeds import eval_seed
from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.drone.tracks import Track, get_track, track_from_json
from tasks.base import RunSettings, Task
from tasks.drone.info import INFO


def drone_ppo() -> PPOConfig:
    """PPO as agile_flight trains its racing policy (``envtest/python/run_vision_ppo.py`` with the defaults of
    flightmare's rpg_baselines PPO): 100 envs x 250 steps, 10 epochs over the whole batch at a fixed learning rate
    of 3e-4, value loss x 0.5 and not clipped, gradient norm 0.5, ReLU networks 256-256 (policy) and 512-512
    (value), log-std -0.5; gamma .99, lam .95, clip .2, no entropy bonus. The first drone grid (docs/RESULTS.md)
    ran rsl_rl's optimiser instead: adaptive schedule, 5 epochs x 4 minibatches, value x 1 clipped, norm 1, ELU
    128-128 / 256-256."""
    return PPOConfig(
        num_steps_per_env=250,
        num_epochs=10,
        num_minibatches=1,
        learning_rate=3e-4,
        schedule="fixed",
        value_loss_coef=0.5,
        use_clipped_value_loss=False,
        max_grad_norm=0.5,
        entropy_coef=0.0,
        actor_hidden=(256, 256),
        critic_hidden=(512, 512),
        activation="relu",
        init_std=math.exp(-0.5),
    )


def drone_buffer() -> BufferConfig:
    """The paper's drone setting: only states of episodes that began at the nominal start enter V."""
    return BufferConfig(only_nominal_starts=True)


@dataclass(kw_only=True)
class DroneTrainConfig(RunSettings):
    """Drone-racing training run."""

    task: tyro.conf.Suppress[str] = "drone"

    num_envs: int = 100
    """Training envs."""
    track: str = "split_s"
    """Race track: split_s | circle | PATH.json (a user-defined track, format in docs/usage.md)."""
    track_data: tyro.conf.Suppress[dict | None] = None
    """A user track's contents, stored with the run so that play, resume and export need only the run directory."""
    out: Path = Path("runs/drone")
    """Run directory."""
    num_eval_envs: int = 100
    """Envs of the evaluation from the nominal start."""
    env: DroneEnvConfig = field(default_factory=DroneEnvConfig)
    ppo: PPOConfig = field(default_factory=drone_ppo)
    isb: Annotated[BufferConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=drone_buffer)
    """Initial-state buffer (flags without prefix: --buffer, --isb-mode, --isb-prob, ...)."""


def validate(cfg: DroneTrainConfig) -> None:
    """Reject the task's bad settings with a one-line error before anything compiles (the shared ones:
    ``apps.common.validate_common``)."""
    if cfg.num_eval_envs <= 0:
        raise ValueError(f"env counts must be positive (num_eval_envs={cfg.num_eval_envs})")
    drone_track(cfg)
    cfg.env.validate()


def prepare(cfg: DroneTrainConfig, device: str) -> None:
    """Validate; a user track file's contents go into the config (saved with the run)."""
    validate(cfg)
    if cfg.track_data is None and cfg.track.endswith(".json"):
        cfg.track_data = drone_track(cfg).to_json()


def make_envs(cfgs: list[DroneTrainConfig], device: str, seeds: tuple[int, ...], evaluate: bool):
    """The runs' training envs as one env (block k seeded with seeds[k]) and, with ``evaluate``, their evaluation
    envs as another (block k seeded with ``learn.seeds.eval_seed`` of run k's seed; else None)."""
    track = drone_track(cfgs[0])
    env = DroneRacingEnv(cfgs[0].env, cfgs[0].num_envs * len(cfgs), track, device, seed=tuple(seeds))
    if not evaluate:
        return env, None
    eval_seeds = tuple(eval_seed(c.seed) for c in cfgs)
    return env, DroneRacingEnv(cfgs[0].env, cfgs[0].num_eval_envs * len(cfgs), track, device, seed=eval_seeds)


def make_play_env(cfg: DroneTrainConfig, num_envs: int, device: str, seed: int) -> DroneRacingEnv:
    """Envs from the nominal start, as in evaluation."""
    return DroneRacingEnv(cfg.env, num_envs, drone_track(cfg), device, seed=seed)


def drone_track(cfg: DroneTrainConfig) -> Track:
    """The run's track: the user track stored in its config, else the built-in or file that ``--track`` names."""
    return track_from_json(cfg.track_data, cfg.track) if cfg.track_data is not None else get_track(cfg.track)


TASK = Task(
    info=INFO,
    config=DroneTrainConfig,
    env=DroneRacingEnv,
    prepare=prepare,
    make_envs=make_envs,
    make_play_env=make_play_env,
)
