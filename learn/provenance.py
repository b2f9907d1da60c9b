"""Where and with what a run was trained: one record per start of the run in RUN/provenance.jsonl.

A run may start on one machine and resume on another (a grid ferried between GPU leases), so every start appends
its own record: the time, the code's git commit (and whether the tree had uncommitted changes), the device and
its card's name, the host, the process's command line and the versions of the libraries that shape the numbers.
Where the code is no git checkout (a copy of the tree on a GPU machine), the commit comes from ``WARP_ISB_COMMIT``
if set.
``apps.report`` names the cards and commits of every grid it reads.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

PROVENANCE = "provenance.jsonl"
COMMIT_ENV = "WARP_ISB_COMMIT"
"""The commit to record where the code is no git checkout (set by whoever copied the tree)."""
LIBRARIES = ("torch", "warp-lang", "newton", "mujoco-warp", "numpy")
ROOT = Path(__file__).resolve().parents[1]


def git_state(root: Path = ROOT) -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout at ``root``: the HEAD commit and whether tracked files differ from it;
    (``WARP_ISB_COMMIT`` or None, None) where git or the checkout is missing."""
    try:
        commit = _git(root, "rev-parse", "HEAD")
        return commit, bool(_git(root, "status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return os.environ.get(COMMIT_ENV) or None, None


def _git(root: Path, *args: str) -> str:
    """git's output for ``args`` in ``root``; CalledProcessError (a SubprocessError) where git fails there."""
    done = subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
    )
    return done.stdout.strip()


def card_name(device: str) -> str:
    """The CUDA card's name for a ``cuda`` device, else the CPU's (``platform.processor``, or ``cpu``)."""
    if device.startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    return platform.processor() or "cpu"


def versions() -> dict[str, str]:
    """The installed versions of ``LIBRARIES`` (those present) and Python's."""
    found = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return found


def start_record(device: str, argv: list[str] | None = None) -> dict[str, Any]:
    """This start's record: time (UTC), commit, dirty, device, card, host, command line, versions."""
    commit, dirty = git_state()
    return {
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "dirty": dirty,
        "device": device,
        "card": card_name(device),
        "host": platform.node(),
        "argv": list(sys.argv if argv is None else argv),
        "versions": versions(),
    }


def append_start(run_dir: Path, record: dict[str, Any]) -> None:
    """Append ``record`` as one line to RUN/provenance.jsonl, on disk before it returns (the JSON-lines log of
    ``learn.io.MetricsLog``: a torn line is skipped on read)."""
    from learn.io import MetricsLog

    log = MetricsLog(Path(run_dir) / PROVENANCE)
    try:
        log.write(record)
        log.sync()
    finally:
        log.close()


def read_starts(run_dir: Path) -> list[dict[str, Any]]:
    """The run's start records, oldest first ([] for a run from before provenance was recorded)."""
    from learn.io import read_metrics

    return read_metrics(Path(run_dir) / PROVENANCE)
