"""Run metrics as docs/data keeps them, small: ``python -m tools.compact_runs docs/data/GRID [...]``.

Each run folder's metrics.jsonl (or .jsonl.gz) is rewritten as metrics.jsonl.xz: the validation figures
(``eval/*``, what the tables and p-values are computed from) exactly, every other float (training curves, losses,
timings, the buffer's figures) at ``DIGITS`` significant digits, integers and nulls as they are, then xz without a
timestamp, so the same records give the same bytes. The digits dropped are float32 noise; they cut docs/data from
30 MB to 9 (issue 48). A report's tables of validation figures come out the same; a window's mean of a training
figure, printed at 3 significant digits, may move in its last digit. The full-precision files stay in the history
(``git log -- docs/data/GRID``).
"""

from __future__ import annotations

import argparse
import json
import lzma
import sys
from pathlib import Path

from learn.io import PACKED, atomic_write_bytes, metrics_file, read_metrics

DIGITS = 4
"""Significant digits of a compacted float (training curves, losses, timings, buffer figures; not ``eval/*``)."""
COMPACT = "metrics.jsonl.xz"


def rounded(key: str, value):
    """``value`` at ``DIGITS`` significant digits: a float of any key but a validation figure's (``eval/*``)."""
    if not isinstance(value, float) or key.startswith("eval/"):
        return value
    return float(f"{value:.{DIGITS}g}")


def compact_metrics(records: list[dict]) -> bytes:
    """The xz bytes of metrics records, one JSON line each, every float rounded (``rounded``)."""
    lines = [json.dumps({k: rounded(k, v) for k, v in r.items()}) + "\n" for r in records]
    return lzma.compress("".join(lines).encode(), preset=9 | lzma.PRESET_EXTREME)


def write_compact(run: Path, records: list[dict]) -> int:
    """``records`` as ``run``'s metrics.jsonl.xz, then every other form of its metrics removed (``learn.io.PACKED``:
    ``metrics_file`` would read a plain or .gz copy before the .xz); the bytes written."""
    packed = compact_metrics(records)
    atomic_write_bytes(run / COMPACT, packed)
    for suffix in ("", *PACKED):
        if f"metrics.jsonl{suffix}" != COMPACT:
            (run / f"metrics.jsonl{suffix}").unlink(missing_ok=True)
    return len(packed)


def compact_run(run: Path) -> tuple[int, int]:
    """Rewrite ``run``'s metrics as metrics.jsonl.xz (``write_compact``): (bytes before, bytes after). A ValueError
    when the run has no metrics."""
    found = metrics_file(run / "metrics.jsonl")
    if found is None:
        raise ValueError(f"{run}: no metrics.jsonl[.gz|.xz]")
    before = found.stat().st_size
    return before, write_compact(run, read_metrics(run / "metrics.jsonl"))


def runs_under(folder: Path) -> list[Path]:
    """The run folders (a config.json beside metrics) directly under ``folder``, sorted."""
    return sorted(
        p for p in folder.iterdir() if (p / "config.json").exists() and metrics_file(p / "metrics.jsonl")
    )


def main(argv: list[str] | None = None) -> None:
    """The CLI: every run of the given grid folders compacted, the sizes before and after printed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", type=Path, nargs="+", help="grid folders under docs/data/")
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.folders if not f.is_dir()]
    if missing:
        sys.exit(f"error: not a folder: {', '.join(missing)}")
    for folder in args.folders:
        sizes = [compact_run(run) for run in runs_under(folder)]
        before, after = (sum(s[i] for s in sizes) / 2**20 for i in (0, 1))
        print(f"{folder}: {len(sizes)} runs, {before:.2f} MiB -> {after:.2f} MiB")


if __name__ == "__main__":
    main()
