"""How every kth process turns the signals that ask it to stop into ``KeyboardInterrupt``.

Ctrl-C (SIGINT), ``kill`` (SIGTERM) and a closed terminal (SIGHUP) all end in the same clean path: a node
closes its session and record, the launcher stops its children, a sweep goes on later from its last
checkpoint.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def interrupt(signum, frame) -> None:
    """A signal handler that raises ``KeyboardInterrupt``."""
    raise KeyboardInterrupt


@contextmanager
def handled(handler, signals: tuple[signal.Signals, ...] = STOP_SIGNALS) -> Iterator[None]:
    """Inside: ``handler`` (a function, or ``signal.SIG_IGN``) for ``signals``, restored on leaving. Signals are
    the main thread's: elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, previous in old.items():
            signal.signal(s, previous)
