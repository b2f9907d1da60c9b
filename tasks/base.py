"""What a task is made of, in two parts: ``TaskInfo``, the plain data that reports and progress bars read (no
simulator is imported for it), and ``Task``, which adds the train config and the env factories. Every run's train
config is a ``RunSettings``. ``docs/adding_a_task.md`` walks through a new task."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tyro

from learn.runner import RunnerConfig


@dataclass(kw_only=True)
class RunSettings(RunnerConfig):
    """Settings every train app has: the runner's schedule and logging (``RunnerConfig``, so the runner takes
    the train config itself) and these; a task's config adds its envs, PPO, buffer and output folder."""

    task: tyro.conf.Suppress[str] = ""
    """The task's name (``tasks.TASK_NAMES``; each task's config sets it): saved in config.json, so a run names
    its task. Not a flag."""
    device: str = "auto"
    """auto (CUDA when present) | cpu | cuda | cuda:N."""
    seed: int = 0
    resume: Path | None = None
    """Continue the run in this directory from its checkpoint (its config.json supplies the defaults)."""
    rerun: Path | None = None
    """Write a Rerun recording (ISB states and clusters, trajectories, scalars); a relative path goes in --out."""
    rerun_every: int = 10
    """Log the buffer to the recording every this many iterations."""
    verbose: bool = False
    """Print Warp's start-up banner and a line per kernel module it loads or compiles."""
    blocking_sync: bool = False
    """On CUDA, wait for the GPU sleeping instead of spinning a CPU core (``apps.mps.set_blocking_sync``): for
    many runs sharing one machine, more processes than cores."""
    force: bool = False
    """Start anew in an ``--out`` that already holds a run (its config, metrics, checkpoints, ISB snapshots and
    TensorBoard events are replaced) or in a folder that holds other files; without it such an ``--out`` is
    refused. Not saved with the run."""
    tf32: bool = False
    """On CUDA, float32 matrix products on the tensor cores in TF32 (inputs rounded to 10 mantissa bits, fp32
    sums; ``apply_tf32``): the policy and the update's GEMMs several times faster on an H100. Off, as in rsl_rl
    (full fp32); no effect on the CPU."""


@dataclass(frozen=True)
class TaskInfo:
    """A task's name, CLI and report metadata: plain data (``tasks/<name>/info.py``), importable without its
    simulator, so that ``apps.report`` reads a grid without Warp."""

    name: str
    app: str
    """Module of its train CLI (``python -m <app>``; the experiment grid starts runs with it)."""
    owns: Callable[[dict], bool]
    """Whether a run's config.json (as a dict) without a ``task`` entry (runs before 2026-12-25) is this task's."""
    progress_keys: dict[str, str] = field(default_factory=dict)
    """Progress-bar label -> metric."""
    report_metrics: tuple[tuple[str, str], ...] = ()
    """(metric, column label) of the report's final table, the paper's figures first."""
    report_groups: tuple[tuple[str, str], ...] = ()
    """(metric, column label) of a second table of final validation figures, one per group of evaluation envs
    (the quadruped: per terrain type), where a run logs them."""
    training_curves: tuple[tuple[str, str], ...] = ()
    """(metric, axis label) of per-iteration training figures the report also plots, where a run logs them."""
    paper_results: dict[str, dict[str, tuple[float, float | None]]] = field(default_factory=dict)
    """method -> metric -> (mean, std or None) as the paper reports them, shown beside ours by ``apps.report``."""
    paper_note: str = ""
    """What the paper's figures are and how they differ from ours (printed under the report's table)."""
    diagnostics: tuple[tuple[str, str, str | None], ...] = ()
    """(metric, column label, per) of the report's training figures over iteration windows (``apps.report
    --windows``): each run's mean of the metric over the window, or with ``per`` (a count such as
    ``train/episodes``) the window's sum of the metric over the sum of ``per``, a share of those."""
    paper_protocol: Callable[[dict], bool] = lambda cfg: True
    """Whether a run's config.json (as a dict) follows the paper's protocol, so that ``apps.report`` puts the
    paper's figures beside its own (the drone: the Split-S track only)."""
    final_note: str = ""
    """What a run's final figures mean, printed under them (a reference to read them by)."""
    seed_share: tuple[str, str] | None = None
    """(metric, column label): the report also counts the seeds whose final value is >= 0.5 (the drone: seeds
    whose policy completes the lap from at least half of the evaluation starts, the paper's success rate)."""


@dataclass(frozen=True)
class Task:
    """A task of the registry (``tasks.get_task``): its ``TaskInfo`` and what train, play, export, experiment and
    the benches need to build its runs. The callables take the task's train config ``cfg`` (a ``RunSettings``
    subclass) and the resolved device."""

    info: TaskInfo
    config: type
    """Its train config dataclass (a ``RunSettings``); ``config.json`` of a run holds one."""
    env: type
    """Its env class (``num_obs``, ``num_actions`` as class attributes: a policy is built without an env)."""
    prepare: Callable[[Any, str], None]
    """(cfg, device): fill the device-dependent defaults (env counts), then reject the task's own bad settings
    with a one-line ValueError -- before anything compiles (``apps.common.resolve_run`` checks the shared ones)."""
    make_envs: Callable[[list, str, tuple[int, ...], bool], tuple[Any, Any]]
    """(cfgs, device, seeds, evaluate) -> (training envs, evaluation envs or None unless evaluate): the training
    envs of the runs ``cfgs`` as one env, run k's block of num_envs envs seeded with seeds[k] like an env of its
    own, and their evaluation envs likewise, one block per run (one run alone, or a pack: ``apps.train_pack``)."""
    make_play_env: Callable[[Any, int, str, int], Any]
    """(cfg, num_envs, device, seed) -> the envs ``apps.play`` runs one episode each on."""

    def check_config(self, cfg: Any) -> None:
        """A one-line ValueError when ``cfg`` (from a ``--config`` file, say) names another task than this one."""
        if cfg.task != self.name:
            raise ValueError(f"the config names task {cfg.task!r}: this is the {self.name} app")

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def app(self) -> str:
        return self.info.app
