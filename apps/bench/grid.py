"""Many training runs on one device at once: ``python -m apps.bench.grid --task quadruped --runs 1 4 8 [--mps]``.

For each K in ``--runs`` it starts K training processes of the task side by side (design (a) of the grid issue:
concurrent processes; ``--mps`` runs them under a CUDA MPS daemon it starts and stops) -- or, with ``--pack``,
one ``apps.train_pack`` process holding all K runs on one batched env (design (b)) -- each run with its own seed
and run directory, and reports
- ``aggregate_env_steps_per_s``: env-steps of all K runs per second of wall clock, counted over the window in which
  every run is past its ``--warmup`` iterations (compile, graph capture) and none has finished;
- ``iteration_s``: each run's median iteration time (rollout + update) after the warm-up;
- ``physics_env_steps_per_s`` (``--floor``): the task's bare physics at K x num_envs envs, measured in this
  process before the runs start -- what the device can do, the ceiling of the aggregate.
Flags after ``--`` go to every run (e.g. ``-- --track circle``). Table on stdout, JSON to ``--out``.
"""

from __future__ import annotations

import itertools
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from apps.common import quiet_warp
from apps.experiment import check_methods, deal, dealt_runs, method_flags
from apps.mps import check_mps_available, mps_daemon
from learn.config import cli
from learn.io import write_json
from sim.protocol import resolve_device
from tasks import get_task


@dataclass(kw_only=True)
class BenchGridConfig:
    """What the grid bench runs: the task, the numbers of side-by-side runs, the iterations and the placement
    (MPS, packs)."""

    task: str = "quadruped"
    """A task of the registry (tasks): drone | quadruped."""
    runs: list[int] = field(default_factory=lambda: [1, 4, 8])
    """Numbers of runs side by side, one measurement each."""
    num_envs: int | None = None
    """Envs per run (default: the task's training default on the device)."""
    iterations: int = 30
    """Training iterations per run."""
    warmup: int = 5
    """First iterations of every run left out of the figures (at least 1: the first one compiles)."""
    device: str = "auto"
    mps: bool = False
    """Run the processes under a CUDA MPS daemon (started and stopped by the benchmark)."""
    pack: bool = False
    """Design (b): the K runs in one process on one batched env (apps.train_pack) instead of K processes."""
    pack_size: int | None = None
    """With ``--pack``: at most this many runs per pack process (the K runs dealt to the packs in turn, as
    ``apps.experiment --pack`` deals a grid; with ``--mps`` the packs' processes overlap); default all K in one."""
    interleave_updates: bool = True
    """With ``--pack``: the packs interleave their runs' updates (``apps.train_pack``); ``--no-interleave-updates``
    runs them one after another, to measure what interleaving buys."""
    methods: list[str] = field(default_factory=lambda: ["none"])
    """The runs' methods (``apps.experiment`` names), dealt in turn: run i is ``<methods[i % len]>_s<i>``."""
    floor: bool = True
    """Measure the task's bare physics at runs x num_envs envs first."""
    out: Path | None = None


@dataclass
class _Run:
    name: str
    proc: subprocess.Popen
    metrics: Path
    log: Path
    records: list[tuple[float, dict]] = field(default_factory=list)
    """(arrival time [s], record) of every metrics line, stamped when it appeared (polled every 50 ms)."""
    _read: int = 0

    def poll_metrics(self, now: float) -> None:
        if not self.metrics.exists():
            return
        text = self.metrics.read_text()
        while True:
            end = text.find("\n", self._read)
            if end < 0:
                return
            self.records.append((now, json.loads(text[self._read : end])))
            self._read = end + 1


def validate(cfg: BenchGridConfig) -> None:
    """A one-line ValueError for a setting the bench cannot run, before any process starts."""
    get_task(cfg.task)
    if not cfg.runs or min(cfg.runs) < 1:
        raise ValueError(f"runs must be positive counts, got {cfg.runs}")
    if cfg.num_envs is not None and cfg.num_envs < 1:
        raise ValueError(f"num_envs must be positive, got {cfg.num_envs}")
    if not 1 <= cfg.warmup < cfg.iterations:
        raise ValueError(f"need 1 <= warmup < iterations, got {cfg.warmup}, {cfg.iterations}")
    if cfg.pack_size is not None and (cfg.pack_size < 1 or not cfg.pack):
        raise ValueError(f"--pack-size needs --pack and a positive size, got {cfg.pack_size}")
    if not cfg.interleave_updates and not cfg.pack:
        raise ValueError("--no-interleave-updates needs --pack (only a pack interleaves its runs' updates)")
    check_methods(cfg.methods)
    if cfg.mps:
        check_mps_available()


def _run_flags(cfg: BenchGridConfig, num_envs: int) -> list[str]:
    """Every benchmark run's settings: num_envs envs, no evaluation, one checkpoint at the end."""
    return ["--num-envs", str(num_envs), "--eval-every", "0", "--save-every", str(cfg.iterations)]


def run_command(cfg: BenchGridConfig, device: str, num_envs: int, name: str, out: Path, extra: list[str]):
    """The training process of run ``name`` (``<method>_s<seed>``; ``_run_flags``, no progress bar)."""
    task = get_task(cfg.task)
    method, _, seed = name.rpartition("_s")
    app = [sys.executable, "-m", task.app, "--device", device, "--iterations", str(cfg.iterations)]
    flags = [*method_flags(method), *_run_flags(cfg, num_envs), *extra]
    return [*app, "--no-progress", "--seed", seed, "--out", str(out), *flags]


def pack_command(
    cfg: BenchGridConfig, device: str, num_envs: int, names: list[str], out: Path, extra: list[str]
):
    """One ``apps.train_pack`` process holding the runs ``names``, settings as in ``run_command``."""
    app = [sys.executable, "-m", "apps.train_pack", "--task", cfg.task, "--device", device]
    interleave = [] if cfg.interleave_updates else ["--no-interleave-updates"]
    settings = ["--iterations", str(cfg.iterations), "--out", str(out), "--no-progress", *interleave]
    return [*app, *settings, "--runs", *names, "--", *_run_flags(cfg, num_envs), *extra]


def _start(cmd: list[str], log: Path, env: dict) -> subprocess.Popen:
    """``cmd`` in the background, its output to ``log``."""
    with open(log, "w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)


def measure_group(
    cfg: BenchGridConfig, k: int, device: str, num_envs: int, extra: list[str], env: dict
) -> dict:
    """Run k runs (``apps.experiment.dealt_runs`` of the methods) side by side to the end: k processes, or packs of
    up to ``cfg.pack_size`` runs (all k in one by default; ``apps.experiment.deal``); their throughput figures."""
    names, runs = dealt_runs(cfg.methods, k), []
    with tempfile.TemporaryDirectory() as tmp:
        if cfg.pack:
            for j, members in enumerate(deal(names, cfg.pack_size or k)):
                log = Path(tmp) / f"pack{j}.log"
                proc = _start(pack_command(cfg, device, num_envs, members, Path(tmp), extra), log, env)
                runs += [_Run(name, proc, Path(tmp) / name / "metrics.jsonl", log) for name in members]
        else:
            for name in names:
                out = Path(tmp) / name
                out.mkdir()
                proc = _start(run_command(cfg, device, num_envs, name, out, extra), out / "train.log", env)
                runs.append(_Run(name, proc, out / "metrics.jsonl", out / "train.log"))
        try:
            while any(r.proc.poll() is None for r in runs):
                now = time.perf_counter()
                for r in runs:
                    r.poll_metrics(now)
                time.sleep(0.05)
        finally:
            for r in runs:
                if r.proc.poll() is None:
                    r.proc.kill()
        now = time.perf_counter()
        for r in runs:
            r.poll_metrics(now)
            if r.proc.returncode != 0:
                tail = r.log.read_text().strip().splitlines()[-3:]
                raise ValueError(f"{r.name} failed (exit {r.proc.returncode}): {' | '.join(tail)}")
        row = group_figures(cfg, runs)
        row["packs"] = len({id(r.proc) for r in runs}) if cfg.pack else 0
        return row


def _spans(run: _Run, warmup: int) -> list[tuple[float, float]]:
    """(start, end) wall-clock stamps of each iteration after the warm-up: from the previous record's arrival to
    its own."""
    stamps = [t for t, rec in run.records if rec["iteration"] >= warmup]
    return list(itertools.pairwise(stamps))


def group_figures(cfg: BenchGridConfig, runs: list[_Run]) -> dict:
    """Aggregate env-steps/s over the window where every run is past its warm-up and none has finished -- each
    iteration's steps credited to the window in proportion to the part of the iteration inside it (falls back to
    the sum of the runs' own post-warm-up rates when the runs never overlapped) -- and per-run iteration time."""
    per_run, spans, start, end = [], [], 0.0, float("inf")
    for r in runs:
        recs = [rec for _, rec in r.records if rec["iteration"] > cfg.warmup]
        steps = recs[0]["env_steps"] // recs[0]["iteration"]
        run_spans = _spans(r, cfg.warmup)
        spans.append(run_spans)
        start, end = max(start, run_spans[0][0]), min(end, run_spans[-1][1])
        per_run.append(
            {
                "steps_per_iteration": steps,
                "iteration_s": statistics.median(
                    rec["time/rollout_s"] + rec["time/update_s"] for rec in recs
                ),
                "env_steps_per_s": len(run_spans) * steps / max(run_spans[-1][1] - run_spans[0][0], 1e-9),
            }
        )
    if end > start:
        total = 0.0
        for p, run_spans in zip(per_run, spans, strict=True):
            for t0, t1 in run_spans:
                if t1 - t0 > 1e-6:
                    share = max(0.0, min(t1, end) - max(t0, start)) / (t1 - t0)
                else:  # two records seen in one poll: the iteration counts where it was seen
                    share = float(start < t1 <= end)
                total += p["steps_per_iteration"] * share
        aggregate, overlapped = total / (end - start), True
    else:
        aggregate, overlapped = sum(p["env_steps_per_s"] for p in per_run), False
    return {
        "runs": len(runs),
        "aggregate_env_steps_per_s": aggregate,
        "overlapped": overlapped,
        "window_s": max(end - start, 0.0),
        "per_run": per_run,
    }


def physics_floor(task: str, n: int, device: str) -> float:
    """env-steps/s of the task's bare physics at n envs (quadruped: the solver substeps of a policy step; drone:
    the fused quadrotor kernel), measured here."""
    from apps.bench.drone import timed

    if task == "quadruped":
        from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig

        env = QuadrupedEnv(QuadrupedEnvConfig(), n, device, seed=0)
        return n * timed(env.physics_step, device, 1.0)
    import numpy as np

    from sim.drone.quadrotor import QuadrotorBatch, QuadrotorParams

    params = QuadrotorParams()
    phys = QuadrotorBatch(params, n, device)
    phys.actions.assign(np.tile(params.hover_action(), (n, 1)))
    return n * timed(phys.step, device, 1.0)


def main(argv: list[str] | None = None) -> None:
    """The bench's CLI: flags after ``--`` go to every training process."""
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    cfg = cli(BenchGridConfig, argv[: argv.index("--")] if "--" in argv else argv)
    try:
        validate(cfg)
        device = resolve_device(cfg.device)
        quiet_warp(False)
        num_envs = cfg.num_envs or (
            100 if cfg.task == "drone" else (1024 if device.startswith("cuda") else 16)
        )
        rows = []
        with mps_daemon(cfg.mps) as env:
            for k in cfg.runs:
                floor_rate = physics_floor(cfg.task, k * num_envs, device) if cfg.floor else None
                row = measure_group(cfg, k, device, num_envs, extra, env)
                if floor_rate is not None:
                    row["physics_env_steps_per_s"] = floor_rate
                rows.append(row)
                floor = f" physics {row['physics_env_steps_per_s']:,.0f}" if cfg.floor else ""
                per_it = statistics.median(p["iteration_s"] for p in row["per_run"])
                packs = f" in {row['packs']} packs" if cfg.pack else ""
                print(
                    f"{cfg.task} {k:>3} x {num_envs} envs{packs}: aggregate {row['aggregate_env_steps_per_s']:,.0f} "
                    f"env-steps/s, iteration {per_it:.3f} s{floor}",
                    flush=True,
                )
    except ValueError as e:
        sys.exit(f"error: {e}")
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(
            cfg.out,
            {
                "task": cfg.task,
                "device": device,
                "num_envs": num_envs,
                "mps": cfg.mps,
                "pack": cfg.pack,
                "pack_size": cfg.pack_size,
                "interleave_updates": cfg.interleave_updates,
                "methods": cfg.methods,
                "iterations": cfg.iterations,
                "warmup": cfg.warmup,
                "results": rows,
            },
        )


if __name__ == "__main__":
    main()
