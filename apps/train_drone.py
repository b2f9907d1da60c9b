"""Train a drone-racing policy with PPO: ``python -m apps.train_drone --track circle --device cpu``.

Every field of ``DroneTrainConfig`` (``tasks/drone/task.py``, and its nested sections) is a flag; ``--help`` lists
them. The run directory ``--out`` receives config.json, metrics.jsonl (one JSON object per iteration) and
checkpoint.pt. ``--config FILE`` starts from a saved config; ``--resume RUN_DIR`` continues a run from its last
checkpoint (flags given with it override the saved config, e.g. ``--iterations`` to train longer). The same as
``python -m apps.train --task drone``.
"""

from __future__ import annotations

from apps.common import train, train_main
from tasks.drone.task import TASK as DRONE
from tasks.drone.task import DroneTrainConfig, drone_buffer, drone_ppo, drone_track, make_play_env

__all__ = [
    "DRONE",
    "DroneTrainConfig",
    "drone_buffer",
    "drone_ppo",
    "drone_track",
    "main",
    "make_play_env",
    "run_drone",
]


def run_drone(cfg: DroneTrainConfig) -> dict[str, float]:
    """Train a drone-racing policy (see ``apps.common.train``)."""
    return train(cfg, DRONE)


def main(argv: list[str] | None = None) -> None:
    """Train the drone task from the command line (``apps.common.train_main``)."""
    train_main(DRONE, argv)


if __name__ == "__main__":
    main()
