"""What both CUDA graphs of a training iteration (``learn.captured_rollout``, ``learn.captured_update``) need around
their capture: torch's host syncs counted before it, and torch put back after a capture that failed.

A capture that fails inside ``torch.cuda.graph`` leaves torch mid-capture: ``capture_end`` raises before the
current stream is switched back and before the CUDA generators leave their capture mode, after which the next
draw from them fails. ``restored_on_failure`` undoes both.
"""

from __future__ import annotations

import contextlib
import warnings

import torch


def count_host_syncs(fn) -> int:
    """Host syncs torch reports while ``fn`` runs (its sync debug mode; Warp's own are not seen); 0 without
    CUDA."""
    if not torch.cuda.is_available():
        fn()
        return 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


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
            raise UnrecoverableCapture(f"torch's CUDA generator did not recover from a failed graph capture ({e}); "
                               "train without the CUDA graph flags") from e  # fmt: skip
        raise
