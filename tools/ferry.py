"""Carry a grid's unfinished runs from one GPU machine to the next, so that a run (a quadruped pack's ISB
checkpoints are ~70 MB each) need not finish within one session. A device call brings back at most 8 files of
16 MiB (64 MiB together) and carries 64 MiB in all, the working tree included, so the runs travel as numbered
parts of an uncompressed tar (float32 checkpoints hardly compress, and Python's xz packs ~5 MB/s):

1. on the device, at the end of a call (``tools/gpu/gpu_grid.sh`` with ``GRID_FERRY_OUT=1`` does it):
   ``python -m tools.ferry out GRID $OUT`` packs every unfinished run of GRID (its config.json,
   metrics.jsonl, provenance.jsonl, train.log and checkpoint.pt; not checkpoint.prev.pt) into one tar, cut into parts
   ``ferry_<digest>_<i>of<n>.tar``, and copies to $OUT as many parts not yet sent as the call can still bring
   back beside what $OUT holds (8 files, 64 MiB). Repeat in short calls for the rest (the parts are kept in
   /tmp/gpu/ferry while the grid is unchanged; ``--resend 3 4`` sends parts again).
2. here: ``python -m tools.ferry sort FILES_AT... --into .gpu/ferry`` puts the parts into carry folders
   .gpu/ferry/f0, f1, ... of ``--per-folder`` parts each (one device call each), and says which calls to make.
3. on the next machine, one call per folder: ``mkdir -p /tmp/gpu/ferry_in && cp .gpu/ferry/fK/* /tmp/gpu/ferry_in/``;
   then ``python -m tools.ferry in GRID /tmp/gpu/ferry_in`` (``GRID_FERRY_IN=DIR`` in gpu_grid.sh) checks that
   every part is there and that they join to the packed digest, and unpacks the runs into GRID; a run folder
   there that logged a later iteration (a warm machine's own) is kept.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import re
import shutil
import sys
import tarfile
from pathlib import Path

from learn.io import parse_metrics

RUN_FILES = ("config.json", "metrics.jsonl", "provenance.jsonl", "train.log", "checkpoint.pt")
PART = re.compile(r"ferry_([0-9a-f]{16})_(\d+)of(\d+)\.tar$")
SENT = "sent.json"
CALL_FILES, CALL_BYTES = 8, 64 * 2**20
"""What one device call brings back from $OUT."""


def logged_iteration(text: str) -> int:
    """The last iteration a metrics.jsonl text logged (0 if none; ``learn.io.parse_metrics`` skips a torn line)."""
    return max((int(r["iteration"]) for r in parse_metrics(text) if "iteration" in r), default=0)


def last_iteration(run: Path) -> int:
    """The last iteration run/metrics.jsonl logged (0 if none)."""
    path = run / "metrics.jsonl"
    return logged_iteration(path.read_text()) if path.exists() else 0


def unfinished_runs(grid: Path) -> list[Path]:
    """Run folders of ``grid`` with a checkpoint and fewer logged iterations than their config asks for."""
    runs = []
    for config in sorted(grid.glob("*/config.json")):
        run = config.parent
        target = int(json.loads(config.read_text())["iterations"])
        if (run / "checkpoint.pt").exists() and last_iteration(run) < target:
            runs.append(run)
    return runs


def pack_runs(runs: list[Path], grid: Path, part_bytes: int, into: Path) -> list[Path]:
    """The runs' files as one tar (paths relative to ``grid``), cut into parts in ``into``; returns them."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for run in runs:
            for name in RUN_FILES:
                if (run / name).exists():
                    tar.add(run / name, arcname=str((run / name).relative_to(grid)))
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()[:16]
    n = max(1, -(-len(data) // part_bytes))
    into.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(n):
        part = into / f"ferry_{digest}_{i + 1:02d}of{n:02d}.tar"
        part.write_bytes(data[i * part_bytes : (i + 1) * part_bytes])
        parts.append(part)
    return parts


def room_in(dest: Path, part_bytes: int, max_files: int = CALL_FILES, max_bytes: int = CALL_BYTES) -> int:
    """How many parts of ``part_bytes`` a call can still bring back beside the files ``dest`` holds."""
    held = [f for f in dest.rglob("*") if f.is_file()] if dest.exists() else []
    return max(0, min(max_files - len(held), (max_bytes - sum(f.stat().st_size for f in held)) // part_bytes))


def ferry_out(
    grid: Path,
    dest: Path,
    part_bytes: int,
    work: Path,
    max_files: int = CALL_FILES,
    max_bytes: int = CALL_BYTES,
    resend: tuple[int, ...] = (),
) -> list[Path]:
    """Copy to ``dest`` the next parts of the grid's unfinished runs not yet sent (parts ``resend`` again), as
    many as fit beside what ``dest`` holds (``room_in``). The parts are built once per state of the runs (their
    checkpoints' times, their last logged iterations) and kept in ``work``."""
    runs = unfinished_runs(grid)
    if not runs:
        print("ferry: no unfinished run to carry")
        return []
    state = {
        str(r / "checkpoint.pt"): [(r / "checkpoint.pt").stat().st_mtime_ns, last_iteration(r)] for r in runs
    }
    record = work / SENT
    sent = json.loads(record.read_text()) if record.exists() else {}
    if sent.get("state") != state:
        shutil.rmtree(work, ignore_errors=True)
        parts = pack_runs(runs, grid, part_bytes, work)
        sent = {"state": state, "parts": [p.name for p in parts], "sent": []}
    again = [name for name in sent["parts"] if int(PART.search(name).group(2)) in resend]
    todo = (again + [name for name in sent["parts"] if name not in sent["sent"] and name not in again])[
        : room_in(dest, part_bytes, max_files, max_bytes)
    ]
    dest.mkdir(parents=True, exist_ok=True)
    for name in todo:
        shutil.copy(work / name, dest / name)
    sent["sent"] += [name for name in todo if name not in sent["sent"]]
    record.write_text(json.dumps(sent))
    left = len(sent["parts"]) - len(sent["sent"])
    print(
        f"ferry: {', '.join(r.name for r in runs)} in {len(sent['parts'])} parts; {len(todo)} sent now, {left} left"
    )
    return [dest / name for name in todo]


def find_parts(dirs: list[Path]) -> dict[str, dict[int, Path]]:
    """digest -> {part number: path} over the files in ``dirs``."""
    found: dict[str, dict[int, Path]] = {}
    for d in dirs:
        for path in sorted(Path(d).glob("ferry_*.tar")):
            m = PART.search(path.name)
            if m:
                found.setdefault(m.group(1), {})[int(m.group(2))] = path
    return found


def complete_set(dirs: list[Path]) -> tuple[str, list[Path]]:
    """The one complete, in-order set of parts in ``dirs``; ValueError naming what is missing."""
    found = find_parts(dirs)
    if not found:
        raise ValueError(f"no ferry parts in {', '.join(map(str, dirs))}")
    if len(found) > 1:
        raise ValueError(f"parts of {len(found)} different packings ({', '.join(sorted(found))}); keep one")
    digest, parts = next(iter(found.items()))
    total = int(PART.search(next(iter(parts.values())).name).group(3))
    missing = [i for i in range(1, total + 1) if i not in parts]
    if missing:
        raise ValueError(f"ferry {digest}: parts {missing} of {total} missing")
    return digest, [parts[i] for i in range(1, total + 1)]


def ferry_in(grid: Path, dirs: list[Path]) -> list[str]:
    """Join and check the parts, then unpack the runs into ``grid``; a run already there with a checkpoint at a
    later iteration (a warm machine's own) is kept. Returns the names of the runs unpacked."""
    digest, parts = complete_set(dirs)
    data = b"".join(p.read_bytes() for p in parts)
    if hashlib.sha256(data).hexdigest()[:16] != digest:
        raise ValueError(f"ferry {digest}: the parts do not join to what was packed")
    unpacked = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        members = tar.getmembers()
        for run in sorted({Path(m.name).parts[0] for m in members}):
            local = grid / run
            carried = [m for m in members if Path(m.name).parts[0] == run]
            metrics = next((m for m in carried if Path(m.name).name == "metrics.jsonl"), None)
            theirs = logged_iteration(tar.extractfile(metrics).read().decode()) if metrics is not None else 0
            if (local / "checkpoint.pt").exists() and last_iteration(local) >= theirs:
                print(f"ferry: {run} kept (here at iteration {last_iteration(local)}, carried {theirs})")
                continue
            tar.extractall(grid, members=carried, filter="data")
            unpacked.append(run)
            print(f"ferry: {run} unpacked at iteration {theirs}")
    return unpacked


def sort_parts(sources: list[Path], into: Path, per_folder: int) -> list[Path]:
    """The brought-back parts into carry folders into/f0, f1, ... of ``per_folder`` parts each (emptied first)."""
    _, parts = complete_set(sources)
    shutil.rmtree(into, ignore_errors=True)
    folders = []
    for k in range(0, len(parts), per_folder):
        folder = into / f"f{k // per_folder}"
        folder.mkdir(parents=True)
        for p in parts[k : k + per_folder]:
            shutil.copy(p, folder / p.name)
        folders.append(folder)
    return folders


def main(argv: list[str] | None = None) -> None:
    """The ferry's CLI: ``out`` packs the next parts of unfinished runs on the device, ``sort`` puts the
    brought-back parts into carry folders here, ``in`` joins them into the grid on the next device."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    out = sub.add_parser("out", help="on the device: the next parts of the unfinished runs into DEST")
    out.add_argument("grid", type=Path)
    out.add_argument("dest", type=Path)
    out.add_argument(
        "--part-mib", type=float, default=15.0, help="part size [MiB] (a call brings back 16 MiB files)"
    )
    out.add_argument("--work", type=Path, default=Path("/tmp/gpu/ferry"))
    out.add_argument("--resend", type=int, nargs="*", default=[], help="part numbers to send again")
    srt = sub.add_parser("sort", help="here: the brought-back parts into carry folders")
    srt.add_argument("sources", type=Path, nargs="+")
    srt.add_argument("--into", type=Path, default=Path(".gpu/ferry"))
    srt.add_argument(
        "--per-folder", type=int, default=3, help="parts per device call (3 x 15 MiB beside the tree)"
    )
    inn = sub.add_parser("in", help="on the next device: join the carried parts into GRID")
    inn.add_argument("grid", type=Path)
    inn.add_argument("sources", type=Path, nargs="+")
    args = parser.parse_args(argv)
    try:
        if args.cmd == "out":
            if not 0 < args.part_mib <= 16:
                raise ValueError("need 0 < --part-mib <= 16 (a call brings back files of up to 16 MiB)")
            ferry_out(args.grid, args.dest, int(args.part_mib * 2**20), args.work, resend=tuple(args.resend))
        elif args.cmd == "sort":
            for folder in sort_parts(args.sources, args.into, args.per_folder):
                print(f'carry ["{folder}"]: mkdir -p /tmp/gpu/ferry_in && cp {folder}/* /tmp/gpu/ferry_in/')
        else:
            ferry_in(args.grid, args.sources)
    except ValueError as e:
        sys.exit(f"error: {e}")


if __name__ == "__main__":
    main()
