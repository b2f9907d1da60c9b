"""What the CUDA graphs of a training iteration (``learn.captured_rollout``, ``learn.captured_update``,
``buffer.cl_step``) need around their capture: torch's host syncs counted before it, torch put back after a
capture that failed, and the recipe for recording an optimiser step (``record_step``).

A capture that fails inside ``torch.cuda.graph`` leaves torch mid-capture: ``capture_end`` raises before the
current stream is switched back and before the CUDA generators leave their capture mode, after which the next
draw from them fails. ``restored_on_failure`` undoes both.
"""

from __future__ import annotations

import contextlib
import traceback
import warnings
from pathlib import Path

import torch


def count_host_syncs(fn) -> int:
    """Host syncs torch reports while ``fn`` runs (its sync debug mode; Warp's own are not seen); 0 without
    CUDA."""
    return len(host_sync_sites(fn))


_HERE = Path(__file__).resolve()
_PROJECT = _HERE.parents[1]

SYNC_WARNING = "called a synchronizing CUDA operation"
"""The text of torch's sync debug warning (c10's ``warn_or_error_on_sync``); other warnings are not syncs."""


def _project_frames(stack: list[traceback.FrameSummary], depth: int = 3) -> str:
    """The innermost ``depth`` frames of this project's code in ``stack`` (not this module, not installed
    packages), innermost first, as ``path:line (function)``; the innermost frame of all where none is ours."""

    def ours(frame: traceback.FrameSummary) -> Path | None:
        path = Path(frame.filename).resolve()
        inside = path.is_relative_to(_PROJECT) and "site-packages" not in path.parts
        return path.relative_to(_PROJECT) if inside and path != _HERE else None

    frames = [(ours(f), f) for f in stack]
    mine = [(rel, f) for rel, f in frames if rel is not None][-depth:][::-1]
    return " <- ".join(f"{rel or f.filename}:{f.lineno} ({f.name})" for rel, f in mine or frames[-1:])


def host_sync_sites(fn) -> list[str]:
    """Where torch reported a host sync while ``fn`` ran (its sync debug mode; Warp's own are not seen): per sync,
    the Python frames of this project that made the op (``_project_frames``), so that a refused rollout graph
    says which line to fix; [] without CUDA."""
    if not torch.cuda.is_available():
        fn()
        return []
    sites: list[str] = []

    def record(message, category, filename, lineno, file=None, line=None) -> None:
        if SYNC_WARNING in str(message):
            sites.append(_project_frames(traceback.extract_stack()[:-1]))

    with warnings.catch_warnings():  # puts warnings.showwarning back on exit
        warnings.simplefilter("always")
        warnings.showwarning = record
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sites


class UnrecoverableCapture(RuntimeError):
    """A failed capture left torch's CUDA generator unusable: training cannot go on in this process."""


@contextlib.contextmanager
def restored_on_failure(device: str | torch.device, generators: list[torch.Generator] = ()):
    """Run a capture; if it raises, torch's current stream and the CUDA generators (the device's default one and
    ``generators``) are put back as they were before, one draw checks the default generator, and the error goes
    on. Where the generators cannot be put back, ``UnrecoverableCapture`` says so."""
    device = torch.device(device)
    stream = torch.cuda.current_stream(device)
    all_generators = [torch.cuda.default_generators[device.index or 0], *generators]
    saved = [g.clone_state() for g in all_generators]
    try:
        yield
    except BaseException:
        torch.cuda.set_stream(stream)
        for g, state in zip(all_generators, saved, strict=True):
            g.graphsafe_set_state(state)
        try:
            torch.randn(1, device=device)
        except RuntimeError as e:
            raise UnrecoverableCapture(
                f"torch's CUDA generator did not recover from a failed graph capture ({e}); "
                "train without the CUDA graph flags"
            ) from e
        raise


class CaptureFailed(RuntimeError):
    """A step's capture failed before anything was stepped (the warm-up is undone, torch is back in order)."""


WARMUP_STEPS = 3
"""Eager steps on the capture stream before capturing (torch's CUDA-graph recipe)."""


def record_step(step, tracked: list[torch.Tensor], device: torch.device, optimizer: torch.optim.Optimizer):
    """``step`` (no arguments; it runs a backward pass and ``optimizer.step()`` on static tensors) as a CUDA
    graph. First ``WARMUP_STEPS`` eager steps (cuBLAS handles, autograd's buffers, Adam's state), after which
    every tensor in ``tracked`` -- what a step changes: parameters, optimiser state, the step's outputs -- is put
    back, so the warm-up leaves no trace; then the gradients are dropped (the graph allocates its own) and one
    step is recorded. ``CaptureFailed`` when the capture fails.

    Warm-up and capture run on the current stream, where the graph will replay: a graph keeps the cuBLAS
    workspace of the stream it was captured on, so graphs captured on one stream (torch's default capture
    stream) must never replay at the same time. A pack's runs replay theirs concurrently, each on its own stream
    (``learn.pack.RunStreams``): each run's graphs then own its stream's workspace."""
    keep = [t.detach().clone() for t in tracked]
    with torch.cuda.device(device):
        current = torch.cuda.current_stream()
        # the legacy default stream cannot capture: then a side stream of its own
        stream = current if current != torch.cuda.default_stream() else torch.cuda.Stream()
        stream.wait_stream(current)
        try:
            with torch.cuda.stream(stream):
                try:
                    for _ in range(WARMUP_STEPS):
                        step()
                finally:
                    with torch.no_grad():
                        for t, v in zip(tracked, keep, strict=True):
                            t.copy_(v)
                optimizer.zero_grad(set_to_none=True)
            graph = torch.cuda.CUDAGraph()
            try:
                with restored_on_failure(device), torch.cuda.graph(graph, stream=stream):
                    step()
            except UnrecoverableCapture:
                raise
            except Exception as e:
                raise CaptureFailed(f"{type(e).__name__}: {e}") from e
        finally:
            current.wait_stream(stream)
    return graph


class StepGuard:
    """Saves ``tensors`` before a step and keeps the step only where a device flag says so, in a few kernels: per
    (device, dtype) group one concatenation saves them, and one concatenation, one ``where`` and one foreach copy
    put them back (a ``where`` and a copy per tensor took ~100 kernels per minibatch for the drone's 52 parameter
    and Adam tensors). ``where`` selects bit for bit and passes no NaN of the rejected step on."""

    def __init__(self, tensors: list[torch.Tensor]):
        groups: dict[tuple, list[torch.Tensor]] = {}
        for t in tensors:
            groups.setdefault((t.device, t.dtype), []).append(t)
        self.groups = []
        """(tensors, their sizes, the flat buffer ``save`` writes) per group."""
        for ts in groups.values():
            sizes = [t.numel() for t in ts]
            self.groups.append((ts, sizes, torch.empty(sum(sizes), dtype=ts[0].dtype, device=ts[0].device)))

    def save(self) -> None:
        for ts, _, saved in self.groups:
            torch.cat([t.reshape(-1) for t in ts], out=saved)

    def keep_if(self, ok: torch.Tensor) -> None:
        """Every tensor as it is now where ``ok`` (a 0-dim bool tensor), else as ``save`` found it."""
        for ts, sizes, saved in self.groups:
            chosen = torch.where(ok.to(saved.device), torch.cat([t.reshape(-1) for t in ts]), saved)
            parts = chosen.split(sizes)
            torch._foreach_copy_(ts, [part.view_as(t) for part, t in zip(parts, ts, strict=True)])


def adam_state_tensors(opt: torch.optim.Adam, device: torch.device, capture: bool) -> list[torch.Tensor]:
    """Adam's per-parameter tensors (step, exp_avg, exp_avg_sq of every parameter, in order), created now where
    its first step would create them (zero moments, step 0), so that a graph and a guard see all of them; with
    ``capture`` the step counts live on ``device`` and the groups are ``capturable``."""
    if any(g["amsgrad"] or g["weight_decay"] or g["maximize"] for g in opt.param_groups):
        raise ValueError("a captured step expects a plain Adam")
    tensors = []
    for group in opt.param_groups:
        group["capturable"] = capture
        for p in group["params"]:
            st = opt.state[p]
            if not st:
                st["step"] = torch.tensor(0.0)
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            st["step"] = st["step"].detach().to(device if capture else "cpu", torch.float32)
            tensors += [st["step"], st["exp_avg"], st["exp_avg_sq"]]
    return tensors


def eager_adam(opt: torch.optim.Adam) -> None:
    """Adam back in its eager form after a captured one or a checkpoint of one: host step counts, not
    capturable (a CUDA run's optimiser then also loads on the CPU)."""
    for group in opt.param_groups:
        group["capturable"] = False
    for st in opt.state.values():
        if "step" in st:
            st["step"] = st["step"].detach().to("cpu", torch.float32)
