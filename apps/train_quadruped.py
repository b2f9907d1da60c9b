"""Train ANYmal C on legged_gym terrain with PPO: ``python -m apps.train_quadruped`` (the paper's main task).

Every field of ``QuadrupedTrainConfig`` (``tasks/quadruped/task.py``) is a flag (``--help``); ``--config`` /
``--resume`` as in train_drone. The same as ``python -m apps.train --task quadruped``.
"""

from __future__ import annotations

from apps.common import train, train_main
from tasks.quadruped.task import (
    CPU_NUM_ENVS,
    GPU_NUM_ENVS,
    QuadrupedTrainConfig,
    make_envs,
    make_play_env,
    quadruped_buffer,
    quadruped_ppo,
    validation_config,
)
from tasks.quadruped.task import TASK as QUADRUPED

__all__ = [
    "CPU_NUM_ENVS",
    "GPU_NUM_ENVS",
    "QUADRUPED",
    "QuadrupedTrainConfig",
    "main",
    "make_envs",
    "make_play_env",
    "quadruped_buffer",
    "quadruped_ppo",
    "run_quadruped",
    "validation_config",
]


def run_quadruped(cfg: QuadrupedTrainConfig) -> dict[str, float]:
    """Train ANYmal C (see ``apps.common.train``)."""
    return train(cfg, QUADRUPED)


def main(argv: list[str] | None = None) -> None:
    """Train the quadruped task from the command line (``apps.common.train_main``)."""
    train_main(QUADRUPED, argv)


if __name__ == "__main__":
    main()
