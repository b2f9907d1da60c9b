"""Train any task of the registry: ``python -m apps.train --task quadruped|drone [the task's flags]``.

The same as ``python -m apps.train_quadruped`` / ``python -m apps.train_drone`` (which stay the entry points the
docs name): ``--task`` picks the task (``tasks.TASK_NAMES``), every other flag is the task's own (``python -m
apps.train --task drone --help`` lists them).
"""

from __future__ import annotations

import sys

from apps.common import train_main
from tasks import TASK_NAMES, get_task

USAGE = f"usage: python -m apps.train --task {{{','.join(TASK_NAMES)}}} [the task's flags; --help lists them]"


def split_task(argv: list[str]) -> tuple[str, list[str]]:
    """(task name, the other arguments) of ``argv``; ``--task NAME`` or ``--task=NAME`` anywhere in it."""
    for i, arg in enumerate(argv):
        if arg == "--task":
            if i + 1 >= len(argv):
                raise ValueError("--task needs a task name")
            return argv[i + 1], argv[:i] + argv[i + 2 :]
        if arg.startswith("--task="):
            return arg.split("=", 1)[1], argv[:i] + argv[i + 1 :]
    raise ValueError("--task is required")


def main(argv: list[str] | None = None) -> None:
    """The train CLI: ``--task`` picks the task's config and app; every other flag goes to it."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args in ([], ["-h"], ["--help"]):
        print(USAGE)
        return
    try:
        name, rest = split_task(args)
        task = get_task(name)
    except ValueError as e:
        sys.exit(f"error: {e}\n{USAGE}")
    train_main(task, rest)


if __name__ == "__main__":
    main()
