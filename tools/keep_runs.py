"""A grid's finished runs, as brought back from a GPU machine, into the repository's run files:
``python -m tools.keep_runs grid_runs.tgz docs/data/GRID [--runs cl_s4 ...] [--replace]``.

``tools/gpu/gpu_grid.sh`` brings back ``grid_runs.tgz``: every run's ``config.json`` and ``metrics.jsonl`` under the
grid's folder name. ``docs/data/`` keeps each run as ``<run>/config.json`` and ``<run>/metrics.jsonl.xz`` (compacted:
``tools.compact_runs``; the same metrics give the same bytes; ``apps.report`` reads every form). A run is kept only
when it is whole: its metrics hold every iteration from 1 to the config's ``iterations``, once each, in order. An
unfinished run (a grid stopped at its time limit) is refused with the iteration it reached, so a partial run never
enters a report folder by mistake; a run already kept is refused unless ``--replace``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tarfile
from pathlib import Path

from learn.io import atomic_write_bytes, parse_metrics
from learn.provenance import PROVENANCE
from tools.compact_runs import write_compact

RUN_FILES = ("config.json", "metrics.jsonl")
"""What a kept run must have; its provenance.jsonl (``learn.provenance``) is kept where the archive has it."""


def runs_in(archive: Path) -> dict[str, dict[str, bytes]]:
    """Run name -> {file name: bytes} (``RUN_FILES``, and provenance.jsonl where present) for every run folder in
    the tarball (any depth: the grid's own folder name is dropped)."""
    runs: dict[str, dict[str, bytes]] = {}
    with tarfile.open(archive) as tar:
        for member in tar.getmembers():
            path = Path(member.name)
            if member.isfile() and path.name in (*RUN_FILES, PROVENANCE) and len(path.parts) >= 2:
                runs.setdefault(path.parent.name, {})[path.name] = tar.extractfile(member).read()
    return runs


def check_whole(name: str, files: dict[str, bytes]) -> None:
    """ValueError (one line) unless the run has both files and its metrics cover iterations 1..iterations."""
    missing = set(RUN_FILES) - set(files)
    if missing:
        raise ValueError(f"{name}: no {', '.join(sorted(missing))} in the archive")
    target = json.loads(files["config.json"])["iterations"]
    iterations = [r["iteration"] for r in parse_metrics(files["metrics.jsonl"].decode())]
    if iterations != list(range(1, len(iterations) + 1)):
        raise ValueError(f"{name}: its metrics are not iterations 1, 2, ... in order")
    if len(iterations) != target:
        raise ValueError(f"{name}: unfinished, at iteration {len(iterations)} of {target}")


def keep(archive: Path, dest: Path, names: list[str] | None = None, replace: bool = False) -> list[str]:
    """Write the chosen runs (default: all) of ``archive`` into ``dest``; every check passes before any file is
    written. Returns the names kept."""
    runs = runs_in(archive)
    names = sorted(runs) if names is None else names
    absent = [n for n in names if n not in runs]
    if absent:
        raise ValueError(
            f"not in {archive}: {', '.join(absent)} (it holds {', '.join(sorted(runs)) or 'no run'})"
        )
    for name in names:
        check_whole(name, runs[name])
        if (dest / name).exists() and not replace:
            raise ValueError(f"{dest / name} exists (--replace to overwrite it)")
    for name in names:
        (dest / name).mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(dest / name / "config.json", runs[name]["config.json"])
        write_compact(dest / name, parse_metrics(runs[name]["metrics.jsonl"].decode()))
        if PROVENANCE in runs[name]:
            atomic_write_bytes(dest / name / PROVENANCE, runs[name][PROVENANCE])
        else:
            (dest / name / PROVENANCE).unlink(missing_ok=True)
    return names


def main(argv: list[str] | None = None) -> None:
    """The CLI: the kept runs' names printed, or a one-line error with nothing written."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("archive", type=Path, help="grid_runs.tgz of tools/gpu/gpu_grid.sh")
    parser.add_argument("dest", type=Path, help="the grid's folder under docs/data/")
    parser.add_argument("--runs", nargs="+", help="only these runs (default: every run in the archive)")
    parser.add_argument("--replace", action="store_true", help="overwrite runs already in DEST")
    args = parser.parse_args(argv)
    try:
        if not args.archive.is_file():
            raise ValueError(f"no archive {args.archive}")
        kept = keep(args.archive, args.dest, args.runs, args.replace)
    except (ValueError, tarfile.TarError) as e:
        sys.exit(f"error: {e}")
    print(f"kept {len(kept)} runs in {args.dest}: {', '.join(kept)}")


if __name__ == "__main__":
    main()
