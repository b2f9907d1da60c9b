"""Export a trained policy for deployment: ``python -m apps.export RUN_DIR [--out DIR]``.

Writes DIR/policy.pt (TorchScript) and DIR/policy.onnx (input "obs" (batch, num_obs), output "actions"
(batch, num_actions): drone 18 -> 4, quadruped 235 -> 12): the deterministic actor with its observation
normalisation. DIR defaults to RUN_DIR/export.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from apps.play import load_policy
from learn.config import cli
from learn.export import export_policy


@dataclass(kw_only=True)
class ExportConfig:
    """Export a run's policy: the run directory and where the TorchScript and ONNX files go (default
    RUN_DIR/export)."""

    run_dir: tyro.conf.Positional[Path]
    out: Path | None = None


def main(argv: list[str] | None = None) -> None:
    """The export CLI: the files written, or a one-line error."""
    cfg = cli(ExportConfig, argv)
    out = cfg.out or cfg.run_dir / "export"
    try:
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} is a file: name a folder for policy.pt and policy.onnx")
        task, _, policy = load_policy(cfg.run_dir, "cpu")
        num_obs = task.env.num_obs
    except ValueError as e:
        sys.exit(f"error: {e}")
    try:
        paths = export_policy(policy, num_obs, out)
    except OSError as e:
        sys.exit(f"error: cannot write the export to {out}: {e.strerror or e}")
    for kind, path in paths.items():
        print(f"{kind}: {path}")


if __name__ == "__main__":
    main()
