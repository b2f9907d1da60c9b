"""Experiment grid: ``python -m apps.experiment --task quadruped --methods none random obs cl --seeds 0 1 2``.

Runs {task} x {methods} x {seeds} (or the runs ``--runs cl_s0 none_s1 ...`` names) as separate training
processes (``apps.train_<task>``), ``--parallel`` at a time (several share one GPU, or the CPU cores); with
``--pack K`` up to K runs share one process and one batched env (``apps.train_pack``); ``--gpus 0 1`` spreads the
processes over GPUs 0 and 1 of this machine (each process sees one of them as its ``cuda:0``). Each run lives in
``OUT/<method>_s<seed>``; a finished run (its metrics reached ``--iterations``) is never redone, an interrupted
one resumes from its checkpoint, so the same command can be repeated until the grid is complete. Flags after
``--`` go to every run (e.g. ``-- --track circle``).
Methods are buffer names (the paper's variants), optionally with ablation tags: ``cl+argpartition`` (the authors'
mining slip), ``cl+allanchors`` (our SupCon-style loss, every positive an anchor), ``<buffer>+accumulate`` (ISB
accumulate mode), ``obs+randomseeding`` / ``cl+randomseeding`` (k-means seeded at random, as the authors' code),
``<buffer>+gate`` / ``<buffer>+ramp`` (our remedies: the ISB used once V holds 16 384 states; p ramped over 200
selections); the presets are ``buffer.methods.TAGS``.
``python -m apps.report OUT`` turns the grid into tables and curves.
"""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from apps.mps import check_mps_available, mps_daemon
from buffer.methods import method_flags
from buffer.strategies import STRATEGIES as BUFFERS
from learn.config import cli
from learn.io import read_metrics
from learn.runner import has_checkpoint
from learn.stop import RESUMABLE_EXIT_CODES
from tasks import get_task


@dataclass(kw_only=True)
class ExperimentConfig:
    """A grid: the task, methods and seeds (or named runs), their length, where they go and how they are
    placed (processes, packs, GPUs, Ray)."""

    task: str = "drone"
    """A task of the registry (tasks): drone | quadruped."""
    methods: list[str] = field(default_factory=lambda: list(BUFFERS))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    runs: list[str] = field(default_factory=list)
    """Run names ``<method>_s<seed>`` to train instead of every method x seed (e.g. ``--runs random_s0 obs_s0 cl_s0
    none_s1``: a pack of runs the grid still lacks); empty: the product of ``--methods`` and ``--seeds``."""
    iterations: int = 2000
    parallel: int = 1
    """Processes at the same time."""
    pack: int = 1
    """Runs per process, sharing one batched env (apps.train_pack: the same numbers as alone, one simulator for
    all); runs at different iterations go to different packs. 1: one process per run."""
    interleave_updates: bool = True
    """With ``--pack``: the packs interleave their runs' updates (``apps.train_pack``); ``--no-interleave-updates``
    runs them one after another (the same numbers)."""
    gpus: list[int] = field(default_factory=list)
    """GPUs of this machine to spread the processes over: each process starts on the one that runs the fewest
    of them, as its only visible GPU (``CUDA_VISIBLE_DEVICES``), so a run's ``--device cuda:0`` is that GPU. With
    ``--pack`` the packs are the processes (``--runs`` of 6 in packs of 3 on ``--gpus 0 1``: one pack per GPU);
    ``--parallel`` below the number of GPUs leaves some idle.
    Indices as ``nvidia-smi`` numbers the GPUs (with ``--mps`` the daemon sees them all). Empty: the processes
    inherit this one's visible GPUs."""
    mps: bool = False
    """Run the processes under a CUDA MPS daemon (started and stopped here): on one GPU they then run at the same
    time instead of taking turns (apps.mps)."""
    launcher: Literal["local", "ray"] = "local"
    """local: processes on this machine (``--parallel``, ``--gpus``, ``--mps``); ray: each process a Ray task on
    the cluster at ``--ray-address`` or on a local one (``apps.ray_launcher``; ``pip install -e ".[cluster]"``)."""
    ray_address: str | None = None
    """With --launcher ray: the cluster to submit to (``auto``, ``ray://HEAD:10001``); none: a local cluster."""
    gpus_per_run: float = 0.0
    """With --launcher ray: the GPU share of each process (0.25: four on a GPU); 0 for a CPU grid."""
    cpus_per_run: float = 1.0
    """With --launcher ray: the CPU cores each process holds."""
    out: Path = Path("runs/grid")
    dry_run: bool = False
    """Print what would run and stop."""


def check_methods(methods) -> None:
    """One-line ValueError for no methods or an unknown one (``method_flags``), before anything compiles."""
    if not methods:
        raise ValueError("need at least one method")
    for method in methods:
        method_flags(method)


def parse_run(name: str) -> tuple[str, int]:
    """(method, seed) of a run name ``<method>_s<seed>``; a one-line ValueError otherwise."""
    method, sep, seed = name.rpartition("_s")
    if not sep or not method or not seed.isdigit():
        raise ValueError(f"a run is named <method>_s<seed> (e.g. cl_s0), got {name!r}")
    return method, int(seed)


def grid_runs(cfg: ExperimentConfig) -> list[tuple[str, int]]:
    """The (method, seed) pairs of the grid: ``cfg.runs`` when given, else methods (outer) x seeds (inner)."""
    if cfg.runs:
        pairs = [parse_run(name) for name in cfg.runs]
        if len(set(pairs)) != len(pairs):
            raise ValueError(f"runs must be distinct, got {cfg.runs}")
        return pairs
    return [(method, seed) for method in cfg.methods for seed in cfg.seeds]


def dealt_runs(methods: list[str], k: int) -> list[str]:
    """k run names ``<method>_s<seed>``, seeds 0..k-1, the methods dealt in turn (the benchmarks' mixed grids)."""
    return [f"{methods[i % len(methods)]}_s{i}" for i in range(k)]


def deal(names: list[str], size: int) -> list[list[str]]:
    """``names`` in as few packs of at most ``size`` as hold them, dealt in turn: grid order (methods outer,
    seeds inner) gives every pack a mix of methods, so the packs take alike."""
    n_packs = -(-len(names) // size)
    return [names[k::n_packs] for k in range(n_packs)]


def iterations_done(run_dir: Path) -> int:
    """Last iteration a run logged (0 when it has not started)."""
    records = read_metrics(run_dir / "metrics.jsonl") if (run_dir / "metrics.jsonl").exists() else []
    return max((int(r["iteration"]) for r in records), default=0)


def run_command(cfg: ExperimentConfig, method: str, seed: int, extra: list[str]) -> list[str] | None:
    """The command that brings one run to cfg.iterations: fresh, resumed, or None when it is finished."""
    run_dir = cfg.out / f"{method}_s{seed}"
    resumable = has_checkpoint(run_dir)
    if resumable and iterations_done(run_dir) >= cfg.iterations:
        return None
    app = [sys.executable, "-m", get_task(cfg.task).app, "--no-progress", "--iterations", str(cfg.iterations)]
    if resumable:
        return [*app, "--resume", str(run_dir)]
    # no checkpoint: nothing to keep (at most a start that died before its first one), so it starts anew
    return [*app, *method_flags(method), "--seed", str(seed), "--out", str(run_dir), "--force", *extra]


def run_grid(cfg: ExperimentConfig, extra: list[str]) -> list[str]:
    """Run every unfinished (method, seed), ``parallel`` at a time; returns the names of failed runs."""
    get_task(cfg.task)
    if cfg.parallel < 1 or cfg.pack < 1 or cfg.iterations < 1 or not cfg.seeds or not cfg.methods:
        raise ValueError("need parallel >= 1, pack >= 1, iterations >= 1 and at least one method and seed")
    if not cfg.interleave_updates and cfg.pack == 1:
        raise ValueError(
            "--no-interleave-updates needs --pack K > 1 (only a pack interleaves its runs' updates)"
        )
    if min(cfg.seeds) < 0 or len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"seeds must be distinct and >= 0, got {cfg.seeds}")
    if cfg.gpus and (min(cfg.gpus) < 0 or len(set(cfg.gpus)) != len(cfg.gpus)):
        raise ValueError(f"--gpus must be distinct GPU indices >= 0, got {cfg.gpus}")
    devices = [b for a, b in itertools.pairwise(extra) if a == "--device"]
    if cfg.gpus and any(d.startswith("cuda:") and d != "cuda:0" for d in devices):
        raise ValueError(
            f"--gpus shows each process one GPU, as cuda:0: its runs take --device cuda:0, got {devices}"
        )
    check_launcher(cfg)
    pairs = grid_runs(cfg)
    check_methods([method for method, _ in pairs])
    if cfg.mps:
        check_mps_available()
    jobs = []
    placed = "Ray places them" if cfg.launcher == "ray" else f"{cfg.parallel} at a time"
    print(f"plan ({placed}; each run reports when it ends):")
    for method, seed in pairs:
        cmd = run_command(cfg, method, seed, extra)
        name = f"{method}_s{seed}"
        print(f"{name}: {'finished' if cmd is None else ('resume' if '--resume' in cmd else 'start')}")
        if cmd is not None:
            jobs.append((name, cmd, cfg.out / name / "train.log"))
    if cfg.pack > 1:
        jobs = pack_jobs(cfg, [name for name, _, _ in jobs], extra)
    if cfg.gpus:
        print(f"processes spread over GPUs {', '.join(map(str, cfg.gpus))}")
    if cfg.dry_run:
        for name, cmd, _ in jobs:
            print(name, " ".join(cmd))
        return []
    if cfg.launcher == "ray":
        from apps.ray_launcher import run_on_ray

        return run_on_ray(jobs, cfg.ray_address, cfg.gpus_per_run, cfg.cpus_per_run)
    failed: list[str] = []
    running: list[tuple[str, subprocess.Popen, float, int | None]] = []
    with mps_daemon(cfg.mps, every_gpu=bool(cfg.gpus)) as env:  # it quits only after its clients, the runs
        try:
            _drain(cfg, jobs, running, failed, env)
        finally:  # interrupted (Ctrl-C, SIGTERM): stop the children; their last checkpoints stay resumable
            for _, proc, *_ in running:
                proc.terminate()
            for _, proc, *_ in running:
                proc.wait()
    return failed


def check_launcher(cfg: ExperimentConfig) -> None:
    """One-line ValueErrors for launcher settings that do not go together (before any run starts)."""
    if cfg.launcher == "local":
        if cfg.ray_address is not None or cfg.gpus_per_run or cfg.cpus_per_run != 1.0:
            raise ValueError("--ray-address, --gpus-per-run and --cpus-per-run are for --launcher ray")
        return
    if cfg.gpus or cfg.mps:
        raise ValueError(
            "--gpus and --mps place processes on this machine; under --launcher ray Ray places them "
            "(--gpus-per-run)"
        )
    if cfg.gpus_per_run < 0 or cfg.cpus_per_run <= 0:
        raise ValueError(
            f"need --gpus-per-run >= 0 and --cpus-per-run > 0, got {cfg.gpus_per_run}, {cfg.cpus_per_run}"
        )
    from apps.ray_launcher import require_ray

    require_ray()


def pack_jobs(cfg: ExperimentConfig, names: list[str], extra: list[str]) -> list[tuple[str, list[str], Path]]:
    """The unfinished runs as ``apps.train_pack`` processes of up to ``cfg.pack`` runs each, runs resuming from
    the same checkpoint iteration together; a pack's log is OUT/packs/<first run>.log. The runs (methods outer,
    seeds inner) are dealt to the packs in turn, so 3 methods x 5 seeds in packs of 3 make 5 packs of one run per
    method: an ISB run's buffer work then waits for 2 cheaper runs, not for 2 more ISB runs."""
    from learn.runner import load_latest_checkpoint

    def start_iteration(name: str) -> int:
        try:
            return int(load_latest_checkpoint(cfg.out / name)[1]["iteration"])
        except ValueError:  # no checkpoint: a fresh start
            return 0

    by_start: dict[int, list[str]] = {}
    for name in names:
        by_start.setdefault(start_iteration(name), []).append(name)
    jobs = []
    for group in by_start.values():
        for members in deal(group, cfg.pack):
            cmd = [
                sys.executable,
                "-m",
                "apps.train_pack",
                "--task",
                cfg.task,
                "--iterations",
                str(cfg.iterations),
                "--out",
                str(cfg.out),
                "--no-progress",
                *([] if cfg.interleave_updates else ["--no-interleave-updates"]),
                "--runs",
                *members,
                "--",
                *extra,
            ]
            jobs.append(("+".join(members), cmd, cfg.out / "packs" / f"{members[0]}.log"))
    return jobs


def least_busy_gpu(gpus: list[int], busy: list[int]) -> int:
    """The GPU of ``gpus`` that the fewest running processes use (``busy``: each one's GPU), the first on a tie."""
    return min(gpus, key=busy.count)


def _drain(cfg: ExperimentConfig, jobs: list, running: list, failed: list[str], env: dict) -> None:
    """Start the jobs, ``cfg.parallel`` at a time (each on the least busy of ``cfg.gpus`` when given), until all
    ended; ``running`` holds (name, process, start time, GPU or None)."""
    while jobs or running:
        while jobs and len(running) < cfg.parallel:
            name, cmd, log_path = jobs.pop(0)
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log = open(log_path, "a")  # noqa: SIM115 -- owned by the child process
            gpu = least_busy_gpu(cfg.gpus, [g for *_, g in running]) if cfg.gpus else None
            # nvidia-smi's numbering (by PCI bus), not CUDA's default (fastest first)
            child_env = (
                env
                if gpu is None
                else {**env, "CUDA_VISIBLE_DEVICES": str(gpu), "CUDA_DEVICE_ORDER": "PCI_BUS_ID"}
            )
            if gpu is not None:
                print(f"{name}: on GPU {gpu}", flush=True)
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=child_env)
            running.append((name, proc, time.time(), gpu))
        time.sleep(0.5)
        for item in list(running):
            name, proc, t0, _ = item
            if proc.poll() is not None:
                running.remove(item)
                rc = proc.returncode
                status = RESUMABLE_EXIT_CODES.get(rc, f"FAILED (exit {rc}, see its log)")
                print(f"{name}: {status} in {time.time() - t0:.0f} s", flush=True)
                if rc not in RESUMABLE_EXIT_CODES:
                    failed.append(name)


def main(argv: list[str] | None = None) -> None:
    """The grid's CLI: flags after ``--`` go to every run's train command."""
    argv = sys.argv[1:] if argv is None else argv
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    cfg = cli(ExperimentConfig, own)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the cleanup in run_grid's finally
    try:
        failed = run_grid(cfg, extra)
    except ValueError as e:
        sys.exit(f"error: {e}")
    if failed:
        sys.exit(f"error: {len(failed)} run(s) failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
