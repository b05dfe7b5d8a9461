"""Clean shutdown on SIGINT/SIGTERM, shared by every process's main thread."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_on_signals(
    stop: threading.Event | None = None, also: Callable[[int], None] | None = None
) -> Iterator[threading.Event]:
    """Set (and yield) ``stop`` on SIGINT/SIGTERM while the block runs; ``also(signum)`` is
    called too (e.g. to forward the signal to a child). The previous handlers come back on
    exit. Main thread only (Python installs signal handlers there)."""
    event = stop if stop is not None else threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        event.set()
        if also is not None:
            also(signum)

    previous = {s: signal.signal(s, on_signal) for s in SIGNALS}
    try:
        yield event
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
