"""A clean stop on SIGTERM (and on a first Ctrl-C, SIGINT): the iteration in progress finishes, every run writes
its checkpoint, and the training loop returns, so a resume repeats nothing. A grid's time limit (``timeout`` in
``tools/gpu/gpu_grid.sh``, ``apps.experiment`` stopping its children) and a cluster's preemption send SIGTERM;
without this a run lost everything since its last periodic checkpoint. Later SIGTERMs change nothing (``timeout``
signals the whole process group, and ``apps.experiment`` then signals its children again); SIGKILL still stops at
once.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOPPED_EXIT_CODE = 143
"""What a train app exits with after a clean stop on SIGTERM (128 + SIGTERM, as if the signal had ended it)."""
INTERRUPTED_EXIT_CODE = 130
"""The same after Ctrl-C (128 + SIGINT): the first SIGINT stops as SIGTERM does; a second one aborts at once."""
RESUMABLE_EXIT_CODES = {
    0: "done",
    STOPPED_EXIT_CODE: "stopped by SIGTERM, checkpointed (resumable)",
    INTERRUPTED_EXIT_CODE: "stopped by Ctrl-C, checkpointed (resumable)",
}
"""A train app's exit codes that leave nothing to repair (a stopped run resumes next time), as a launcher reports
them (``apps.experiment``, ``apps.ray_launcher``)."""


class StopRequest:
    """``requested`` turns true when SIGTERM or SIGINT arrives inside ``stop_on_sigterm``; ``exit_code`` then says
    which (``STOPPED_EXIT_CODE`` or ``INTERRUPTED_EXIT_CODE``)."""

    def __init__(self) -> None:
        self.requested = False
        self.exit_code = STOPPED_EXIT_CODE


@contextmanager
def stop_on_sigterm(enabled: bool = True) -> Iterator[StopRequest]:
    """Within the block, the first SIGTERM only sets ``requested``. Off (a plain ``StopRequest``) when not
    ``enabled`` or outside the main thread, where Python cannot install a handler; the previous handler is put
    back on leaving."""
    stop = StopRequest()
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    if None in previous.values():  # a handler installed outside Python: cannot be put back, so leave it alone
        yield stop
        return

    def request(signum, frame) -> None:
        if signum == signal.SIGINT:
            if stop.requested and stop.exit_code == INTERRUPTED_EXIT_CODE:  # Ctrl-C twice: abort now
                raise KeyboardInterrupt
            print(
                "\ninterrupted: finishing the iteration and checkpointing (Ctrl-C again aborts)", flush=True
            )
            stop.exit_code = INTERRUPTED_EXIT_CODE
        stop.requested = True

    for sig in previous:
        signal.signal(sig, request)
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
