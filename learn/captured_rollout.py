"""The runner's rollout replayed as one CUDA graph: policy, env steps, storage writes and returns (grid issue: at
1024 quadruped envs the rollout's torch ops cost ~4 ms per step around the physics, and the drone's 100-env step
is nothing but launches).

What a replay does is what ``OnPolicyRunner.collect`` does: ``begin_rollout``, ``num_steps`` act / env step /
observe, ``compute_returns``. The graph is recorded from that code at the second rollout (the first runs eagerly:
it compiles the env's kernels and sets up cuBLAS), on the env's stream, which torch already uses (the stream policy
of ``sim.env_base``); Warp is told of the capture so that its solvers record into it too. A replay reads and writes
fixed addresses, so everything the rollout touches lives in buffers allocated once and written in place: the
env's outputs and state, the storage, the runner's episode sums, the policy's parameters and normaliser. The
action noise comes from the run's own CUDA generator, which the graph is told of and advances at every replay.

The same holds for a pack of runs (``learn.pack``), whose stacked rollout of all its runs is one graph: what is
recorded is a ``RolloutOwner``'s ``collect`` -- a runner's, or a pack's.

Only where nothing in the rollout needs the host between steps: one process (no torchrun), an env that declares
``graph_safe_step`` (``sim.protocol.GraphSafeStep``), and buffer hooks whose per-step work is device-only
(``RunnerHooks.steps_graph_safe``: none, or the ISB's restarts, which draw from a generator the graph advances and
an ISB tensor it reads in place; a new ISB size records the rollout again). Otherwise, or when the capture fails,
the rollout runs eagerly and a note says why.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from learn import distributed
from learn.graph_capture import UnrecoverableCapture, host_sync_sites, restored_on_failure
from sim.protocol import GraphSafeStep, supports

if TYPE_CHECKING:
    from learn.hooks import RunnerHooks
    from learn.storage import RolloutStorage


class RolloutOwner(Protocol):
    """What owns a rollout a graph may record: a run (``learn.runner.OnPolicyRunner``) or a pack of runs
    (``learn.pack.RunPack``)."""

    device: str
    env: object
    hooks: RunnerHooks
    """The buffer hooks of the rollout (a pack's: ``learn.hooks.HookGroup`` of its runs')."""

    def collect(self) -> None:
        """The rollout's device work, what a graph records."""

    def graph_generators(self) -> list[torch.Generator]:
        """The generators the rollout draws from besides torch's default one."""

    def graph_storages(self) -> list[RolloutStorage]:
        """The storages a rollout fills (a replay sets their step counters, which only the host keeps)."""

    def graph_host_objects(self) -> dict[str, object]:
        """The objects whose attributes the rollout's Python side reads and writes, by name (``host_footprint``)."""

    def graph_tensors(self) -> dict[str, torch.Tensor]:
        """The parameters and statistics of the policies the rollout evaluates, by name."""


WARMUP_ROLLOUTS = 1
"""The run's first rollouts: eager and not checked for host syncs (kernel compilation, cuBLAS set-up, lazily
made tensors: on an H200 the first drone rollout synchronised once, the later ones not at all)."""

EAGER_ROLLOUTS = 1
"""Eager rollouts, checked for host syncs, before each capture (after the warm-up, and after the hooks' key
moves)."""

_noted: set[str] = set()


def _note(text: str) -> None:
    """Print a note once per process (a pack of runs would print it once per run)."""
    if text not in _noted:
        _noted.add(text)
        print(f"note: {text}", flush=True)


PER_ROLLOUT = {"rollout.t", "rollout.pending", "storage.step", "hooks_rollout.t", "hooks_restarts.t"}
"""Host-side values a rollout may change: its step counters (set again after every replay, or at the start of
every rollout: the ISB's row counter) and the pending step; in a pack, the same of every run (``run<k>.`` before
the name) and of the pack's packed steps (``pack<i>.``)."""


def _per_rollout(name: str) -> bool:
    return re.sub(r"^(run|pack)\d+\.", "", name) in PER_ROLLOUT


def host_footprint(owner: RolloutOwner) -> dict[str, tuple]:
    """What a recorded rollout relies on staying put on the host, by name: every attribute of the owner's host
    objects (a runner, its rollout sums, storage, env and hooks; a pack's and every run's) and the policies'
    tensors -- tensors and Warp arrays by identity and address, plain values by value, anything else (NumPy
    arrays as "host") by identity. A replay runs no Python, so a rollout that changes any of these (beyond
    ``PER_ROLLOUT``) cannot be replayed."""
    import warp as wp

    def mark(v) -> tuple:
        if isinstance(v, torch.Tensor):
            return ("tensor", id(v), v.data_ptr())
        if isinstance(v, wp.array):
            return ("array", id(v), v.ptr)
        if isinstance(v, np.ndarray):
            return ("host", id(v))
        if v is None or isinstance(v, (bool, int, float, str)):
            return ("value", v)
        return ("object", id(v))

    out = {
        f"{part}.{k}": mark(v)
        for part, obj in owner.graph_host_objects().items()
        for k, v in vars(obj).items()
    }
    out.update({k: mark(t) for k, t in owner.graph_tensors().items()})
    return out


def footprint_changes(before: dict[str, tuple], after: dict[str, tuple]) -> list[str]:
    """Names whose footprint differs (or appeared / went), ``PER_ROLLOUT`` aside."""
    names = before.keys() | after.keys()
    return sorted(k for k in names if not _per_rollout(k) and before.get(k) != after.get(k))


def _torch_version() -> tuple[int, int]:
    major, minor = torch.__version__.split(".")[:2]
    return int(major), int(minor)


def rollout_graph_blocker(owner: RolloutOwner) -> str | None:
    """Why the owner's rollout cannot be one CUDA graph, or None when it can."""
    if torch.device(owner.device).type != "cuda":
        return f"the rollout graph needs CUDA; the run is on {owner.device}"
    if distributed.active():
        return "no rollout graph under torchrun"
    if not (supports(owner.env, GraphSafeStep) and owner.env.graph_safe_step):
        return f"{type(owner.env).__name__} does not declare a graph-safe step"
    wp_device = owner.env.warp_device
    if _torch_version() >= (2, 12) and wp_device.is_cuda and wp_device.stream.is_blocking:
        return f"torch {torch.__version__} does not capture on Warp's blocking stream"
    if not owner.hooks.steps_graph_safe():
        return f"the buffer hooks ({type(owner.hooks).__name__}) do host work between env steps"
    return None


def captured_rollout_for(owner: RolloutOwner) -> CapturedRollout | None:
    """A ``CapturedRollout`` of the owner where its rollout can be one graph; else None, with a note."""
    reason = rollout_graph_blocker(owner)
    if reason is not None:
        _note(f"{reason}: the rollout runs eagerly")
        return None
    return CapturedRollout(owner)


class CapturedRollout:
    """Runs ``owner.collect`` eagerly ``WARMUP_ROLLOUTS`` + ``EAGER_ROLLOUTS`` times, then records it and replays
    the graph; after the hooks' ``graph_key`` moves, one eager rollout again (the new per-step work runs once
    before it is recorded)."""

    def __init__(self, owner: RolloutOwner):
        reason = rollout_graph_blocker(owner)
        if reason is not None:
            raise ValueError(reason)
        self.owner = owner
        self.graph: torch.cuda.CUDAGraph | None = None
        self.failed: str | None = None
        """Why the graph was given up (capture or replay error), after which the rollout stays eager."""
        self.rollouts = 0
        self.eager_since_key = 0
        """Eager rollouts since the hooks' key last moved (or since the start)."""
        self.key: tuple = owner.hooks.graph_key()
        """The hooks' ``graph_key`` the graph was (or will be) recorded with."""
        self.recaptures = 0
        self.synced_before = False
        """Whether a checked rollout synchronised with the host already (the next such one ends the graph)."""
        self._warp_graph = None  # Warp's record of the capture (keeps the kernel modules it launched loaded)

    def run(self) -> None:
        """One rollout's device work into the owner's storages and episode sums."""
        key = self.owner.hooks.graph_key()
        if key != self.key:
            if self.graph is not None:
                self.recaptures += 1
            self.graph, self._warp_graph, self.key, self.eager_since_key = None, None, key, 0
            self.synced_before = False  # new per-step work: a one-time sync of its own is forgiven once too
        if self.graph is None and self.failed is None and self.eager_since_key >= EAGER_ROLLOUTS:
            self._capture()
        if self.graph is not None and not self._replay():
            self.graph = None
        if self.graph is None:
            self._eager()
        self.rollouts += 1

    def _eager(self) -> None:
        """``collect`` eagerly; the one before a capture also counts torch's host syncs (a capture would fail on
        the first, leaving torch's generators mid-capture). Syncs in two checked rollouts keep the rollout eager;
        after the first, the next is checked again (a one-time sync, such as a path's lazy set-up the first time
        the ISB restarts envs, costs one eager rollout, not the graph). The run's warm-up rollouts are neither
        counted nor checked."""
        owner = self.owner
        warming_up = self.rollouts < WARMUP_ROLLOUTS
        if self.failed is not None or warming_up or self.eager_since_key + 1 < EAGER_ROLLOUTS:
            owner.collect()
        else:
            sites = host_sync_sites(owner.collect)
            if sites:
                why = f"the eager rollout synchronised with the host {len(sites)} times, first at {sites[0]}"
                if not self.synced_before:  # maybe a first use (a lazy set-up): check the next one too
                    self.synced_before = True
                    _note(f"{why}; the next rollout is checked again")
                    return
                self._give_up(why)
        if not warming_up:
            self.eager_since_key += 1

    def _replay(self) -> bool:
        """Launch the graph; a launch the driver refuses (the first one tells) ends the graph for the run."""
        try:
            self.graph.replay()
        except RuntimeError as e:
            self._give_up(f"replay: {type(e).__name__}: {e}")
            return False
        for storage in self.owner.graph_storages():
            storage.step = storage.num_steps  # the Python side of the steps ran once, at the capture
        return True

    def _capture(self) -> None:
        """Record ``collect`` (a capture runs nothing on the device). On failure the host-side state, torch's
        stream and generators are put back as they were before it (``learn.graph_capture``) and the rollout stays
        eager."""
        import warp as wp

        owner, env = self.owner, self.owner.env
        wp_device = env.warp_device
        stream = wp.stream_to_torch(wp_device.stream)  # the env's stream, which torch uses (sim.env_base)
        saved_host = _host_state(owner)
        before = host_footprint(owner)
        graph = torch.cuda.CUDAGraph()
        try:
            with restored_on_failure(owner.device, owner.graph_generators()):
                for generator in owner.graph_generators():  # torch registers the default one itself
                    graph.register_generator_state(generator)
                with (
                    env.graph_recording(),
                    torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"),
                    wp.ScopedCapture(device=wp_device, stream=wp_device.stream, external=True) as cap,
                ):
                    owner.collect()
        except UnrecoverableCapture:
            raise
        except Exception as e:  # any other capture error means: stay eager (torch itself is back in order)
            _put_back(saved_host)
            self._give_up(f"{type(e).__name__}: {e}")
            return
        wp.synchronize_device(wp_device)
        changed = footprint_changes(before, host_footprint(owner))
        if changed:
            _put_back(saved_host)
            self._give_up(f"the rollout changed host-side state a replay would not: {', '.join(changed)}")
            return
        self.graph, self._warp_graph = graph, cap.graph

    def _give_up(self, why: str) -> None:
        """No graph from here on: the storage is emptied and the rollout runs eagerly (a failed capture ran nothing
        on the device; a refused replay, at most part of one rollout)."""
        self.failed = why
        for storage in self.owner.graph_storages():
            storage.clear()
        _note(f"no CUDA graph of the rollout ({why}); the rollout runs eagerly")


def _host_state(owner: RolloutOwner) -> list[tuple[object, dict]]:
    """A shallow copy of the attributes of the objects ``host_footprint`` looks at, to undo what the Python side
    of a capture that is not kept changed (counters, swapped buffers)."""
    return [(obj, dict(vars(obj))) for obj in owner.graph_host_objects().values()]


def _put_back(saved: list[tuple[object, dict]]) -> None:
    for obj, attributes in saved:
        vars(obj).clear()
        vars(obj).update(attributes)
