"""`swarm up`'s flight recorder: every message of one swarm into an MCAP file.

``python -m coordinator.recorder SCENARIO --out run.mcap`` is a Zenoh client of the swarm's
router, logged in as the user ``recorder`` (:mod:`protocol.auth`: it may read every key of
the swarm and publish none). It subscribes to ``swarm/<s>/**`` and writes, with the ``mcap``
library (zstd chunks, with a summary and message index):

- every message as received, on a channel per key (topic ``/<key without swarm/<s>/>``,
  e.g. ``/agent/a0/plan``), its bytes unchanged (message encoding ``msgpack``, the
  project's codec; schema ``bvc_swarm.<Type>``, a JSON Schema of the codec's map, so that
  the planner's inputs replan exactly, :mod:`coordinator.replay`): plans, trajectories,
  states, setpoints, telemetry, the planner's inputs (``/agent/<id>/inputs``), missions,
  control, truth, status, plan batches; the report in JSON;
- each liveliness token's appearing and vanishing (``/alive/<role>/<id>``, JSON
  ``{"alive": true|false}``; the tokens present when the recorder joins come first), so a
  replay shows who was alive;
- the run's events (:mod:`coordinator.run_events`) on ``/events`` (JSON);
- the scenario flown, on ``/scenario`` (JSON with its TOML), as an attachment
  ``scenario.toml`` and in the metadata ``scenario``;
- for Foxglove, in its well-known protobuf schemas (:mod:`coordinator.foxglove_scene`):
  ``/foxglove/drones`` (``foxglove.SceneUpdate``: a sphere of diameter r_min per drone),
  ``/foxglove/poses`` (``foxglove.PosesInFrame``), both from the ground truth, and
  ``/foxglove/plans`` (``foxglove.SceneUpdate``: each plan as a line strip).

A message's log time is when the recorder received it, its publish time the sender's stamp.
A recorder that falls behind (it runs at the lowest CPU priority) keeps at most
:data:`BACKLOG_MAX` samples and :data:`BACKLOG_MAX_BYTES` waiting and drops the newer ones; once stopped, it writes its
backlog for at most :data:`DRAIN_S` and drops the rest, so that the file is complete within
the time ``swarm up`` gives it. What it dropped is counted, printed and in the file's
metadata ``recorder`` (``dropped``), and so are the plans and telemetry missing from the
file (``missing``: the gaps in each agent's sequence numbers, whether the router dropped
them on a link that could not take them or the recorder did).
The channels of the scenario's agents exist from the start (a setpoint channel stays empty
while the drones follow trajectories). The file is written as ``<out>.part`` and renamed to
``<out>`` once complete (footer and summary written), on SIGINT/SIGTERM as at any other
end: an ``<out>`` is never half written. It prints ``recorder ready`` once subscribed.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from coordinator import foxglove_scene as fox
from coordinator.run_events import EVENT_SCHEMA, RunEvents
from protocol import keys
from protocol.codec import decode_from_key
from protocol.errors import ProtocolError, SwarmError
from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Command,
    Message,
    Phase,
    Plan,
    PlanStatus,
    Truth,
)
from protocol.plan_inputs import INPUTS_VERSION
from protocol.scenario import Scenario
from protocol.sequence import new_epoch

__all__ = ["Backlog", "Recorder", "file_summary", "main", "message_schema", "topic_of"]

log = logging.getLogger(__name__)

MSGPACK = "msgpack"
BACKLOG_MAX = 100_000  # samples waiting to be written at most; newer ones are dropped
BACKLOG_MAX_BYTES = 256 * 1024 * 1024  # ... and their payloads' bytes at most
DRAIN_S = 7.0  # once stopped, the backlog is written for at most this long [s]
# the decoded kinds whose senders number each message one more than the last
_SEQUENCED = frozenset(("plan", "telemetry"))
MAX_CHANNELS = 4096  # keys beyond this many share the topic /other (bounded, whatever arrives)
#: the message type each key carries (keys of :mod:`protocol.keys`)
_TOPIC_TYPES = {"plan": "Plan", "trajectory": "Plan", "state": "State",
                "setpoint": "Setpoint", "telemetry": "Telemetry", "mission": "Mission",
                "control": "Control", "truth": "Truth", "status": "RunStatus"}
ALIVE_SCHEMA = {"title": "bvc_swarm.Liveliness", "type": "object", "required": ["alive"],
                "properties": {"alive": {"type": "boolean"}}}
_DECODED = frozenset(("plan", "telemetry", "truth", "control", "status", "mission"))
_ARRAY = {"type": "object", "required": ["shape", "data"], "properties": {
    "shape": {"type": "array", "items": {"type": "integer"}},
    "data": {"type": "array", "items": {"type": "number"}}}}
_F8 = {"type": "object", "required": ["shape", "f8"], "description": "float64 LE bytes",
       "properties": {"shape": {"type": "array", "items": {"type": "integer"}},
                      "f8": {"type": "string", "contentEncoding": "binary"}}}
_ENUMS = {"PlanStatus": PlanStatus, "Command": Command, "Phase": Phase}
_SIMPLE: dict[str, dict[str, Any]] = {
    "str": {"type": "string"}, "int": {"type": "integer"}, "float": {"type": "number"},
    "float | None": {"type": ["number", "null"]},
    "bool": {"type": "boolean"}, "np.ndarray": _ARRAY,
    "tuple[str, ...]": {"type": "array", "items": {"type": "string"}},
    "tuple[bool, ...]": {"type": "array", "items": {"type": "boolean"}}}


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON Schema of ``cls``'s wire map (:mod:`protocol.codec`), from its fields."""
    from dataclasses import fields

    props: dict[str, Any] = {"v": {"const": SCHEMA_VERSION}, "type": {"const": cls.__name__}}
    for f in fields(cls):
        ann = str(f.type)
        enum = _ENUMS.get(ann)
        props[f.name] = ({"type": "string", "enum": [m.value for m in enum]} if enum
                         else _SIMPLE.get(ann, {}))
    return {"title": f"bvc_swarm.{cls.__name__}", "type": "object", "properties": props,
            "required": list(props), "description": (cls.__doc__ or "").split("\n")[0]}


INPUTS_SCHEMA: dict[str, Any] = {
    "title": "bvc_swarm.PlanInputs", "type": "object",
    "description": "one planner call's inputs (protocol.plan_inputs)",
    "properties": {"v": {"const": INPUTS_VERSION}, "sender": {"type": "string"},
                   "seq": {"type": "integer"}, "stamp_ns": {"type": "integer"},
                   "index": {"type": "integer"}, "planner": {"type": "integer"},
                   "call": {"enum": ["plan", "brake"]}, "restart": {"type": "boolean"},
                   "t_plan": {"type": "number"}, "position": _F8, "velocity": _F8,
                   "target": _F8, "ids": {"type": "array", "items": {"type": "string"}},
                   "positions": _F8, "extra": _F8,
                   "cooperative": {"type": "array", "items": {"type": "boolean"}},
                   "escaping": {"type": "array", "items": {"type": "boolean"}},
                   "config": {"type": ["object", "null"]}}}
_OBJECT = {"type": "object"}


def topic_of(key: str, swarm: str) -> str:
    """The MCAP topic of Zenoh key ``key``: ``/`` and the key without ``swarm/<s>/``."""
    prefix = keys.swarm_prefix(swarm) + "/"
    return "/" + (key[len(prefix):] if key.startswith(prefix) else key)


class Recorder:
    """One MCAP file being written: :meth:`record` each received sample, :meth:`finish`
    once (idempotent). Not thread-safe: one thread writes."""

    def __init__(self, out: str | Path, swarm: str, scenario: Scenario | None = None,
                 scenario_toml: str = "") -> None:
        self.out = Path(out)
        self.part = self.out.with_name(self.out.name + ".part")
        self.swarm = keys.validate_id(swarm, "swarm id")
        self.r_min_m = scenario.r_min if scenario is not None else 0.3
        agent_ids = [a.id for a in scenario.agents] if scenario is not None else []
        self._file = open(self.part, "wb")  # closed in finish()
        self.writer = Writer(self._file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="bvc-swarm coordinator.recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: collections.Counter[str] = collections.Counter()
        self.invalid = 0  # samples that did not decode (recorded all the same)
        self.failed = 0  # derived messages that could not be made from a sample
        self.dropped = 0  # samples dropped unwritten: the recorder fell behind
        self.missing = 0  # plans and telemetry not in the file: gaps in their seqs
        self._last_seq: dict[str, int] = {}  # key -> the newest sequence number seen
        self.events = RunEvents(
            {a.id: np.asarray(a.goal, dtype=float) for a in scenario.agents}
            if scenario is not None else None,
            scenario.goal_tolerance if scenario is not None else 0.1)
        self.plans = fox.PlanSampler()
        self.done = False
        self._begin(scenario_toml, agent_ids)

    # ------------------------------------------------------------------ channels
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self.writer.register_schema(name, encoding, data)
        return sid

    def _json_schema(self, schema: dict[str, Any]) -> int:
        return self._schema(schema["title"], "jsonschema", json.dumps(schema).encode())

    def _channel(self, topic: str, encoding: str, schema_id: int) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self.writer.register_channel(
                topic, encoding, schema_id)
        return cid

    def _raw_channel(self, key: str, kind: str) -> int:
        """The channel of key ``key`` (its kind/topic ``kind``), made on first use."""
        topic = topic_of(key, self.swarm)
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if len(self._channels) >= MAX_CHANNELS:
            topic, kind = "/other", ""
            if topic in self._channels:
                return self._channels[topic]
        type_name = _TOPIC_TYPES.get(kind)
        if type_name is not None:
            return self._channel(topic, MSGPACK,
                                 self._json_schema(message_schema(MESSAGE_TYPES[type_name])))
        if kind == "inputs":
            return self._channel(topic, MSGPACK, self._json_schema(INPUTS_SCHEMA))
        if kind == "report":
            return self._channel(topic, "json", self._json_schema(
                {**_OBJECT, "title": "bvc_swarm.RunReport"}))
        if kind == "plans":
            return self._channel(topic, MSGPACK, self._json_schema(
                {**_OBJECT, "title": "bvc_swarm.PlanBatch"}))
        if kind == "alive":
            return self._channel(topic, "json", self._json_schema(ALIVE_SCHEMA))
        return self._channel(topic, "application/octet-stream", 0)

    def _begin(self, scenario_toml: str, agent_ids: Sequence[str]) -> None:
        now = time.time_ns()
        if scenario_toml:
            self.writer.add_attachment(now, now, "scenario.toml", "application/toml",
                                       scenario_toml.encode())
            self.writer.add_metadata("scenario", {"swarm": self.swarm, "toml": scenario_toml})
            sid = self._json_schema({"title": "bvc_swarm.Scenario", "type": "object",
                                     "properties": {"toml": {"type": "string"}}})
            self._add(self._channel("/scenario", "json", sid), now, now,
                      json.dumps({"toml": scenario_toml}).encode())
        self._channel("/events", "json", self._json_schema(EVENT_SCHEMA))
        for topic, cls in (("/foxglove/drones", fox.SceneUpdate),
                           ("/foxglove/poses", fox.PosesInFrame),
                           ("/foxglove/plans", fox.SceneUpdate)):
            sid = self._schema(cls.DESCRIPTOR.full_name, "protobuf", fox.schema_data(cls))
            self._channel(topic, "protobuf", sid)
        for aid in agent_ids:
            for topic in ("plan", "trajectory", "state", "setpoint", "telemetry", "inputs"):
                self._raw_channel(keys.swarm_prefix(self.swarm) + f"/agent/{aid}/{topic}",
                                  topic)
            self._raw_channel(keys.mission_key(self.swarm, aid), "mission")
        for kind in ("control", "truth", "status", "report"):
            self._raw_channel(f"{keys.swarm_prefix(self.swarm)}/{kind}", kind)

    # ------------------------------------------------------------------ messages
    def _add(self, cid: int, log_ns: int, publish_ns: int, data: bytes) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self.writer.add_message(cid, log_time=log_ns, data=data, publish_time=publish_ns,
                                sequence=seq % 2**32)

    def record(self, key: str, payload: bytes, t_ns: int) -> None:
        """Write the sample ``payload`` received on ``key`` at ``t_ns`` [ns, wall clock],
        and what it adds to the derived channels."""
        if self.done:
            return
        try:
            parsed = keys.parse_key(key)
            kind = str(parsed.topic if parsed.kind == "agent" else parsed.kind)
            agent = parsed.agent_id or ""
        except ProtocolError:
            kind = agent = ""
        msg: Message | None = None
        if kind in _DECODED:
            try:
                msg = decode_from_key(key, payload, swarm=self.swarm)
            except ProtocolError:
                self.invalid += 1
        self._add(self._raw_channel(key, kind), t_ns,
                  msg.stamp_ns if msg is not None else t_ns, payload)
        self.counts[kind or "other"] += 1
        if msg is None:
            return
        self._count_gap(key, kind, msg.seq)
        try:
            self._derived(msg, kind, t_ns, agent)
        except Exception as exc:  # no input may end the recorder: the raw sample is kept
            self.failed += 1
            if self.failed == 1:
                log.warning("recorder: nothing derived from %s: %s: %s", key,
                            type(exc).__name__, exc)

    def _count_gap(self, key: str, kind: str, seq: int) -> None:
        """Count the messages of ``key`` missing before ``seq`` (lost on the way, or dropped
        here), for the kinds whose senders
        number each message one more (:data:`_SEQUENCED`; a new epoch, a restarted sender,
        is no gap: :func:`protocol.sequence.new_epoch`; keys beyond :data:`MAX_CHANNELS`
        are not followed)."""
        if kind not in _SEQUENCED:
            return
        last = self._last_seq.get(key)
        if last is None and len(self._last_seq) >= MAX_CHANNELS:
            return
        if last is not None and last < seq and not new_epoch(last, seq):
            self.missing += seq - last - 1
        if last is None or last < seq:
            self._last_seq[key] = seq

    def record_alive(self, key: str, alive: bool, t_ns: int) -> None:
        """Write that the liveliness token ``key`` appeared (``alive``) or vanished at
        ``t_ns`` [ns, wall clock]."""
        if self.done:
            return
        self._add(self._raw_channel(key, "alive"), t_ns, t_ns,
                  json.dumps({"alive": bool(alive)}).encode())
        self.counts["alive"] += 1

    def _derived(self, msg: Message, kind: str, t_ns: int, agent: str) -> None:
        """The events, and the Foxglove channels, ``msg`` makes."""
        for event in self.events.feed(msg, t_ns, agent):
            self._add(self._channels["/events"], t_ns, t_ns, json.dumps(event).encode())
        if isinstance(msg, Truth):
            self._add(self._channels["/foxglove/drones"], t_ns, msg.stamp_ns,
                      fox.drones_scene(msg, self.r_min_m, msg.stamp_ns).SerializeToString())
            self._add(self._channels["/foxglove/poses"], t_ns, msg.stamp_ns,
                      fox.drone_poses(msg, msg.stamp_ns).SerializeToString())
        elif isinstance(msg, Plan) and kind == "plan":
            points = self.plans.points(msg)
            if points is None:  # a layout without a basis: no line strip (counted)
                self.failed += 1
                return
            self._add(self._channels["/foxglove/plans"], t_ns, msg.stamp_ns,
                      fox.plan_scene(msg, points).SerializeToString())

    def finish(self) -> Path:
        """Write the footer and summary, close the file and give it its name."""
        if not self.done:
            self.done = True
            try:
                self.writer.add_metadata("recorder", {"dropped": str(self.dropped),
                                                      "missing": str(self.missing)})
                self.writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()
            os.replace(self.part, self.out)
        return self.out


def file_summary(path: str | Path) -> str:
    """What a finished recording holds: its message count, and what its metadata
    ``recorder`` says was dropped and is missing (an unreadable file says so)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            meta = {m.name: m.metadata for m in reader.iter_metadata()}.get("recorder", {})
    except Exception as exc:  # OSError, or mcap's errors: any file is only described
        return f"unreadable ({type(exc).__name__}: {exc})"
    count = summary.statistics.message_count if summary and summary.statistics else "?"
    return (f"{count} messages, {meta.get('dropped', '?')} dropped (the recorder fell "
            f"behind), {meta.get('missing', '?')} plans and telemetry missing (gaps in "
            "their sequence numbers)")


class Backlog:
    """Samples waiting for the writer thread, each the recorder's method, its arguments and
    its payload's size: at most ``limit`` of them and ``max_bytes`` of payload, newer ones
    dropped and counted in ``dropped``. :meth:`put` is called on zenoh's threads,
    :meth:`drain` on the writer's."""

    def __init__(self, limit: int = BACKLOG_MAX, max_bytes: int = BACKLOG_MAX_BYTES) -> None:
        self.items: collections.deque[tuple[Any, ...]] = collections.deque()
        self.limit, self.max_bytes = limit, max_bytes
        self.bytes = 0  # the waiting payloads' size
        self.dropped = 0
        self._lock = threading.Lock()

    def put(self, item: tuple[Any, ...], size: int = 0) -> None:
        with self._lock:
            if len(self.items) < self.limit and self.bytes + size <= self.max_bytes:
                self.items.append((size, item))
                self.bytes += size
            else:
                self.dropped += 1

    def drain(self, until: float) -> None:
        """Write the waiting samples until none is left or ``until`` [s, monotonic clock]."""
        items = self.items
        while items and time.monotonic() < until:
            size, (write, *args) = items.popleft()
            with self._lock:
                self.bytes -= size
            write(*args)

    def drop_rest(self) -> None:
        with self._lock:
            self.dropped += len(self.items)
            self.items.clear()
            self.bytes = 0


def _record_until(rec: Recorder, session: Any, stop: threading.Event) -> None:
    """Subscribe to the swarm's keys and liveliness tokens and write what arrives until
    ``stop`` is set. The callbacks, on zenoh's threads, only queue (:class:`Backlog`); this
    thread writes every 50 ms, and once stopped for at most :data:`DRAIN_S`."""
    import zenoh

    backlog = Backlog()

    def on_sample(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        backlog.put((rec.record, str(sample.key_expr), payload, time.time_ns()), len(payload))

    def on_alive(sample: Any) -> None:
        backlog.put((rec.record_alive, str(sample.key_expr),
                     sample.kind == zenoh.SampleKind.PUT, time.time_ns()))

    decl = [session.declare_subscriber(f"{keys.swarm_prefix(rec.swarm)}/**", on_sample),
            session.liveliness().declare_subscriber(keys.all_alive_key(rec.swarm), on_alive,
                                                    history=True)]
    print(f"recorder ready: swarm {rec.swarm} into {rec.out}", flush=True)
    try:
        while not stop.wait(0.05):
            backlog.drain(time.monotonic() + 0.5)  # then look at stop again
    finally:
        for d in reversed(decl):
            d.undeclare()
        backlog.drain(time.monotonic() + DRAIN_S)
        backlog.drop_rest()
        rec.dropped += backlog.dropped


def build_parser() -> argparse.ArgumentParser:
    from protocol.commandline import parser
    from protocol.session import add_zenoh_arguments

    p = parser("python -m coordinator.recorder",
               "Record every message of a swarm into an MCAP file until SIGINT or SIGTERM "
               "(swarm up starts one per run; swarm replay reads the file).")
    p.add_argument("scenario", help="the scenario flown (its TOML goes into the file)")
    p.add_argument("--out", required=True, metavar="FILE", help="the MCAP file to write")
    p.add_argument("--swarm-id", default="default")
    add_zenoh_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from protocol.commandline import EXIT_REFUSED, setup_logging
    from protocol.scenario import resolve_scenario
    from protocol.session import open_session, zenoh_config_from_args
    from protocol.signals import stop_on_signals

    args = build_parser().parse_args(argv)
    setup_logging(args)
    try:
        scenario = resolve_scenario(args.scenario)
        path = Path(args.scenario)
        toml = path.read_text() if path.is_file() else scenario.to_toml()
        with stop_on_signals() as stop, open_session(zenoh_config_from_args(args)) as session:
            rec = Recorder(args.out, args.swarm_id, scenario, toml)
            try:
                _record_until(rec, session, stop)
            finally:
                rec.finish()
    except (SwarmError, OSError) as exc:
        print(f"recorder: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_REFUSED
    print(f"recording written to {rec.out}: {sum(rec.counts.values())} messages "
          f"({', '.join(f'{k} {v}' for k, v in sorted(rec.counts.items()))}), "
          f"{rec.invalid} invalid, {rec.failed} without derived messages, {rec.dropped} "
          f"dropped (fallen behind), {rec.missing} plans and telemetry missing (gaps in "
          "their sequence numbers)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
