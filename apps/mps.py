"""CUDA MPS for several training processes on one GPU: without it their kernels take turns on the GPU; under one
MPS daemon they run at the same time (two 1024-env quadruped runs on an H100: ~133k env-steps/s together against
~74k for one alone, docs/RESULTS.md)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile

CONTROL = "nvidia-cuda-mps-control"


def check_mps_available() -> None:
    """ValueError (one line, before any work) when this machine cannot start an MPS daemon."""
    if shutil.which(CONTROL) is None:
        raise ValueError(f"--mps needs {CONTROL} on PATH (a CUDA machine with the NVIDIA driver tools)")


@contextlib.contextmanager
def mps_daemon(enabled: bool, every_gpu: bool = False):
    """The environment for the child processes: under a fresh MPS daemon (pipe and log folders of its own in a
    temp folder, so that it neither needs nor disturbs a system daemon) when enabled, else this process's.
    ``every_gpu``: the daemon sees all of the machine's GPUs (no ``CUDA_VISIBLE_DEVICES``), so that a child
    that sets ``CUDA_VISIBLE_DEVICES`` names a GPU by the machine's index (a daemon started with a subset
    renumbers its GPUs for the clients)."""
    env = dict(os.environ)
    if not enabled:
        yield env
        return
    if every_gpu:
        env.pop("CUDA_VISIBLE_DEVICES", None)
        env["CUDA_DEVICE_ORDER"] = "PCI_BUS_ID"  # the machine's (nvidia-smi's) numbering, as the runs use it
    with tempfile.TemporaryDirectory() as tmp:
        env["CUDA_MPS_PIPE_DIRECTORY"], env["CUDA_MPS_LOG_DIRECTORY"] = f"{tmp}/pipe", f"{tmp}/log"
        os.makedirs(env["CUDA_MPS_PIPE_DIRECTORY"]), os.makedirs(env["CUDA_MPS_LOG_DIRECTORY"])
        if subprocess.run([CONTROL, "-d"], env=env).returncode != 0:
            raise ValueError(f"{CONTROL} -d could not start an MPS daemon")
        # the line tools/gpu/gpu_grid.sh's GRID_MPS_OF reads: another grid's runs join this daemon through it
        print(f"MPS daemon: pipe directory {env['CUDA_MPS_PIPE_DIRECTORY']}", flush=True)
        try:
            yield env
        finally:
            subprocess.run([CONTROL], input=b"quit\n", env=env, check=False)


CU_CTX_SCHED_BLOCKING_SYNC = 0x04
"""The CUDA driver's flag for a context whose host threads sleep on a semaphore while they wait for the GPU."""
SET_FLAGS = "cuDevicePrimaryCtxSetFlags_v2"
"""The symbol ``cuda.h`` maps ``cuDevicePrimaryCtxSetFlags`` to since CUDA 11 (the plain name is the older entry
point, which refuses a context that is already active)."""


def set_blocking_sync(driver, ordinal: int) -> str | None:
    """Make the primary context of GPU ``ordinal`` (the one torch and Warp share) wait for the GPU by sleeping
    instead of spinning; ``driver`` is the CUDA driver library (``ctypes.CDLL("libcuda.so.1")``). Must run before
    anything uses the GPU. Returns None on success, else why not.

    Why: a process waiting for its GPU work spins a CPU core at 100 % by default. With more training processes
    than cores (40 drone runs on a 16-core GPU machine) the spinning ones take the cores from those with host work
    to do; sleeping costs a few microseconds of wake-up per wait, nothing next to a replayed rollout."""
    import ctypes

    device = ctypes.c_int()
    calls = (
        ("cuInit", (0,)),
        ("cuDeviceGet", (ctypes.byref(device), ordinal)),
        (SET_FLAGS, (device, CU_CTX_SCHED_BLOCKING_SYNC)),
    )
    for name, args in calls:
        rc = getattr(driver, name)(*args)
        if rc != 0:
            return f"{name} returned CUDA error {rc}"
    return None


def apply_blocking_sync(device: str) -> None:
    """``set_blocking_sync`` for a run on ``device`` (cuda or cuda:N; nothing for the CPU), with a note when the
    driver refuses (the run goes on spinning)."""
    if not device.startswith("cuda"):
        return
    import ctypes

    ordinal = int(device.partition(":")[2] or 0)
    try:
        why = set_blocking_sync(ctypes.CDLL("libcuda.so.1"), ordinal)
    except (OSError, AttributeError) as e:  # no libcuda, or a driver older than CUDA 11 (no _v2 entry point)
        why = f"the CUDA driver library cannot do it ({e})"
    if why is not None:
        print(f"note: --blocking-sync not applied: {why}", flush=True)
