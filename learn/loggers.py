"""Where a run's per-iteration records go: metrics.jsonl always, TensorBoard event files or Weights & Biases on
request (``--logger tensorboard`` / ``--logger wandb``), behind the one small interface the runner calls.

A record is one flat dict per iteration (``iteration``, ``env_steps``, ``train/...``, ``loss/...``, ``eval/...``);
every logger receives the same records, so a TensorBoard curve and the metrics.jsonl column are the same numbers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal, Protocol, get_args

from learn.io import MetricsLog

LoggerName = Literal["jsonl", "tensorboard", "wandb"]
LOGGERS: tuple[str, ...] = get_args(LoggerName)
TENSORBOARD_DIR = "tensorboard"


def check_logger(name: str) -> None:
    """A one-line ValueError, before any work, for an unknown logger or one whose package (named like the logger)
    is not installed."""
    import importlib.util

    if name not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {name!r}")
    if name != "jsonl" and importlib.util.find_spec(name) is None:
        raise ValueError(f"--logger {name} needs the {name} package: pip install {name}")


class Logger(Protocol):
    """Where a run's per-iteration records go besides metrics.jsonl: TensorBoard or Weights & Biases."""

    def write(self, record: dict[str, Any]) -> None:
        """Log one iteration's record (its ``iteration`` is the step)."""
        ...

    def sync(self) -> None:
        """Make everything written so far durable (called before every checkpoint)."""
        ...

    def close(self) -> None: ...


def scalars(record: dict[str, Any]) -> dict[str, float]:
    """The record's finite numbers except the step itself (what a curve can show)."""
    out = {}
    for key, value in record.items():
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if key != "iteration" and number and math.isfinite(value):
            out[key] = float(value)
    return out


class TensorBoardLogger:
    """Event files under ``RUN/tensorboard`` (``tensorboard --logdir RUN``), one scalar per record key, the
    iteration as step. On resume from iteration k, events past k that an earlier process wrote are purged,
    like the metrics.jsonl records past k. Needs the tensorboard package (``check_logger``)."""

    def __init__(self, run_dir: Path, resume_iteration: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        purge = None if resume_iteration is None else resume_iteration + 1
        self.writer = SummaryWriter(log_dir=str(Path(run_dir) / TENSORBOARD_DIR), purge_step=purge)

    def write(self, record: dict[str, Any]) -> None:
        step = int(record["iteration"])
        for key, value in scalars(record).items():
            self.writer.add_scalar(key, value, global_step=step)

    def sync(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class WandbLogger:
    """A W&B run named after the run directory (resumed under the same id), the config attached. Needs the wandb
    package (``check_logger``)."""

    def __init__(self, run_dir: Path, config: dict[str, Any] | None, project: str):
        import wandb

        run_dir = Path(run_dir)
        self.run = wandb.init(
            project=project,
            name=run_dir.name,
            id=_wandb_id(run_dir),
            resume="allow",
            dir=str(run_dir),
            config=config,
        )

    def write(self, record: dict[str, Any]) -> None:
        self.run.log(scalars(record), step=int(record["iteration"]))

    def sync(self) -> None: ...

    def close(self) -> None:
        self.run.finish()


def _wandb_id(run_dir: Path) -> str:
    """A stable W&B run id per run directory (kept in RUN/wandb_id), so a resumed run continues its curves."""
    path = run_dir / "wandb_id"
    if path.exists():
        return path.read_text().strip()
    import uuid

    from learn.io import write_text

    run_id = uuid.uuid4().hex[:12]
    write_text(path, run_id + "\n")
    return run_id


class RunLoggers:
    """metrics.jsonl plus the requested logger; the runner talks to this one object."""

    def __init__(
        self,
        run_dir: Path,
        logger: str = "jsonl",
        config: dict[str, Any] | None = None,
        resume_iteration: int | None = None,
        wandb_project: str = "warp-isb",
    ):
        check_logger(logger)
        self.metrics = MetricsLog(Path(run_dir) / "metrics.jsonl")
        if resume_iteration is not None:
            self.metrics.truncate_after(resume_iteration)
        self.extra: list[Logger] = []
        if logger == "tensorboard":
            self.extra.append(TensorBoardLogger(run_dir, resume_iteration))
        elif logger == "wandb":
            self.extra.append(WandbLogger(run_dir, config, wandb_project))

    def write(self, record: dict[str, Any]) -> None:
        self.metrics.write(record)
        for log in self.extra:
            log.write(record)

    def sync(self) -> None:
        self.metrics.sync()
        for log in self.extra:
            log.sync()

    def close(self) -> None:
        self.metrics.close()
        for log in self.extra:
            log.close()
