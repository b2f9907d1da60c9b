"""A grid's trained policies, small enough to bring back from a GPU machine:
``python -m tools.policies GRID OUT.tgz``.

A run's checkpoint holds, beside its policy, the optimiser, the RNG states and the ISB's visited states (V: ~70 MB
for a quadruped run), so a device call brings back none of them whole. The policy alone (network and observation
normaliser) is ~2 MB for the quadruped. For every run folder of GRID with a readable checkpoint, OUT.tgz (gzipped
tar) holds ``<run>/config.json``, ``<run>/metrics.jsonl`` and ``<run>/checkpoint.pt`` with only the iteration and
the policy, and the marker ``<run>/POLICY_ONLY``. Unpacked here (``tar xzf OUT.tgz -C DIR``), such a folder is a
run for ``apps.play``, ``apps.export`` and ``apps.probe.quadruped --policy``; ``--resume`` refuses it (nothing to
go on from). ``tools/gpu/gpu_grid.sh`` writes it with ``GRID_POLICIES_OUT=1``.
"""

from __future__ import annotations

import argparse
import io
import sys
import tarfile
from pathlib import Path

import torch

from learn.io import atomic_write_bytes
from learn.runner import POLICY_ONLY, load_latest_checkpoint


def slim_checkpoint(run: Path) -> bytes:
    """The run's newest readable checkpoint reduced to its iteration and policy, serialised for torch.load."""
    _, ck = load_latest_checkpoint(run)
    buf = io.BytesIO()
    torch.save({"iteration": ck["iteration"], "policy": ck["policy"], "policy_only": True}, buf)
    return buf.getvalue()


def pack_policies(grid: Path, out: Path) -> list[str]:
    """OUT.tgz of every run under ``grid`` (a folder with config.json and a checkpoint) as the module docstring
    says; returns the runs' names. A run without a readable checkpoint is left out with a note."""
    names, buf = [], io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for cfg in sorted(Path(grid).glob("*/config.json")):
            run = cfg.parent
            try:
                blob = slim_checkpoint(run)
            except ValueError as e:
                print(f"policies: {run.name} left out ({e})", flush=True)
                continue
            files = {"config.json": cfg.read_bytes(), "checkpoint.pt": blob, POLICY_ONLY: b""}
            if (run / "metrics.jsonl").exists():
                files["metrics.jsonl"] = (run / "metrics.jsonl").read_bytes()
            for name, data in files.items():
                info = tarfile.TarInfo(f"{run.name}/{name}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
            names.append(run.name)
    atomic_write_bytes(Path(out), buf.getvalue())
    return names


def main(argv: list[str] | None = None) -> None:
    """The CLI: the grid's policies packed into OUT (a gzipped tar), their count and size printed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("grid", type=Path, help="a grid folder (apps.experiment --out): one folder per run")
    parser.add_argument("out", type=Path, help="the gzipped tar to write")
    args = parser.parse_args(argv)
    if not args.grid.is_dir():
        sys.exit(f"error: {args.grid} is not a folder")
    names = pack_policies(args.grid, args.out)
    size = args.out.stat().st_size
    print(f"policies: {len(names)} runs ({', '.join(names) or 'none'}) in {args.out}, {size / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
