"""``apps.experiment --launcher ray``: the grid's processes as Ray tasks, on a Ray cluster or a local one.

Each job of the grid (a run, or a pack of runs: the same commands ``apps.experiment`` starts on one host) becomes
one Ray task that runs the command as a subprocess and returns its exit code; Ray places it where ``num_gpus`` /
``num_cpus`` fit, so ``--gpus-per-run 0.25`` packs four processes on one GPU (Ray sets the task's
``CUDA_VISIBLE_DEVICES``; the run trains on its ``cuda:0``). The run directories, the skip-finished / resume rule
and the report are those of a grid on one host: a task whose worker died leaves the run's last checkpoint, and the
next submission of the same grid resumes it. On a cluster, ``--out`` must lie on a filesystem every node sees and
every node needs this project's environment (the task runs ``sys.executable`` of the submitting process). Needs
``pip install -e ".[cluster]"`` (ray).
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from learn.stop import RESUMABLE_EXIT_CODES


def require_ray():
    """The ray module, or a one-line ValueError naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise ValueError('--launcher ray needs Ray: pip install -e ".[cluster]"') from None
    return ray


def run_job(cmd: list[str], log_path: str, cwd: str) -> int:
    """One grid job on a Ray worker: the command with its output appended to ``log_path``; its exit code."""
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        return subprocess.run(
            cmd, stdout=log, stderr=subprocess.STDOUT, cwd=cwd, env=os.environ.copy()
        ).returncode


def run_on_ray(
    jobs: list[tuple[str, list[str], Path]], address: str | None, gpus_per_run: float, cpus_per_run: float
) -> list[str]:
    """Every job as a Ray task (``address`` None: a local cluster of this machine, stopped at the end; else the
    cluster there, e.g. ``auto`` or ``ray://head:10001``); returns the names of the jobs that failed, a job whose
    worker died among them (its run resumes at the next submission)."""
    ray = require_ray()
    local = address is None
    ray.init(
        address=address,
        include_dashboard=False,
        log_to_driver=False,
        **({"object_store_memory": 100 * 2**20} if local else {}),
    )
    try:
        task = ray.remote(run_job).options(num_gpus=gpus_per_run, num_cpus=cpus_per_run, max_retries=0)
        pending = {task.remote(cmd, str(log), os.getcwd()): (name, time.time()) for name, cmd, log in jobs}
        print(f"ray: {len(pending)} task(s) on {'a local cluster' if local else address}", flush=True)
        failed = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            name, t0 = pending.pop(done[0])
            try:
                rc = ray.get(done[0])
            except Exception as e:  # the worker died (killed, node lost): the run's checkpoint stays
                rc, why = None, type(e).__name__
            failure = f"FAILED ({f'exit {rc}' if rc is not None else why}; resubmit to resume)"
            print(f"{name}: {RESUMABLE_EXIT_CODES.get(rc, failure)} in {time.time() - t0:.0f} s", flush=True)
            if rc not in RESUMABLE_EXIT_CODES:
                failed.append(name)
        return failed
    finally:
        ray.shutdown()
