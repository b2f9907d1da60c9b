"""What every train app shares: validation of the settings every run has (``tasks.base.RunSettings``), the run
directory's rules, and the train loop around ``OnPolicyRunner`` (buffer hooks, torchrun ranks,
resume, Rerun recording)."""

from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from apps.mps import apply_blocking_sync
from buffer.isb import InitialStateBuffer, validate_buffer
from learn import distributed, seeds
from learn.config import parse_cli, save_config, to_dict
from learn.provenance import PROVENANCE, append_start, start_record
from learn.runner import (
    CHECKPOINT,
    POLICY_ONLY,
    PREVIOUS_CHECKPOINT,
    OnPolicyRunner,
    has_checkpoint,
)
from learn.stop import INTERRUPTED_EXIT_CODE
from sim.protocol import resolve_device
from tasks import read_run_config
from tasks.base import Task


def quiet_warp(verbose: bool) -> None:
    """Warp's per-module messages only with ``--verbose``; instead, one line when this machine's kernel cache holds
    none of the project's modules yet (the first run compiles them)."""
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING
    if verbose:
        wp.init()
    else:
        with without_native_line(NO_DRIVER_WARNING):
            wp.init()
    cache = Path(wp.config.kernel_cache_dir or "")
    if not verbose and not any(cache.glob("wp_sim.*")):
        print(
            "note: compiling the Warp kernels for this machine (first run only: a few minutes, then cached in "
            f"{cache})",
            flush=True,
        )


NO_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"
"""What Warp's native init prints on every machine without an NVIDIA driver (the CPU runs), whatever the log level."""


@contextmanager
def without_native_line(text: str):
    """Within the block, the process's C-level stderr goes to a file; on leaving, everything it got is written on,
    but for the lines that contain ``text`` (Warp prints its driver warning with fprintf, past Python's streams)."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            caught.seek(0)
            lines = caught.read().decode(errors="replace").splitlines(keepends=True)
            sys.stderr.write("".join(line for line in lines if text not in line))
            sys.stderr.flush()


def validate_common(cfg: Any, num_envs: int) -> None:
    """Checks shared by all train configs (the device is resolved, and so checked, by ``train``); a one-line
    ValueError before anything compiles."""
    if num_envs <= 0:
        raise ValueError(f"env counts must be positive (num_envs={num_envs})")
    cfg.validate_schedule()
    cfg.ppo.validate()
    if cfg.seed < 0:
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    if cfg.ppo.num_minibatches <= 0 or (num_envs * cfg.ppo.num_steps_per_env) < cfg.ppo.num_minibatches:
        raise ValueError("num_minibatches must be in [1, num_envs * num_steps_per_env]")
    validate_buffer(cfg.isb)
    if cfg.rerun_every <= 0:
        raise ValueError(f"rerun_every must be positive, got {cfg.rerun_every}")
    if cfg.resume is not None and not has_checkpoint(cfg.resume):
        raise ValueError(f"no checkpoint to resume from in {cfg.resume}")
    if cfg.resume is not None and (cfg.resume / POLICY_ONLY).exists():
        raise ValueError(
            f"{cfg.resume} holds only a policy (tools.policies): it plays and exports, it cannot resume"
        )
    if cfg.resume is not None:
        check_same_run(cfg)
    elif int(os.environ.get("RANK", "0")) == 0:  # under torchrun rank 0 alone owns the run directory
        check_out(cfg.out, cfg.force)


RUN_RECORDS = (
    "config.json",
    "metrics.jsonl",
    "metrics.jsonl.gz",
    "metrics.jsonl.xz",
    PROVENANCE,
    CHECKPOINT,
    PREVIOUS_CHECKPOINT,
    "isb",
    "tensorboard",
)
"""What a run directory holds of its own (``--force`` replaces these, and only these)."""
LAUNCH_LOG = "train.log"
"""The output a launcher (apps.experiment, apps.bench.grid) writes into a run's folder before the run starts."""
RUN_IDENTITY = (
    "num_envs",
    "seed",
    "track",
    "track_data",
    "env",
    "isb.buffer",
    "ppo.actor_hidden",
    "ppo.critic_hidden",
    "ppo.activation",
    "ppo.normalize_obs",
    "ppo.num_steps_per_env",
)
"""What a run is: a resume that names other values for these is refused (schedule and logging settings such as
``--iterations``, ``--eval-every`` or ``--learning-rate`` may change)."""


def check_out(out: Path, force: bool) -> None:
    """A one-line ValueError unless ``out`` can take a new run: a file, a folder that holds a run (without
    ``--force``), a folder of other files (without ``--force``) or one that cannot be written is refused. Creates
    the folder (the run would)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run directory")
    if out.is_dir() and not force:
        if any((out / n).exists() for n in RUN_RECORDS):
            raise ValueError(
                f"--out {out} holds a run: continue it with --resume {out}, start it anew with --force "
                "(its records are replaced), or choose another --out"
            )
        if any(p.name != LAUNCH_LOG for p in out.iterdir()):
            raise ValueError(
                f"--out {out} is a folder of other files, not a run directory: choose an empty or new "
                "--out, or pass --force to write the run beside them"
            )
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_check"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"cannot write the run directory {out}: {e.strerror or e}") from None


def clear_run(out: Path) -> None:
    """Remove a run's own records from ``out`` (``RUN_RECORDS``; other files stay), for ``--force``."""
    import shutil

    for name in RUN_RECORDS:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def check_same_run(cfg: Any) -> None:
    """A one-line ValueError when the resumed config names another value for a ``RUN_IDENTITY`` field than the
    run's config.json: a resume continues the run, it cannot change its task, env, network or buffer."""
    import json

    saved = read_run_config(cfg.resume)
    now = json.loads(json.dumps(to_dict(cfg), default=str))
    for key in RUN_IDENTITY:
        path = key.split(".")
        ours, theirs = _lookup(now, path), _lookup(saved, path)
        if theirs is _MISSING or ours is _MISSING:
            continue
        where = _first_difference(ours, theirs, key)
        if where is not None:
            field, a, b = where
            raise ValueError(
                f"--resume {cfg.resume}: {field} is {b!r} in the run, {a!r} here; a resume continues "
                "the run as it is (start a new run for another one)"
            )


_MISSING = object()


def _lookup(data: Any, path: list[str]) -> Any:
    for part in path:
        if not isinstance(data, dict) or part not in data:
            return _MISSING
        data = data[part]
    return data


def _first_difference(a: Any, b: Any, where: str) -> tuple[str, Any, Any] | None:
    """The first dotted field at which ``a`` and ``b`` (JSON values) differ, with both values; None if equal. A key
    only one side has does not count (a field the run's code did not have yet)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a.keys() & b.keys():
            found = _first_difference(a[k], b[k], f"{where}.{k}")
            if found is not None:
                return found
        return None
    return None if a == b else (where, a, b)


def resolve_run(cfg: Any, task: Task) -> str:
    """The settings of a run, resolved and checked once before any work: the device (returned), then
    ``task.prepare`` (the defaults that depend on it, the task's own checks), then the checks every run has
    (``validate_common``). A bad setting is a one-line ValueError."""
    device = resolve_device(cfg.device)
    task.check_config(cfg)
    task.prepare(cfg, device)
    validate_common(cfg, cfg.num_envs)
    return device


def start_runner(cfg: Any, task: Task, env, eval_env, env_seed: int, is_main: bool = True) -> OnPolicyRunner:
    """A run's runner on ``env``: the run directory and its config.json (rank 0), the buffer hooks (seeded with
    ``env_seed``), the runner, the resume from the run's checkpoint when ``cfg.resume`` is set, the open logs."""
    if cfg.resume is not None:
        cfg.out = cfg.resume
    if is_main:
        if cfg.resume is None and cfg.force:
            clear_run(cfg.out)
        cfg.force = False  # a flag of this start, not of the run (a --config of it must not overwrite)
        cfg.out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, cfg.out / "config.json")
        append_start(cfg.out, start_record(str(env.device)))
    hooks = None
    if cfg.isb.buffer != "none":
        hooks = InitialStateBuffer(cfg.isb, env, cfg.out, seed=env_seed, gamma=cfg.ppo.gamma, lam=cfg.ppo.lam)
    keys = task.info.progress_keys
    runner = OnPolicyRunner(
        env, cfg.ppo, cfg, cfg.out, seed=cfg.seed, eval_env=eval_env, hooks=hooks, progress_keys=keys
    )
    if cfg.resume is not None:
        used = runner.resume()
        print(f"resumed from {used} at iteration {runner.iteration}", flush=True)
    runner.open_logs(to_dict(cfg))
    return runner


def apply_tf32(device: str, on: bool) -> None:
    """``RunSettings.tf32`` for this process: torch's CUDA matmul and cuDNN TF32 switches (global, so a pack's
    runs share it); nothing on the CPU, whose matrix products stay fp32 either way."""
    if on and device.startswith("cuda"):
        import torch

        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def train(cfg: Any, task: Task) -> dict[str, float]:
    """Train ``cfg`` (``task``'s train config) after ``resolve_run``; then every rank builds its envs. Under
    ``torchrun --nproc-per-node K`` each process trains its own envs (learn/distributed.py); only rank 0
    evaluates, logs and checkpoints."""
    device = resolve_run(cfg, task)
    if cfg.blocking_sync:  # before anything makes the GPU's context active; under torchrun, the rank's GPU
        apply_blocking_sync(distributed.rank_device(device))
    apply_tf32(device, cfg.tf32)
    quiet_warp(cfg.verbose)
    rank_info, device = distributed.init_from_env(device)
    env_seed = seeds.rank_seed(cfg.seed, rank_info.rank)
    env, eval_env = task.make_envs([cfg], device, (env_seed,), rank_info.is_main and cfg.eval_every > 0)
    runner = start_runner(cfg, task, env, eval_env, env_seed, rank_info.is_main)
    hooks = runner.hooks if cfg.isb.buffer != "none" else None
    recorder = None
    if cfg.rerun is not None and rank_info.is_main:
        from viz.training import TrainingRecorder

        path = cfg.rerun if cfg.rerun.is_absolute() else cfg.out / cfg.rerun
        recorder = TrainingRecorder(path, env, hooks, runner.storage, every=cfg.rerun_every, seed=cfg.seed)
    try:
        final = runner.learn(on_iteration=recorder.on_iteration if recorder else None)
    finally:
        runner.close_logs()
        if recorder is not None:
            recorder.close()
    distributed.shutdown()
    summary = {k: v for k, v in {**final, **runner.last_eval}.items() if k.startswith(("eval/", "train/"))}
    if rank_info.is_main:
        print("final:", " ".join(f"{k}={v:.4g}" for k, v in summary.items() if v is not None), flush=True)
        if task.info.final_note:
            print(f"       ({task.info.final_note})", flush=True)
    if runner.stopped:  # SIGTERM or Ctrl-C: checkpointed, resumable; the exit code says it did not finish
        print(
            f"stopped at iteration {runner.iteration}, checkpointed: continue with --resume {cfg.out}",
            flush=True,
        )
        sys.exit(runner.stop_code)
    return final


def train_main(task: Task, argv: list[str] | None = None) -> None:
    """A task's train CLI: its config from the command line (``learn.config.parse_cli``), then ``train``; a bad
    setting exits with one ``error: ...`` line."""
    cfg = parse_cli(task.config, argv)
    try:
        train(cfg, task)
    except ValueError as e:
        sys.exit(f"error: {e}")
    except (
        KeyboardInterrupt
    ):  # a Ctrl-C before training started, or a second one: no checkpoint of this start
        print(f"aborted (Ctrl-C); continue from the last checkpoint with --resume {cfg.out}", file=sys.stderr)
        sys.exit(INTERRUPTED_EXIT_CODE)
    except MemoryError as e:
        sys.exit(f"error: out of memory: {resource_hint(cfg)} ({e or 'MemoryError'})")
    except RuntimeError as e:
        if not is_out_of_memory(e):
            raise
        sys.exit(f"error: out of memory: {resource_hint(cfg)} ({str(e).splitlines()[0]})")


def is_out_of_memory(e: BaseException) -> bool:
    """A failed allocation of torch, Warp or CUDA (their errors are RuntimeErrors, torch's OOM a subclass)."""
    text = str(e).lower()
    return "out of memory" in text or "failed to allocate" in text or "cannot allocate" in text


def resource_hint(cfg: Any) -> str:
    """What the run asked for, as the one-line out-of-memory error names it."""
    return f"num_envs={cfg.num_envs} on {cfg.device}; try fewer envs (--num-envs)"
