"""The task registry: each task's ``TaskInfo`` (plain data, no simulator) and, on demand, its ``Task`` (config and
env factories, importing its simulator). Used by train, play, export, experiment, report and the benches.

A task lives in ``tasks/<name>/``: ``info.py`` (``INFO``: name, CLI, report metadata) and ``task.py`` (``TASK``:
the train config with the paper's values as defaults, validation, env factories). ``docs/adding_a_task.md`` says
how to add one."""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from tasks.base import Task, TaskInfo
from tasks.drone.info import INFO as DRONE_INFO
from tasks.quadruped.info import INFO as QUADRUPED_INFO

INFOS: dict[str, TaskInfo] = {info.name: info for info in (DRONE_INFO, QUADRUPED_INFO)}
TASK_NAMES: tuple[str, ...] = tuple(INFOS)


def _checked(name: str) -> str:
    if name not in INFOS:
        raise ValueError(f"task must be one of {', '.join(TASK_NAMES)}, got {name!r}")
    return name


def get_task(name: str) -> Task:
    """The task called ``name`` (imports its simulator); a one-line ValueError naming the known ones otherwise."""
    return importlib.import_module(f"tasks.{_checked(name)}.task").TASK


def read_run_config(run_dir: Path) -> dict:
    """A run's config.json as a dict; a one-line ValueError when it cannot be read."""
    path = Path(run_dir) / "config.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read {path}: {e}") from None


def info_of_run(run_dir: Path) -> TaskInfo:
    """The task of a run directory, from the ``task`` its config.json names (older runs: the task whose ``owns``
    recognises the config)."""
    data = read_run_config(run_dir)
    if "task" in data:
        return INFOS[_checked(data["task"])]
    return next(info for info in INFOS.values() if info.owns(data))


def task_of_run(run_dir: Path) -> Task:
    """``info_of_run``'s task, whole (imports its simulator)."""
    return get_task(info_of_run(run_dir).name)
