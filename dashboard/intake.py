"""The dashboard's intake: the stream subscribers' zenoh ring buffers drained on the
bridge's own thread, the swarm's own agents first and strangers within a budget
(:class:`Intake`; :class:`dashboard.bridge.ZenohBridge` runs it every frame period)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from protocol.codec import DropCounter
from protocol.session import drain

__all__ = ["Intake"]


def _key_node(key: str) -> str | None:
    """The id in ``swarm/<s>/agent/<id>/...`` or ``swarm/<s>/mission/<id>``, None for a
    swarm-wide key (truth, status)."""
    parts = key.split("/", 4)
    return parts[3] if len(parts) > 3 else None


class Intake:
    """The stream subscribers' ring buffers and what takes their samples, on one thread.

    :meth:`take` drains every buffer and keeps the newest sample of each key waiting; it
    then hands the waiting samples to their handlers within ``budget_s`` of wall time:
    first those of the swarm-wide keys and of agents that hold a liveliness token (which a
    stranger cannot fake under the router's ACL; on a stream added with ``every=True``
    each of their samples, in order: telemetry, whose QP times are counted), then the rest,
    the longest waiting first. What the budget leaves waits for the next call, replaced by
    anything newer on its key; at most ``max_waiting`` keys wait, a sample of a key beyond
    them is dropped and counted (reason ``backlog``). So the work per call is bounded,
    whatever the rate or number of senders, and the swarm's own agents are never behind.

    ``taken`` counts the samples drained, ``superseded`` those a newer sample on the same
    key replaced before they were looked at; a handler that raises is counted in ``drops``
    (reason ``handler_failed``) and the others go on.
    """

    def __init__(self, drops: DropCounter, budget_s: float, max_waiting: int,
                 priority: Callable[[], set[str]] = set,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.drops = drops
        self.budget_s = float(budget_s)
        self.max_waiting = int(max_waiting)
        self.priority = priority
        self.clock = clock
        self.streams: list[tuple[Any, Callable[[Any], None], bool]] = []
        self.waiting: dict[str, tuple[Any, Callable[[Any], None]]] = {}
        self.taken = 0
        self.superseded = 0

    def add(self, subscriber: Any, handler: Callable[[Any], None], every: bool = False) -> None:
        self.streams.append((subscriber, handler, every))

    def take(self, share: float = 1.0) -> int:
        """Drain every stream once and handle what ``share`` of the budget allows; returns
        how many samples were handled."""
        t_end = self.clock() + share * self.budget_s
        first = self.priority()
        urgent: list[tuple[Any, Callable[[Any], None]]] = []
        for sub, handler, every in self.streams:
            for sample in drain(sub):
                self.taken += 1
                key = str(sample.key_expr)
                node = _key_node(key)
                if every and (node is None or node in first):
                    urgent.append((sample, handler))
                elif key in self.waiting:
                    self.superseded += 1
                    self.waiting[key] = (sample, handler)
                elif len(self.waiting) < self.max_waiting:
                    self.waiting[key] = (sample, handler)
                else:
                    self.drops.drop("backlog", f"{len(self.waiting)} keys wait already")
        for key, item in list(self.waiting.items()):
            node = _key_node(key)
            if node is None or node in first:
                urgent.append(item)
                del self.waiting[key]
        for sample, handler in urgent:
            self._handle(sample, handler)
        handled = len(urgent)
        while self.waiting and self.clock() < t_end:
            key = next(iter(self.waiting))
            self._handle(*self.waiting.pop(key))
            handled += 1
        return handled

    def _handle(self, sample: Any, handler: Callable[[Any], None]) -> None:
        try:
            handler(sample)
        except Exception as exc:  # no input may end the intake: counted
            self.drops.drop("handler_failed", f"{type(exc).__name__}: {exc}"[:300])
