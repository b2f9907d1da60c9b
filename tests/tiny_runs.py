"""What the end-to-end tests of a run directory share: a drone run small enough for the CPU, and the iterations a
run logged."""

from pathlib import Path

from learn.io import read_metrics

ROOT = Path(__file__).resolve().parents[1]
TINY_DRONE = [
    "--device",
    "cpu",
    "--track",
    "circle",
    "--num-envs",
    "4",
    "--ppo.num-steps-per-env",
    "8",
    "--num-eval-envs",
    "4",
    "--save-every",
    "1",
]
"""A drone run of 4 envs x 8 steps on the circle track, checkpointing every iteration (add --eval-every)."""


def iterations(run: Path) -> list[int]:
    """The iterations of a run's metrics records, in the file's order."""
    return [r["iteration"] for r in read_metrics(run / "metrics.jsonl")]


def trained_drone_run(out: Path) -> Path:
    """``out`` holding a drone run of 16 envs x 2 iterations of 30 steps on the circle track (a checkpoint to
    play, export or slim; no evaluation)."""
    from apps.train_drone import DroneTrainConfig, drone_ppo, run_drone

    ppo = drone_ppo()
    ppo.num_steps_per_env = 30
    cfg = DroneTrainConfig(
        device="cpu",
        num_envs=16,
        iterations=2,
        track="circle",
        out=out,
        eval_every=0,
        progress=False,
        ppo=ppo,
    )
    run_drone(cfg)
    return out
