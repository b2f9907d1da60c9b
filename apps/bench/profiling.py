"""One training iteration under ``torch.profiler``, its phases labelled: where an iteration's time goes.

``profile_iteration(runner, device, out_dir, label)`` trains one more iteration of ``runner`` with the runner's
steps (``PHASES``) and the buffer hooks' steps (``HOOK_PHASES``) inside named ranges and writes
``out_dir/profile_<label>.txt`` (each phase's host and device time, then the top ops by device time) and
``out_dir/trace_<label>.json.gz`` (a Chrome / Perfetto trace). Used by ``apps.bench.quadruped`` and
``apps.bench.buffer`` (``--profile DIR``). ``profile_pack_collect(pack, ...)`` does the same for one stacked
rollout of a pack of runs (``learn.pack``; ``PACK_PHASES``), for ``apps.bench.rollout --pack-runs R --profile``;
``profile_pack_iteration(pack, ...)`` one whole training iteration of a pack, each run's end of rollout (the ISB's
selection) and the interleaved updates labelled apart (``PACK_ITERATION_PHASES``).
"""

from __future__ import annotations

import contextlib
import gzip
import inspect
import shutil
import types
from collections.abc import Callable
from pathlib import Path

import torch
import warp as wp

from learn import rollout
from learn.runner import OnPolicyRunner

PHASES = ("rollout/act", "env/step", "rollout/observe", "rollout/returns", "rollout/end", "update")
"""The runner's steps: policy and capture, the env step, storage and episode sums, returns and advantages, the
hooks and episode statistics after the rollout, the PPO epochs."""

HOOK_PHASES = ("hooks/after_rollout", "hooks/before_update", "hooks/after_grad_step")
"""The buffer hooks' steps (nested in ``rollout/end`` and ``update``): the visited-state insert and the ISB
selection (k-means), the CL-Buffer's segments and first value improvement, its projection step per PPO step."""

PACK_PHASES = (
    "rollout/act",
    "env/step",
    "rollout/observe",
    "restarts/step",
    "restarts/flush",
    "rollout/returns",
    "rollout/take",
)
"""A pack's stacked rollout (``learn.pack.RunPack.collect``): the stacked policy and the states' capture, the
batched env's step, storage and episode sums, the ISB runs' restarts and their one restore into the env, returns
and advantages, each run's block copied into its own storage."""


PACK_ITERATION_PHASES = ("pack/rollout", "pack/collect", "pack/end_rollouts", "pack/update")
"""A pack's training iteration (``RunPack.learn``): its rollout, inside it the stacked collect and the runs' ends
of rollout (``RunPack.end_rollouts``: the ISB's inserts into V and selections, the k-means side by side), then the
runs' interleaved updates."""


def _owners(runner: OnPolicyRunner) -> list[tuple[object, str]]:
    """(object, method) of every labelled phase, in the order of ``PHASES + HOOK_PHASES``."""
    hooks = runner.hooks
    return [
        (runner, "act"),
        (runner.env, "step"),
        (runner, "observe"),
        (runner, "compute_returns"),
        (runner, "end_rollout"),
        (runner.ppo, "update_steps"),
        (hooks, "after_rollout"),
        (hooks, "before_update"),
        (hooks, "after_grad_step"),
    ]


def _pack_phases(pack) -> list[tuple[object, str, str]]:
    """(object or module, function, ``PACK_PHASES`` name) of a pack's phases; a phase of several owners (every
    ISB block's restarts, every run's storage) is one name, its calls summed."""
    return [
        (rollout, "act", "rollout/act"),
        (pack.env, "step", "env/step"),
        (rollout, "observe", "rollout/observe"),
        *[(steps, "step", "restarts/step") for steps in pack.packed],
        (pack, "_flush_restores", "restarts/flush"),
        (rollout, "compute_returns", "rollout/returns"),
        *[(r.storage, "take", "rollout/take") for r in pack.runners],
    ]


@contextlib.contextmanager
def labelled_phases(runner: OnPolicyRunner):
    """The phases' methods wrapped in ``torch.profiler.record_function`` ranges (instance attributes shadow the
    methods; removed on exit). A generator's range spans it from its first step to its end (the update's steps,
    ``PPO.update_steps``, which a run alone takes in one go)."""
    with labelled([(o, a, n) for (o, a), n in zip(_owners(runner), PHASES + HOOK_PHASES, strict=True)]):
        yield


@contextlib.contextmanager
def labelled(phases: list[tuple[object, str, str]]):
    """Each ``owner.attr`` of ``phases`` (owner, attr, name) wrapped in a ``torch.profiler.record_function`` range
    named ``name`` for the context's length: an instance's method shadowed by an instance attribute (removed on
    exit), a module's function replaced (put back on exit)."""

    def label(fn, name):
        if inspect.isgeneratorfunction(fn):

            def steps(*args, **kwargs):
                with torch.profiler.record_function(name):
                    return (yield from fn(*args, **kwargs))

            return steps

        def wrapped(*args, **kwargs):
            with torch.profiler.record_function(name):
                return fn(*args, **kwargs)

        return wrapped

    originals = [getattr(owner, attr) for owner, attr, _ in phases]
    for owner, attr, name in phases:
        setattr(owner, attr, label(getattr(owner, attr), name))
    try:
        yield
    finally:
        for (owner, attr, _), original in zip(phases, originals, strict=True):
            if isinstance(owner, types.ModuleType):
                setattr(owner, attr, original)
            else:
                delattr(owner, attr)


def profile_iteration(runner: OnPolicyRunner, device: str, out_dir: Path, label: str) -> dict[str, float]:
    """One more training iteration of ``runner`` under ``torch.profiler``; writes ``profile_<label>.txt`` and
    ``trace_<label>.json.gz`` into ``out_dir``; returns each phase's host time [ms] as ``profile/<phase>_ms``
    (hook phases only where they ran)."""

    def one_iteration() -> None:
        runner.cfg.iterations = runner.iteration + 1
        runner.learn()

    title = f"one training iteration ({label})"
    with labelled_phases(runner):
        return _profile(one_iteration, device, out_dir, label, title, PHASES + HOOK_PHASES, HOOK_PHASES)


def profile_pack_collect(pack, device: str, out_dir: Path, label: str) -> dict[str, float]:
    """One stacked rollout of ``pack`` (``RunPack.collect``: the device work a rollout graph would record) under
    ``torch.profiler``, its ``PACK_PHASES`` labelled; files and figures as ``profile_iteration``'s."""
    title = f"one stacked rollout of {len(pack.runners)} runs"
    with labelled(_pack_phases(pack)):
        return _profile(pack.collect, device, out_dir, label, title, PACK_PHASES, ("restarts/step",))


def profile_pack_iteration(pack, device: str, out_dir: Path, label: str) -> dict[str, float]:
    """One more training iteration of ``pack`` (eager, its rollout graph set aside: a capture under the profiler
    would fail) under ``torch.profiler``, ``PACK_ITERATION_PHASES`` labelled; files and figures as
    ``profile_iteration``'s. Where a pack's iteration goes beyond the stacked collect."""
    names = PACK_ITERATION_PHASES
    phases = [
        (pack, attr, name)
        for attr, name in zip(("rollout", "collect", "end_rollouts", "update"), names, strict=True)
    ]
    title = f"one training iteration of a pack of {len(pack.runners)} runs"
    captured, pack.captured = pack.captured, None
    for runner in pack.runners:
        runner.cfg.iterations = runner.iteration + 1
    try:
        with labelled(phases):
            return _profile(pack.learn, device, out_dir, label, title, names, ())
    finally:
        pack.captured = captured


def _profile(
    fn: Callable[[], None],
    device: str,
    out_dir: Path,
    label: str,
    title: str,
    phases: tuple[str, ...],
    optional: tuple[str, ...],
) -> dict[str, float]:
    """``fn()`` under ``torch.profiler``; writes ``profile_<label>.txt`` (each of ``phases``' host and device time
    and calls, those of ``optional`` only where they ran, then the top ops) and ``trace_<label>.json.gz``."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.startswith("cuda"):
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    out_dir.mkdir(parents=True, exist_ok=True)
    with torch.profiler.profile(activities=activities) as prof:
        fn()
        wp.synchronize_device(device)
    events = prof.key_averages()
    by_name: dict[str, list] = {}
    for e in events:  # on CUDA a range is two entries: the host's and its gpu_user_annotation (host time 0)
        by_name.setdefault(e.key, []).append(e)
    lines = [f"{title} on {device}", "phase: host ms, device ms (the kernels launched inside it), calls"]
    res = {}
    for name in phases:
        found = by_name.get(name, [])
        if not found and name in optional:
            continue
        host = max((e.cpu_time_total for e in found), default=0.0) / 1e3
        dev = max((getattr(e, "device_time_total", 0.0) for e in found), default=0.0) / 1e3
        calls = max((e.count for e in found), default=0)
        res[f"profile/{name}_ms"] = host
        lines.append(f"  {name:<22} {host:10.1f} {dev:10.1f} {calls:6d}")
    sort = "self_device_time_total" if len(activities) > 1 else "self_cpu_time_total"
    lines += ["", events.table(sort_by=sort, row_limit=40)]
    (out_dir / f"profile_{label}.txt").write_text("\n".join(lines) + "\n")
    trace = out_dir / f"trace_{label}.json"
    prof.export_chrome_trace(str(trace))
    with open(trace, "rb") as src, gzip.open(f"{trace}.gz", "wb") as dst:
        shutil.copyfileobj(src, dst)
    trace.unlink()
    return res
