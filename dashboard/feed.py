"""How a sample reaches the dashboard's store: decoded, checked by meaning, stored.

:class:`StoreFeed` is the base of both of the store's sources, the live Zenoh bridge
(:class:`dashboard.bridge.ZenohBridge`) and a recording's replay
(:class:`dashboard.replay.ReplaySource`), so both go through the same decoding
(:mod:`protocol.codec`) and plausibility checks (:mod:`protocol.plausible`, against the
agent's last mission and the store's clock); whatever is refused is counted in the store's
:class:`~protocol.codec.DropCounter`. A sample is anything with ``key_expr`` and
``payload`` (bytes or ``zenoh.ZBytes``).
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

from dashboard.folders import FileRefused, parse_report
from protocol import keys
from protocol.codec import SampleDecoder, payload_bytes
from protocol.errors import ProtocolError
from protocol.messages import Message, Mission, Plan, RunStatus, State, Telemetry, Truth
from protocol.plausible import Plausible

if TYPE_CHECKING:
    from dashboard.bridge import SwarmStore

__all__ = ["MAX_LIVE_REPORT_BYTES", "StoreFeed"]

MAX_LIVE_REPORT_BYTES = 4 * 1024 * 1024
"""Largest run report taken from ``swarm/<s>/report`` [bytes] (it comes without its
trajectory samples)."""


class _SeqMixin:
    """Sequence numbers of the messages the dashboard sends, per topic."""

    def __init__(self) -> None:
        self._seq: dict[str, int] = {}
        self._seq_lock = threading.Lock()

    def next_seq(self, topic: str) -> int:
        """Next sequence number of the dashboard's messages on ``topic``; starts from the
        wall clock in ms so a restarted dashboard still counts upwards."""
        with self._seq_lock:
            n = self._seq.get(topic)
            n = int(time.time() * 1000) if n is None else n + 1
            self._seq[topic] = n
            return n


class StoreFeed(_SeqMixin):
    """Samples into ``store``: the ``_on_*`` handlers, one per kind of key."""

    def __init__(self, store: SwarmStore) -> None:
        super().__init__()
        self.store = store
        self.swarm = store.swarm
        self._decode = SampleDecoder(self.swarm, store.drops)

    # ------------------------------------------------------------------ callbacks
    # Each takes one sample (on zenoh's or the intake's thread, or the replay's): decoded
    # (protocol.codec), checked by meaning (protocol.plausible: inside the agent's mission
    # volume with a margin, drone speeds, stamps near the store's clock), then stored;
    # whatever is refused is counted in the store's drops.
    def _plausible(self, msg: Message, bounds: tuple[Any, Any] | None) -> bool:
        lo, hi = bounds if bounds is not None else (None, None)
        why = Plausible(lo, hi, clock=self.store.clock).check(msg)
        if why is not None:
            self.store.drops.drop("implausible", f"{type(msg).__name__} from "
                                  f"{msg.sender!r}: {why}")
        return why is None

    def _on_agent_msg(self, sample: Any) -> None:
        msg = self._decode(sample)
        if not isinstance(msg, Plan | State | Telemetry) or \
                not self._plausible(msg, self.store.volume([msg.sender])):
            return
        if isinstance(msg, Plan):
            self.store.add_plan(msg)
        elif isinstance(msg, State):
            self.store.add_state(msg)
        else:
            self.store.add_telemetry(msg)

    def _set_alive(self, key: str, alive: bool) -> None:
        """The liveliness token ``key`` appeared (``alive``) or vanished."""
        try:
            parsed = keys.parse_key(key)
        except ProtocolError as exc:
            self.store.drops.drop("invalid", str(exc))
            return
        if parsed.kind == "alive" and parsed.topic is not None and parsed.agent_id is not None:
            self.store.set_alive(parsed.topic, parsed.agent_id, alive)

    def _on_mission(self, sample: Any) -> None:
        msg = self._decode(sample)
        if isinstance(msg, Mission) and self._plausible(
                msg, (msg.bounds_min_m, msg.bounds_max_m)):
            self.store.add_mission(keys.agent_id_from_key(str(sample.key_expr)), msg)

    def _on_truth(self, sample: Any) -> None:
        msg = self._decode(sample)
        if isinstance(msg, Truth) and self._plausible(msg, self.store.volume(msg.ids)):
            self.store.add_truth(msg)

    def _on_status(self, sample: Any) -> None:
        msg = self._decode(sample)
        if isinstance(msg, RunStatus) and self._plausible(msg, None):
            self.store.add_status(msg)

    def _on_report(self, sample: Any) -> None:
        try:
            report = parse_report(payload_bytes(sample.payload), "report",
                                  MAX_LIVE_REPORT_BYTES)
        except (FileRefused, ProtocolError) as exc:
            self.store.drops.drop("invalid", f"live {exc}")
            return
        self.store.add_report(report)
