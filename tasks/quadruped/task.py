"""The quadruped task (ANYmal C on legged_gym's terrain, ``sim.quadruped``): its train config with the paper's
1024 robots, rsl_rl's PPO and the paper's buffer filters as defaults, validation, and the env factories
(``tasks.base.Task``). Training robots start in the middle of the whole terrain (the paper's setting); validation
every ``--eval-every`` iterations starts ``--eval-envs-per-tile`` robots at the centre of every tile and reports
the mean episode reward Overall (``eval/return``), Easy (tiles of difficulty < 0.5: ``eval/return_easy``) and Hard
(difficulty >= 0.5: ``eval/return_hard``), as in the paper's Table I, plus one figure per terrain type."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from buffer.isb import BufferConfig
from learn.ppo import PPOConfig
from learn.seeds import eval_seed
from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig
from sim.quadruped.terrain import generate_terrain
from tasks.base import RunSettings, Task
from tasks.quadruped.info import INFO

GPU_NUM_ENVS, CPU_NUM_ENVS = 1024, 16


def quadruped_ppo() -> PPOConfig:
    """rsl_rl's PPO defaults (legged_gym's ANYmal-C rough runner); no observation normalisation, as the rsl_rl of
    the paper's era runs it (legged_gym scales the observations itself)."""
    return PPOConfig(normalize_obs=False)


def quadruped_buffer() -> BufferConfig:
    """The paper's quadruped filters: states >= 15 steps into their episode with accumulated reward >= 0."""
    return BufferConfig(min_steps_since_start=15, min_accumulated_reward=0.0)


@dataclass(kw_only=True)
class QuadrupedTrainConfig(RunSettings):
    """Quadruped locomotion training run (defaults: the paper's 1024 envs x 2000 iterations on a GPU)."""

    task: tyro.conf.Suppress[str] = "quadruped"

    num_envs: int | None = None
    """Training envs (default 1024 on CUDA, 16 on CPU)."""
    out: Path = Path("runs/quadruped")
    """Run directory."""
    eval_envs_per_tile: int | None = None
    """Validation robots started at the centre of each tile (default 4 on CUDA, 1 on CPU)."""
    eval_episode_s: float | None = None
    """Length of a validation episode [s] (default: the training episode length)."""
    env: QuadrupedEnvConfig = field(default_factory=QuadrupedEnvConfig)
    ppo: PPOConfig = field(default_factory=quadruped_ppo)
    """rsl_rl's PPO defaults (legged_gym's ANYmal-C rough runner) without observation normalisation."""
    isb: Annotated[BufferConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=quadruped_buffer)
    """Initial-state buffer (flags without prefix: --buffer, --isb-mode, --isb-prob, ...)."""


def resolve_num_envs(cfg: QuadrupedTrainConfig, device: str) -> int:
    """The explicit --num-envs, else 1024 on CUDA / 16 on CPU (with a note)."""
    if cfg.num_envs is not None:
        return cfg.num_envs
    if device.startswith("cuda"):
        return GPU_NUM_ENVS
    print(
        f"note: no CUDA device, training {CPU_NUM_ENVS} envs on the CPU (the paper uses {GPU_NUM_ENVS}); "
        "pass --num-envs to change",
        flush=True,
    )
    return CPU_NUM_ENVS


def resolve_eval_envs_per_tile(cfg: QuadrupedTrainConfig, device: str) -> int:
    """Validation robots per tile: the configured count, else 4 on a GPU and 1 on the CPU."""
    if cfg.eval_envs_per_tile is not None:
        return cfg.eval_envs_per_tile
    return 4 if device.startswith("cuda") else 1


def prepare(cfg: QuadrupedTrainConfig, device: str) -> None:
    """Fill the env counts the device decides, then validate."""
    cfg.num_envs = resolve_num_envs(cfg, device)
    cfg.eval_envs_per_tile = resolve_eval_envs_per_tile(cfg, device)
    validate(cfg)


def validate(cfg: QuadrupedTrainConfig) -> None:
    """Reject the task's bad settings with a one-line error before anything compiles (env counts resolved; the
    shared ones: ``apps.common.validate_common``)."""
    if cfg.eval_envs_per_tile <= 0:
        raise ValueError(f"eval_envs_per_tile must be positive, got {cfg.eval_envs_per_tile}")
    if cfg.eval_episode_s is not None and cfg.eval_episode_s <= 0:
        raise ValueError(f"eval_episode_s must be positive, got {cfg.eval_episode_s}")
    cfg.env.validate()


def validation_config(cfg: QuadrupedTrainConfig) -> QuadrupedEnvConfig:
    """The training task with robots at the tile centres (and the validation episode length); every validation
    episode starts at time 0."""
    length = cfg.eval_episode_s if cfg.eval_episode_s is not None else cfg.env.episode_length_s
    return dataclasses.replace(
        cfg.env, spawn="validation", episode_length_s=length, random_initial_episode_length=False
    )


def make_envs(cfgs: list[QuadrupedTrainConfig], device: str, seeds: tuple[int, ...], evaluate: bool):
    """The runs' training robots as one env (block k drawn with seeds[k]) and, with ``evaluate``, their
    validation robots as another (block k drawn with ``learn.seeds.eval_seed`` of run k's seed; else None), all
    on one terrain."""
    terrain = generate_terrain(cfgs[0].env.terrain)
    n = cfgs[0].num_envs * len(cfgs)
    env = QuadrupedEnv(cfgs[0].env, n, device, seed=tuple(seeds), terrain=terrain)
    if not evaluate:
        return env, None
    per_run = cfgs[0].eval_envs_per_tile * terrain.num_tiles
    eval_seeds = tuple(eval_seed(c.seed) for c in cfgs)
    return env, QuadrupedEnv(
        validation_config(cfgs[0]), per_run * len(cfgs), device, seed=eval_seeds, terrain=terrain
    )


def make_play_env(cfg: QuadrupedTrainConfig, num_envs: int, device: str, seed: int) -> QuadrupedEnv:
    """Robots at the tile centres, as in validation."""
    return QuadrupedEnv(validation_config(cfg), num_envs, device, seed=seed)


TASK = Task(
    info=INFO,
    config=QuadrupedTrainConfig,
    env=QuadrupedEnv,
    prepare=prepare,
    make_envs=make_envs,
    make_play_env=make_play_env,
)
