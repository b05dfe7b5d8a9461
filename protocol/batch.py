"""Plan batches: the router gathers every agent's plans and sends them on as one message
per interval, so each agent receives a few messages a second instead of N x 5.

With N agents each one otherwise receives N - 1 plans per period, each its own zenoh
message, mostly its own socket read, wake-up of zenoh's receive thread and Python sample:
at 64 agents about 20 000 deliveries a second on two cores,
which is most of what stops a 64-agent swarm from running in real time
(docs/architecture.md, "Scale"). With batches the router takes every plan once
(:class:`PlanBatcher`, ``swarm router --batch-plans S``) and every ``S`` seconds
publishes, per swarm, the plans that arrived since on ``swarm/<s>/plans``; agents started
with ``--plan-batches`` subscribe to that key instead of ``agent/*/plan``. A plan is then
up to ``S`` (default 0.05 s) later at its neighbours; the neighbour table evaluates plans at
absolute time, so a later plan is still exact, only older.

Payload (msgpack): ``{"v": 1, "plans": [[key, payload], ...]}``, each ``payload`` the
plan's own codec bytes as published on ``key``; at most :data:`MAX_BATCH_PLANS` entries.
Receivers validate every entry exactly like a sample on ``key`` (codec, sender = id in the
key); the batch frame itself is checked by :func:`unpack_batch`. The router forwards bytes
only: it never decodes a plan, and keeps the newest plan per key within one interval.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import msgpack
import zenoh

from protocol import keys
from protocol.codec import MAX_PAYLOAD_BYTES, payload_bytes
from protocol.errors import ProtocolError
from protocol.session import declare_stream_publisher, drain

__all__ = ["BATCH_VERSION", "MAX_BATCH_PLANS", "PlanBatcher", "pack_batch", "unpack_batch"]

log = logging.getLogger(__name__)

BATCH_VERSION = 1
MAX_BATCH_PLANS = 1024  # entries per batch at most (more agents than any swarm here)
MAX_BATCH_BYTES = 4 * 1024 * 1024
PLAN_QUEUE = 16384  # plans zenoh holds between two flushes (the oldest dropped when full)


def pack_batch(items: list[tuple[str, bytes]]) -> bytes:
    """One batch of ``(key, payload)`` plans."""
    if len(items) > MAX_BATCH_PLANS:
        raise ValueError(f"{len(items)} plans in one batch (max {MAX_BATCH_PLANS})")
    return msgpack.packb({"v": BATCH_VERSION, "plans": [[k, p] for k, p in items]},
                         use_bin_type=True)


def unpack_batch(payload: Any) -> list[tuple[str, bytes]]:
    """The ``(key, payload)`` entries of a batch.

    :raises ProtocolError: not a batch of this version, too large, or an entry that is not a
        ``[str, bytes]`` pair (entries are validated one by one by the receiver).
    """
    data = payload_bytes(payload)
    if len(data) > MAX_BATCH_BYTES:
        raise ProtocolError(f"plan batch of {len(data)} bytes (max {MAX_BATCH_BYTES})")
    try:
        obj = msgpack.unpackb(data, raw=False, max_array_len=MAX_BATCH_PLANS,
                              max_map_len=8, max_bin_len=MAX_PAYLOAD_BYTES)
    except Exception as exc:  # msgpack raises many types
        raise ProtocolError(f"plan batch is not msgpack ({type(exc).__name__})") from None
    if type(obj) is not dict or obj.get("v") != BATCH_VERSION or len(obj) != 2:
        raise ProtocolError(f"plan batch must be {{'v': {BATCH_VERSION}, 'plans': [...]}}")
    plans = obj.get("plans")
    if type(plans) is not list:
        raise ProtocolError("plan batch: 'plans' must be a list")
    out: list[tuple[str, bytes]] = []
    for entry in plans:
        if (type(entry) is not list or len(entry) != 2 or type(entry[0]) is not str
                or type(entry[1]) is not bytes):
            raise ProtocolError("plan batch: every entry must be [key, payload bytes]")
        out.append((entry[0], entry[1]))
    return out


class PlanBatcher:
    """In the router process: gather ``swarm/*/agent/*/plan`` and publish per swarm every
    ``interval_s`` the plans that arrived since (newest per key) on ``swarm/<s>/plans``.

    :param session: the router's own session.
    :param interval_s: batch interval [s].
    :param on_error: called with a message for a plan on a key that is not a plan key
        (never raised on zenoh's thread).
    """

    def __init__(self, session: zenoh.Session, interval_s: float = 0.05,
                 on_error: Callable[[str], None] | None = None) -> None:
        if not 0.005 <= interval_s <= 1.0:
            raise ValueError(f"batch interval {interval_s!r} s outside 0.005..1")
        self.session = session
        self.interval_s = float(interval_s)
        self._on_error = on_error or (lambda m: log.warning("%s", m))
        self._lock = threading.Lock()
        self._pending: dict[str, dict[str, bytes]] = {}  # swarm -> key -> payload
        self._pubs: dict[str, Any] = {}
        self._stop = threading.Event()
        self.received = 0
        self.batches = 0
        # A channel, not a callback: zenoh's receive threads route every message of every
        # link; a Python callback on them waits for the GIL (held by this process's batcher
        # thread, or by a thread the OS has not scheduled) and so stalls routing for all.
        self._sub = session.declare_subscriber("swarm/*/agent/*/plan",
                                               zenoh.handlers.RingChannel(PLAN_QUEUE))
        self._thread = threading.Thread(target=self._loop, name="plan-batcher", daemon=True)

    def _take(self) -> None:
        """Move every plan zenoh holds for us into the pending batches (newest per key)."""
        for sample in drain(self._sub):
            key = str(sample.key_expr)
            try:
                swarm = keys.parse_key(key).swarm
            except ProtocolError as exc:
                self._on_error(f"plan batcher: {exc}")
                continue
            self.received += 1
            self._pending.setdefault(swarm, {})[key] = sample.payload.to_bytes()

    def flush(self) -> int:
        """Publish what arrived since the last flush; returns how many batches went out."""
        with self._lock:
            self._take()
            pending, self._pending = self._pending, {}
        n = 0
        for swarm, plans in pending.items():
            pub = self._pubs.get(swarm)
            if pub is None:
                pub = self._pubs[swarm] = declare_stream_publisher(
                    self.session, keys.plan_batch_key(swarm))
            items = list(plans.items())
            for i in range(0, len(items), MAX_BATCH_PLANS):
                pub.put(pack_batch(items[i:i + MAX_BATCH_PLANS]))
                n += 1
        self.batches += n
        return n

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.flush()
            except zenoh.ZError as exc:  # the session is closing
                log.debug("plan batcher: %s", exc)
                return

    def start(self) -> PlanBatcher:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for d in (*self._pubs.values(), self._sub):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._pubs.clear()
