"""Open a run's Rerun recording in the viewer: ``python -m apps.view_clusters RUN_DIR``.

Finds RUN_DIR/*.rrd (the newest if several) and starts ``rerun FILE`` (rerun-sdk ships the viewer). With
``--print-path`` it only prints the file, e.g. to copy it to a machine with a display.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from learn.config import cli


@dataclass(kw_only=True)
class ViewConfig:
    """Open a run's recording: the run directory, or only print the recording's path."""

    run_dir: tyro.conf.Positional[Path]
    print_path: bool = False
    """Print the recording's path instead of opening the viewer."""


def find_recording(run_dir: Path) -> Path:
    """The run's training recording: the ``--rerun`` its config.json names, else the newest .rrd in the folder (a
    play recording there, e.g. ``play.rrd``, is not the training's when the config names another)."""
    import json

    run_dir = Path(run_dir)
    try:
        named = json.loads((run_dir / "config.json").read_text()).get("rerun")
    except (OSError, json.JSONDecodeError):
        named = None
    if named:
        path = Path(named) if Path(named).is_absolute() else run_dir / named
        if path.exists():
            return path
    files = sorted(run_dir.glob("*.rrd"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise ValueError(f"no .rrd recording in {run_dir} (train with --rerun NAME.rrd)")
    return files[-1]


def main(argv: list[str] | None = None) -> None:
    """The viewer CLI: starts ``rerun`` on the run's newest recording, or prints its path, or a one-line
    error."""
    cfg = cli(ViewConfig, argv)
    try:
        path = find_recording(cfg.run_dir)
    except ValueError as e:
        sys.exit(f"error: {e}")
    if cfg.print_path:
        print(path)
        return
    sys.exit(subprocess.call([sys.executable, "-m", "rerun", str(path)]))


if __name__ == "__main__":
    main()
