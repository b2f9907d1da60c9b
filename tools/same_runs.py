"""Whether two grids' runs logged the same numbers: ``python -m tools.same_runs GRID_A GRID_B``.

Every run folder of GRID_A (one with a metrics.jsonl) is compared with GRID_B's of the same name, line by line,
leaving out what differs between equal runs: wall-clock figures (``time/*`` and any key ending in ``_s``).
Prints one line per run and exits 1 when a run differs or is missing (``tools/gpu/gpu_pack_check.sh``: a pack's
interleaved updates against one after another).
"""

from __future__ import annotations

import sys
from pathlib import Path

from learn.io import read_metrics


def numbers(path: Path) -> list[dict]:
    """The metrics records of ``path`` (``learn.io.read_metrics``) without their wall-clock figures."""
    return [
        {k: v for k, v in record.items() if not k.startswith("time/") and not k.endswith("_s")}
        for record in read_metrics(path)
    ]


def compare(a: Path, b: Path) -> dict[str, str]:
    """Run name -> "same" or what differs (the first differing iteration and keys, or a missing run)."""
    out = {}
    for metrics in sorted(a.glob("*/metrics.jsonl")):
        name, other = metrics.parent.name, b / metrics.parent.name / "metrics.jsonl"
        if not other.exists():
            out[name] = f"missing in {b}"
            continue
        ra, rb = numbers(metrics), numbers(other)
        if len(ra) != len(rb):
            out[name] = f"{len(ra)} against {len(rb)} iterations"
            continue
        diff = next(
            (
                (x.get("iteration"), sorted(k for k in x.keys() | y.keys() if x.get(k) != y.get(k)))
                for x, y in zip(ra, rb, strict=True)
                if x != y
            ),
            None,
        )
        out[name] = (
            "same" if diff is None else f"differs from iteration {diff[0]} in {', '.join(diff[1][:5])}"
        )
    return out


def main(argv: list[str]) -> int:
    """The CLI: 0 when every run of GRID_A logged the same numbers as GRID_B's of its name, 1 otherwise, 2 on
    bad arguments."""
    if len(argv) != 2:
        print(__doc__.splitlines()[0], file=sys.stderr)
        return 2
    result = compare(Path(argv[0]), Path(argv[1]))
    for name, verdict in result.items():
        print(f"{name}: {verdict}")
    if not result:
        print(f"no runs in {argv[0]}")
    return 0 if result and all(v == "same" for v in result.values()) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
