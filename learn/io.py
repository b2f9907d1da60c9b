"""Run-directory files written so that a crash never leaves a half-written checkpoint or metrics line."""

from __future__ import annotations

import gzip
import json
import lzma
import os
from pathlib import Path
from typing import Any

import torch


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, then rename over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(path: Path, payload: dict[str, Any], keep_previous: Path | None = None) -> None:
    """torch.save ``payload`` atomically (temp file + rename); the file it replaces is kept as ``keep_previous``.

    ``path`` exists at every instant once written: the old file is hard-linked (copied where links are not
    supported) to ``keep_previous`` before the new one is renamed over it, so a process killed mid-save leaves
    both the newest complete checkpoint and the one before."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    if keep_previous is not None and path.exists():
        _keep_copy(path, Path(keep_previous))
    os.replace(tmp, path)


def _keep_copy(path: Path, keep: Path) -> None:
    """Make ``keep`` the content of ``path`` without ever removing ``path`` (link or copy, then rename)."""
    import shutil

    tmp = keep.with_name(f".{keep.name}.tmp-{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)
    except OSError:  # a filesystem without hard links
        shutil.copyfile(path, tmp)
    os.replace(tmp, keep)


def load_checkpoint(path: Path, map_location: str = "cpu") -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``; a corrupt file raises a one-line ValueError."""
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise ValueError(f"checkpoint {path} is unreadable ({type(e).__name__}: {e})") from None


def write_text(path: Path, text: str) -> None:
    """Atomically replace ``path`` with ``text`` (UTF-8)."""
    atomic_write_bytes(Path(path), text.encode())


def write_json(path: Path, obj: Any) -> None:
    """Atomically replace ``path`` with ``obj`` as indented JSON (non-JSON values as strings)."""
    write_text(path, json.dumps(obj, indent=2, default=str) + "\n")


class MetricsLog:
    """Append-only JSON-lines file, one object per iteration; each line goes out in one write and is flushed."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f = open(self.path, "a", buffering=1)  # noqa: SIM115 -- held open for the whole run

    def write(self, record: dict[str, Any]) -> None:
        self._f.write(json.dumps(record) + "\n")
        self._f.flush()

    def sync(self) -> None:
        os.fsync(self._f.fileno())

    def truncate_after(self, iteration: int) -> None:
        """Rewrite the file as the history up to ``iteration``, atomically: records past it go, and so do earlier
        copies of an iteration that a later record repeats (a run overwritten without --resume before this check
        existed left [1, 2, 3, 4, 1, 2]), and a torn last line."""
        self._f.close()
        keep = history_until(read_metrics(self.path), iteration)
        atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in keep).encode())
        self._f = open(self.path, "a", buffering=1)  # noqa: SIM115 -- held open for the whole run

    def close(self) -> None:
        self._f.close()


def history_until(records: list[dict[str, Any]], iteration: int) -> list[dict[str, Any]]:
    """The last record of each iteration <= ``iteration``, in iteration order: what a run resumed from its checkpoint
    at ``iteration`` logged on the way there."""
    last: dict[int, dict[str, Any]] = {}
    for r in records:
        it = int(r.get("iteration", 0))
        if it <= iteration:
            last[it] = r
    return [last[k] for k in sorted(last)]


PACKED = {".xz": lzma.decompress, ".gz": gzip.decompress}
"""How a finished run's metrics may be packed (docs/data keeps ``.xz``: ``tools.compact_runs``), by suffix."""


def metrics_file(path: Path) -> Path | None:
    """``path`` if it exists, else its packed copy ``path.xz`` or ``path.gz`` (``PACKED``), else None."""
    path = Path(path)
    for candidate in (path, *(path.with_name(path.name + suffix) for suffix in PACKED)):
        if candidate.exists():
            return candidate
    return None


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """All complete records of a metrics file or of its packed copy (a torn last line is ignored)."""
    found = metrics_file(path)
    if found is None:
        return []
    unpack = PACKED.get(found.suffix)
    return parse_metrics(unpack(found.read_bytes()).decode() if unpack else found.read_text())


def parse_metrics(text: str) -> list[dict[str, Any]]:
    """The complete records of a metrics text, one JSON object per line; a torn line (a killed write) is skipped."""
    out = []
    for line in text.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
