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
def mps_daemon(enabled: bool):
    """The environment for the child processes: under a fresh MPS daemon (pipe and log folders of its own in a
    temp folder, so that it neither needs nor disturbs a system daemon) when enabled, else this process's."""
    env = dict(os.environ)
    if not enabled:
        yield env
        return
    with tempfile.TemporaryDirectory() as tmp:
        env["CUDA_MPS_PIPE_DIRECTORY"], env["CUDA_MPS_LOG_DIRECTORY"] = f"{tmp}/pipe", f"{tmp}/log"
        os.makedirs(env["CUDA_MPS_PIPE_DIRECTORY"]), os.makedirs(env["CUDA_MPS_LOG_DIRECTORY"])
        if subprocess.run([CONTROL, "-d"], env=env).returncode != 0:
            raise ValueError(f"{CONTROL} -d could not start an MPS daemon")
        try:
            yield env
        finally:
            subprocess.run([CONTROL], input=b"quit\n", env=env, check=False)
