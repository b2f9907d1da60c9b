"""A clean stop on SIGTERM: the iteration in progress finishes, every run writes its checkpoint, and the training
loop returns, so a resume repeats nothing. A grid's time limit (``timeout`` in ``scripts/gpu_grid.sh``,
``apps.experiment`` stopping its children) and a cluster's preemption send SIGTERM; without this a run lost
everything since its last periodic checkpoint. Later SIGTERMs change nothing (``timeout`` signals the whole
process group, and ``apps.experiment`` then signals its children again); SIGKILL still stops at once.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOPPED_EXIT_CODE = 143
"""What a train app exits with after a clean stop (128 + SIGTERM, as if the signal had ended it)."""


class StopRequest:
    """``requested`` turns true when SIGTERM arrives inside ``stop_on_sigterm``."""

    def __init__(self) -> None:
        self.requested = False


@contextmanager
def stop_on_sigterm(enabled: bool = True) -> Iterator[StopRequest]:
    """Within the block, the first SIGTERM only sets ``requested``. Off (a plain ``StopRequest``) when not
    ``enabled`` or outside the main thread, where Python cannot install a handler; the previous handler is put
    back on leaving."""
    stop = StopRequest()
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous is None:  # a handler installed outside Python: cannot be put back, so leave it alone
        yield stop
        return

    def request(signum, frame) -> None:
        stop.requested = True

    signal.signal(signal.SIGTERM, request)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGTERM, previous)
