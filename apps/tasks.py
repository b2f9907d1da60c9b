"""The task registry: one ``apps.common.Task`` per task, used by train, play, export, experiment and report."""

from __future__ import annotations

import json
from pathlib import Path

from apps.common import Task
from apps.train_drone import DRONE
from apps.train_quadruped import QUADRUPED

TASKS: dict[str, Task] = {task.name: task for task in (DRONE, QUADRUPED)}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


def get_task(name: str) -> Task:
    """The task called ``name``; a one-line ValueError naming the known ones otherwise."""
    if name not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASK_NAMES)}, got {name!r}")
    return TASKS[name]


def task_of_run(run_dir: Path) -> Task:
    """The task whose app wrote the run directory (read from its config.json)."""
    path = Path(run_dir) / "config.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read {path}: {e}") from None
    return next(task for task in TASKS.values() if task.owns(data))
