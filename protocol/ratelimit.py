"""A log line per kind of event at a bounded rate, however fast the events come.

:class:`RateLimit` decides which events of a kind get a line: up to ``burst`` of them in any
``interval_s``; the others are counted and the next line says how many it stands for. A
sender repeating an input (a MAVLink command, an invalid message) writes a bounded log,
and a normal flight's few events each keep their own line.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["RateLimit"]


class RateLimit:
    """Up to ``burst`` lines per kind in any ``interval_s`` [s] (thread-safe).

    :param clock: monotonic clock [s]; injectable for tests.
    """

    def __init__(self, interval_s: float = 5.0, burst: int = 1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not interval_s >= 0 or burst < 1:
            raise ValueError(f"interval_s {interval_s!r} must be >= 0 and burst {burst!r} >= 1")
        self.interval_s = float(interval_s)
        self.burst = int(burst)
        self._clock = clock
        self._lock = threading.Lock()
        self._lines: dict[str, list[float]] = {}  # kind -> when its recent lines were
        self._unlogged: dict[str, int] = {}  # kind -> events since its last line

    def allow(self, kind: str) -> int | None:
        """Account one event of ``kind``: the number of events its line stands for (1, or
        more when events went unlogged since the last one), or None: no line now."""
        now = self._clock()
        with self._lock:
            n = self._unlogged.get(kind, 0) + 1
            recent = [t for t in self._lines.get(kind, ()) if now - t < self.interval_s]
            if len(recent) >= self.burst:
                self._unlogged[kind] = n
                self._lines[kind] = recent
                return None
            recent.append(now)
            self._lines[kind] = recent
            self._unlogged.pop(kind, None)
            return n
