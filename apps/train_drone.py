"""Train a drone-racing policy with PPO: ``python -m apps.train_drone --track circle --device cpu``.

Every field of ``DroneTrainConfig`` (and its nested sections) is a flag; ``--help`` lists them. The run directory
``--out`` receives config.json, metrics.jsonl (one JSON object per iteration) and checkpoint.pt.
``--config FILE`` starts from a saved config; ``--resume RUN_DIR`` continues a run from its last checkpoint
(flags given with it override the saved config, e.g. ``--iterations`` to train longer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from apps.common import RunSettings, Task, train, train_main, validate_common
from buffer.isb import BufferConfig
from learn.ppo import PPOConfig
from learn.seeds import eval_seed
from sim.drone.env import DroneEnvConfig, DroneRacingEnv
from sim.drone.tracks import Track, get_track, track_from_json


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
    """Reject bad settings with a one-line error before anything compiles."""
    validate_common(cfg, cfg.num_envs)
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


DRONE = Task(
    name="drone",
    app="apps.train_drone",
    config=DroneTrainConfig,
    env=DroneRacingEnv,
    prepare=prepare,
    make_envs=make_envs,
    make_play_env=make_play_env,
    owns=lambda data: "track" in data,
    progress_keys={
        "success": "eval/success_rate",
        "lap_s": "eval/lap_time",
        "isb": "buffer/isb_start_fraction",
    },
    report_metrics=(
        ("eval/success_rate", "success rate"),
        ("eval/lap_time", "lap time [s]"),
        ("eval/return", "validation return"),
    ),
    training_curves=(("train/episode_length", "training episode length [steps]"),),
    diagnostics=(
        ("train/episode_return", "training return", None),
        ("train/success_rate", "successful episodes", None),
        ("buffer/isb_start_fraction", "ISB starts", None),
    ),
    paper_results={"none": {"eval/success_rate": (0.2, None)}, "cl": {"eval/success_rate": (0.9, None)}},
    paper_note="paper: Split-S, 10 seeds; its success rate is the share of seeds whose policy completes a lap "
    "(Sec. V), ours the share of evaluation envs (the mean over seeds of it); 'seeds completing the lap' "
    "counts ours the paper's way (a seed counts at success >= 0.5).",
    seed_share=("eval/success_rate", "seeds completing the lap"),
    paper_protocol=lambda data: data.get("track") == "split_s" and data.get("track_data") is None,
    final_note="success_rate: the share of validation drones that complete a lap from the start; lap_time: their "
    "mean lap [s], nan when none did; episode_length in 20 ms policy steps",
)


def drone_track(cfg: DroneTrainConfig) -> Track:
    """The run's track: the user track stored in its config, else the built-in or file that ``--track`` names."""
    return track_from_json(cfg.track_data, cfg.track) if cfg.track_data is not None else get_track(cfg.track)


def run_drone(cfg: DroneTrainConfig) -> dict[str, float]:
    """Train a drone-racing policy (see ``apps.common.train``)."""
    return train(cfg, DRONE)


def main(argv: list[str] | None = None) -> None:
    train_main(DRONE, argv)


if __name__ == "__main__":
    main()
