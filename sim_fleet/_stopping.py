"""Ending a long run early on SIGINT or SIGTERM, with its partial report.

A Ctrl-C in the middle of ``vgm soak``, ``vgm loadtest`` or ``vgm durability`` should
not raise wherever the main thread happens to be (closing sessions under a simulation
that goes on, losing everything measured): :func:`stop_on_signals` turns the signal
into a flag that the run's loop checks, so the run ends its loop, stops what it
started in order and writes what it has.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stop(threading.Event):
    """Set by the first SIGINT or SIGTERM; ``signum`` says which."""

    signum: int | None = None

    @property
    def exit_code(self) -> int:
        """The shell's code for a run ended by ``signum``: 128 + N (130 for SIGINT, 143 for SIGTERM); 0 if unset."""
        return 128 + self.signum if self.signum is not None else 0


@contextlib.contextmanager
def stop_on_signals(signals=SIGNALS) -> Iterator[Stop]:
    """Yields a :class:`Stop` that ``signals`` set instead of their usual effect; the previous handlers
    come back on exit. Off the main thread (where Python cannot install handlers) the flag is never
    set by a signal, but can still be set by hand."""
    stop = Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame) -> None:
        if stop.signum is None:
            stop.signum = signum
        # Event.set takes the lock that the interrupted main thread may hold (inside stop.wait): set
        # it from another thread, which waits for that lock instead of deadlocking on it.
        threading.Thread(target=stop.set, name="stop-on-signal", daemon=True).start()

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
