"""Train a drone-racing policy with PPO: ``python -m apps.train_drone --track circle --device cpu``.

Every field of ``DroneTrainConfig`` (and its nested sections) is a flag; ``--help`` lists them. The run directory
``--out`` receives config.json, metrics.jsonl (one JSON object per iteration) and checkpoint.pt.
``--config FILE`` starts from a saved config; ``--resume RUN_DIR`` continues a run from its last checkpoint
(flags given with it override the saved config, e.g. ``--iterations`` to train longer).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from buffer.isb import BufferConfig, InitialStateBuffer, validate_buffer
from learn import distributed
from learn.config import parse_cli, save_config
from learn.ppo import PPOConfig
from learn.runner import CHECKPOINT, PREVIOUS_CHECKPOINT, OnPolicyRunner, RunnerConfig
from sim.drone_env import DroneEnvConfig, DroneRacingEnv, resolve_device
from sim.tracks import get_track


def drone_ppo() -> PPOConfig:
    """PPO settings of agile_flight's racing policy (100 envs x 250 steps; gamma .99, lam .95, clip .2)."""
    return PPOConfig(
        num_steps_per_env=250,
        num_epochs=5,
        num_minibatches=4,
        learning_rate=3e-4,
        entropy_coef=0.0,
        actor_hidden=(128, 128),
        critic_hidden=(256, 256),
        init_std=0.6,
    )


def drone_buffer() -> BufferConfig:
    """The paper's drone setting: only states of episodes that began at the nominal start enter V."""
    return BufferConfig(only_nominal_starts=True)


@dataclass(kw_only=True)
class DroneTrainConfig:
    """Drone-racing training run."""

    device: str = "auto"
    """auto (CUDA when present) | cpu | cuda | cuda:N."""
    num_envs: int = 100
    """Training envs."""
    iterations: int = 2000
    """PPO iterations."""
    seed: int = 0
    track: str = "split_s"
    """Race track: split_s | circle."""
    out: Path = Path("runs/drone")
    """Run directory."""
    resume: Path | None = None
    """Continue the run in this directory from its checkpoint (its config.json supplies the defaults)."""
    num_eval_envs: int = 100
    """Envs of the evaluation from the nominal start."""
    eval_every: int = 100
    """Evaluate every this many iterations (and after the last); 0 disables."""
    save_every: int = 100
    """Checkpoint every this many iterations (and after the last)."""
    progress: bool = True
    rerun: Path | None = None
    """Write a Rerun recording (ISB states and clusters, trajectories, scalars); a relative path goes in --out."""
    rerun_every: int = 10
    """Log the buffer to the recording every this many iterations."""
    env: DroneEnvConfig = field(default_factory=DroneEnvConfig)
    ppo: PPOConfig = field(default_factory=drone_ppo)
    isb: Annotated[BufferConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=drone_buffer)
    """Initial-state buffer (flags without prefix: --buffer, --isb-mode, --isb-prob, ...)."""


def validate(cfg: DroneTrainConfig) -> None:
    """Reject bad settings with a one-line error before anything compiles."""
    if cfg.num_envs <= 0 or cfg.num_eval_envs <= 0:
        raise ValueError(f"env counts must be positive (num_envs={cfg.num_envs}, num_eval_envs={cfg.num_eval_envs})")
    if cfg.iterations <= 0:
        raise ValueError(f"iterations must be positive, got {cfg.iterations}")
    if cfg.ppo.num_minibatches <= 0 or (cfg.num_envs * cfg.ppo.num_steps_per_env) < cfg.ppo.num_minibatches:
        raise ValueError("num_minibatches must be in [1, num_envs * num_steps_per_env]")
    get_track(cfg.track)
    validate_buffer(cfg.isb)
    if cfg.rerun_every <= 0:
        raise ValueError(f"rerun_every must be positive, got {cfg.rerun_every}")
    if cfg.resume is not None and not any((cfg.resume / n).exists() for n in (CHECKPOINT, PREVIOUS_CHECKPOINT)):
        raise ValueError(f"no checkpoint to resume from in {cfg.resume}")
    resolve_device(cfg.device)


def run_drone(cfg: DroneTrainConfig) -> dict[str, float]:
    """Train; under ``torchrun --nproc-per-node K`` each process runs ``num_envs`` envs of its own (see
    learn/distributed.py) and only rank 0 evaluates, logs and checkpoints."""
    validate(cfg)
    rank_info, device = distributed.init_from_env(resolve_device(cfg.device))
    if cfg.resume is not None:
        cfg.out = cfg.resume
    if rank_info.is_main:
        cfg.out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, cfg.out / "config.json")
    env_seed = cfg.seed + 1000 * rank_info.rank  # ranks explore different episodes
    env = DroneRacingEnv(cfg.env, cfg.num_envs, cfg.track, device, seed=env_seed)
    eval_env = None
    if rank_info.is_main:
        eval_env = DroneRacingEnv(cfg.env, cfg.num_eval_envs, cfg.track, device, seed=cfg.seed + 10_000)
    hooks = InitialStateBuffer(cfg.isb, env, cfg.out, seed=env_seed) if cfg.isb.buffer != "none" else None
    runner = OnPolicyRunner(
        env,
        cfg.ppo,
        RunnerConfig(
            iterations=cfg.iterations, eval_every=cfg.eval_every, save_every=cfg.save_every, progress=cfg.progress
        ),
        cfg.out,
        seed=cfg.seed,
        eval_env=eval_env,
        hooks=hooks,
        progress_keys={
            "success": "eval/success_rate", "lap_s": "eval/lap_time", "isb": "buffer/isb_start_fraction",
        },  # fmt: skip
    )
    if cfg.resume is not None:
        used = runner.resume()
        print(f"resumed from {used} at iteration {runner.iteration}", flush=True)
    recorder = None
    if cfg.rerun is not None and rank_info.is_main:
        from buffer.rerun_log import TrainingRecorder

        path = cfg.rerun if cfg.rerun.is_absolute() else cfg.out / cfg.rerun
        recorder = TrainingRecorder(path, env, hooks, runner.storage, every=cfg.rerun_every, seed=cfg.seed)
    try:
        final = runner.learn(on_iteration=recorder.on_iteration if recorder else None)
    finally:
        if recorder is not None:
            recorder.close()
    summary = {k: v for k, v in {**final, **runner.last_eval}.items() if k.startswith(("eval/", "train/"))}
    if rank_info.is_main:
        print("final:", " ".join(f"{k}={v:.4g}" for k, v in summary.items() if v is not None))
    return final


def main(argv: list[str] | None = None) -> None:
    cfg = parse_cli(DroneTrainConfig, argv)
    try:
        run_drone(cfg)
    except ValueError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
