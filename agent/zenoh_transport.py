"""The agent's :class:`~agent.transport.Transport` over Eclipse Zenoh.

Declares, on an open session:

- publishers (``CongestionControl.DROP``) for ``agent/<id>/plan`` and ``agent/<id>/telemetry``;
- a subscriber on ``agent/*/plan`` into a ring buffer held by zenoh (``PLAN_BUFFER``
  samples, the oldest dropped when full; no Python callback per sample): :meth:`poll`,
  which the runtime calls at the start of every period, drains it; every sample is decoded
  and validated with :func:`protocol.codec.decode_from_key` (type for the key, sender = id
  in the key), checked for a plausible start time, converted and offered to the neighbour
  table. A plan that arrives during a period is therefore used from the next one, as it
  would be anyway: plans are read only when planning;
- the liveliness token ``alive/agent/<id>`` and a liveliness subscriber (with history) on
  ``alive/agent/*``: PUT marks a neighbour alive, DELETE marks it lost (held obstacle);
- a subscriber on ``mission/*`` (a ring buffer drained by :meth:`poll`, like plans) and a
  callback subscriber on ``control``: the latest valid value from a ground service (the
  coordinator or the dashboard, :data:`protocol.keys.GROUND_SENDERS`) wins; any other sender
  is refused (``sender``), and so is one stamped more than
  :data:`~protocol.plausible.MAX_STAMP_SKEW_S` from this clock (``implausible``: a replay,
  or a host whose clock is off); only a valid mission counts as hearing the swarm. Another agent's mission also
  tells where its drone waits before its agent's first plan arrives: it is offered to the
  table as an obstacle at the mission's start (``seq = -2``, status ``lost``: fixed, while
  that agent is not alive; ``seq = -1``, status ``hold``: growing like a stale plan, once
  its liveliness is seen, since its plans may be lost on the way; the agent's first real
  plan replaces either); once that agent's plans arrive, its missions are skipped without
  decoding.

With a :class:`~protocol.datagram.DatagramLink` (``--plan-relay``), every plan (and the
telemetry, for the coordinator) also goes out as datagrams to the plan relay, and :meth:`poll` drains the datagrams that came back
from it after the zenoh samples: the same checks, the same table (which keeps only the
newest plan per sender, so a plan that comes both ways counts once; identical copies of a
datagram are skipped before decoding). This path has no session to lose: it is what keeps
plans flowing when the zenoh link stalls on a very lossy radio (docs/faults.md).

With ``plan_batches`` (``--plan-batches``) the plan subscriber takes the router's batches
(``swarm/<s>/plans``, :mod:`protocol.batch`) instead of every agent's plan key: the plans
the router decoded come in columns, checked for the whole batch at once by the rules of a
plan's fields, and a batch of one layout whose plans are all within their time bounds (the
usual one) goes to the table in columns (:meth:`~agent.neighbours.NeighbourTable.offer_columns`);
any other plan by plan. The ones the router rejected come raw and are checked as if they
had come on their own key (so they are counted here as they would be without batches).

With ``near_plans`` as well (``--plan-batches near``) it takes its personal batches only
(``swarm/<s>/plans/near/<id>``: the plans that can constrain this agent, checked by the
same rules), and hands each batch's far list to the table
(:meth:`~agent.neighbours.NeighbourTable.set_far`), which sets those senders aside until
the batch's ``far_until_ns`` (at most :data:`MAX_FAR_NOTICE_S` ahead); a batch that does not
come in that time lets them age again. The
other drones' missions then matter only until every drone whose start it knows is
accounted for by the router (its plans came, or a batch named it far), and at least
:data:`MISSION_ROUND_S` after the first mission (every mission is sent again within it):
the mission subscriber then narrows to this agent's own key, so that nothing it receives
grows with the swarm.

Every rejected sample is counted in a :class:`~protocol.codec.DropCounter` by reason
(``invalid``, ``spoofed``, ``stale``, ``future``, ``seq``: a seq no sender can have yet,
:mod:`protocol.sequence`; ``sender``, ``implausible``). The low-rate callbacks (missions,
control, liveliness) run on zenoh's threads and only decode and store (single assignments
or the table's own lock).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from agent.neighbours import NeighbourPlan, start_obstacle
from agent.planner import PlannerConfig
from agent.transport import NeighbourSink, neighbour_plan_from_wire, neighbour_plans_from_batch
from protocol import keys
from protocol.batch import unpack_batch
from protocol.clock import from_ns
from protocol.codec import DropCounter, SampleDecoder, decode_from_key, drop_reason, encode
from protocol.datagram import DatagramLink, unpack
from protocol.errors import ProtocolError
from protocol.messages import Command, Control, Mission, Plan, Telemetry
from protocol.plausible import Plausible
from protocol.sequence import seq_plausible
from protocol.session import declare_stream_publisher, drain

__all__ = ["ZenohTransport"]

log = logging.getLogger(__name__)

MAX_FUTURE_S = 1.0  # a plan may start at most this far in the receiver's future [s]
MAX_PAST_S = 30.0  # a plan that started longer ago than this is dropped as stale [s]
PLAN_BUFFER = 4096  # plan samples zenoh holds between two polls (>> agents x periods)
MAX_SENDERS = 1024  # ids remembered as planning, or with a start (>> the largest swarm)
MISSION_ROUND_S = 6.0  # the coordinator sends every mission again within this [s]
MAX_FAR_NOTICE_S = 1.0  # a personal batch's far list is relied on at most this long [s]


class ZenohTransport:
    """Plans, telemetry, missions, control and liveliness of agent ``agent_id``.

    ``clock`` [s] is the shared wall clock (plans carry ``t0_ns`` on it). ``layout``: the
    swarm's planner settings, the spline layout and speed bound of the start obstacles
    (:func:`agent.neighbours.start_obstacle`; the planner defaults if None).
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        agent_id: str,
        clock: Callable[[], float] = time.time,
        datagrams: DatagramLink | None = None,
        plan_batches: bool = False,
        layout: PlannerConfig | None = None,
        near_plans: bool = False,
    ) -> None:
        self.layout = layout if layout is not None else PlannerConfig()
        self.near_plans = near_plans
        self.plan_batches = plan_batches or near_plans
        self.session = session
        self.datagrams = datagrams
        self.datagram_plans = 0  # valid plans taken from datagrams
        self._last_datagram: dict[str, bytes] = {}  # per key: the last datagram payload
        self.swarm = keys.validate_id(swarm, "swarm id")
        self.agent_id = keys.validate_id(agent_id, "agent id")
        self.clock = clock
        self._stamps = Plausible(clock=clock)  # missions' and controls' stamps near now
        self.drops = DropCounter(agent_id)
        self._decode = SampleDecoder(self.swarm, self.drops)
        self._mission: Mission | None = None
        self._command: Command | None = None
        self._sink: NeighbourSink | None = None
        self._decl: list[Any] = []
        self._plan_sub: Any = None  # declared by start()
        self._mission_sub: Any = None
        self._closed = False
        self.received_plans = 0
        self.on_plan_latency: Callable[[float], None] | None = None  # each admitted plan
        self.last_rx: float | None = None  # when the last neighbour plan, mission or control
        # came [s]
        self.peers: set[str] = set()
        self._planned: set[str] = set()  # neighbours whose real plans arrived
        self._starts: dict[str, np.ndarray] = {}  # other drones' starts, from their missions
        self._far: set[str] = set()  # the senders the latest personal batch named far
        self._first_mission: float | None = None  # when the first valid mission came [s]
        self.missions_narrowed = False  # near_plans: only this agent's mission key

    # ------------------------------------------------------------------ Transport
    def start(self, sink: NeighbourSink) -> None:
        if self._sink is not None:
            return
        self._sink = sink
        s, sw, me = self.session, self.swarm, self.agent_id
        self._plan_key = keys.plan_key(sw, me)
        self._plan_pub = declare_stream_publisher(s, self._plan_key)
        self._tel_key = keys.telemetry_key(sw, me)
        self._tel_pub = declare_stream_publisher(s, self._tel_key)
        self._decl += [self._plan_pub, self._tel_pub]
        plans = (keys.near_batch_key(sw, me) if self.near_plans
                 else keys.plan_batch_key(sw) if self.plan_batches else keys.all_plans_key(sw))
        self._plan_sub = s.declare_subscriber(plans, zenoh.handlers.RingChannel(PLAN_BUFFER))
        self._decl.append(self._plan_sub)
        self._mission_sub = s.declare_subscriber(keys.all_missions_key(sw),
                                                 zenoh.handlers.RingChannel(PLAN_BUFFER))
        self._decl.append(self._mission_sub)
        self._decl.append(s.declare_subscriber(keys.control_key(sw), self._on_control))
        self._decl.append(s.liveliness().declare_subscriber(
            keys.all_alive_key(sw, keys.Role.AGENT), self._on_alive, history=True))
        self._decl.append(s.liveliness().declare_token(keys.alive_key(sw, keys.Role.AGENT, me)))

    def poll(self) -> int:
        """Take every mission and plan that arrived since the last call (missions first:
        a drone's mission is its obstacle only until its first plan); returns how many
        samples were taken."""
        n = 0
        if self._closed:
            return n
        on_plans = self._on_batch if self.plan_batches else self._on_plan
        for sub, handle in ((self._mission_sub, self._on_mission),
                            (self._plan_sub, on_plans)):
            for sample in drain(sub):
                handle(sample)
                n += 1
        if self.near_plans and not self.missions_narrowed and self._accounted():
            self._narrow_missions()
        if self.datagrams is not None:
            for data in self.datagrams.drain():
                self._on_datagram(data)
                n += 1
        return n

    def _accounted(self) -> bool:
        """Every other drone whose start is known is accounted for by the router, and the
        missions have had a round to arrive."""
        first = self._first_mission
        return (first is not None and self._mission is not None
                and self.clock() - first >= MISSION_ROUND_S
                and all(a in self._planned or a in self._far for a in self._starts))

    def _narrow_missions(self) -> None:
        """Take this agent's own mission only (near_plans, :meth:`_accounted`)."""
        narrow = self.session.declare_subscriber(keys.mission_key(self.swarm, self.agent_id),
                                                 zenoh.handlers.RingChannel(PLAN_BUFFER))
        wide, self._mission_sub = self._mission_sub, narrow
        self._decl = [narrow if d is wide else d for d in self._decl]
        try:
            wide.undeclare()
        except zenoh.ZError:
            pass
        self.missions_narrowed = True
        log.info("%s: every drone accounted for by the router: own mission only",
                 self.agent_id)

    def publish_plan(self, plan: Plan) -> None:
        payload = encode(plan)
        self._plan_pub.put(payload)
        if self.datagrams is not None:
            self.datagrams.send(self._plan_key, payload)

    def publish_telemetry(self, telemetry: Telemetry) -> None:
        payload = encode(telemetry)
        self._tel_pub.put(payload)
        if self.datagrams is not None:
            self.datagrams.send(self._tel_key, payload)

    def latest_mission(self) -> Mission | None:
        return self._mission

    def latest_command(self) -> Command | None:
        return self._command

    def invalid_dropped(self) -> int:
        return self.drops.total

    def last_heard(self) -> float | None:
        return self.last_rx

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.datagrams is not None:
            log.info("%s: plan datagrams sent %d, received %d (%d valid new plans)",
                     self.agent_id, self.datagrams.sent, self.datagrams.received,
                     self.datagram_plans)
            self.datagrams.close()
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except zenoh.ZError:  # the session may already be closed
                pass
        self._decl.clear()

    # ------------------------------------------------------------------ callbacks
    def _on_plan(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Plan)
        if msg is not None:
            self._take_plan(msg)

    def _on_batch(self, sample: zenoh.Sample) -> None:
        try:
            batch = unpack_batch(sample.payload)
        except ProtocolError as exc:
            self.drops.drop("invalid", str(exc))
            return
        for _ in range(batch.bad_raw):
            self.drops.drop("invalid", "plan batch: a raw entry is not [key, payload bytes]")
        for key, payload in batch.raw:  # what the router could not decode: count it here
            self._on_keyed_plan(key, payload)
        sink, now = self._sink, self.clock()
        if self.near_plans and sink is not None:
            self._far = set(batch.far)
            until = min(from_ns(batch.far_until_ns), now + MAX_FAR_NOTICE_S)
            sink.set_far([s for s in batch.far if s != self.agent_id], until)
            self.last_rx = now  # the router is heard, whether or not a plan is in view
        n = len(batch)
        if not n:
            return
        senders, seq, t0_ns = batch.sender, batch.seq, batch.t0_ns
        degree, n_ctrl = batch.degree[0], batch.n_ctrl[0]
        horizon = batch.horizon_s.tolist()
        if (batch.degree.count(degree) != n or batch.n_ctrl.count(n_ctrl) != n
                or horizon.count(horizon[0]) != n
                or from_ns(min(t0_ns)) < now - MAX_PAST_S
                or from_ns(max(t0_ns)) > now + MAX_FUTURE_S
                or not seq_plausible(max(seq), now)):
            # mixed layouts, or a plan to drop as stale, from the future or with a seq no
            # sender can have yet: plan by plan
            plans = [p for p in neighbour_plans_from_batch(batch) if self._admit(p, now)]
            if plans and sink is not None:
                sink.offer_many(plans)
            return
        # the usual batch (one layout, every plan within its time bounds): in columns
        t0 = np.array([from_ns(t) for t in t0_ns])
        ctrl, v_max, status = batch.ctrl_pts_m.reshape(n, n_ctrl, 3), batch.v_max_mps, batch.status
        me = self.agent_id
        while me in senders:  # our own plan came back with the others': not a neighbour's
            r = senders.index(me)
            senders, seq, status = (senders[:r] + senders[r + 1:], seq[:r] + seq[r + 1:],
                                    status[:r] + status[r + 1:])
            t0, ctrl, v_max = (np.concatenate((x[:r], x[r + 1:])) for x in (t0, ctrl, v_max))
        if not senders:
            return
        self.received_plans += len(senders)
        self.last_rx = now
        if len(self._planned) < MAX_SENDERS:
            self._planned.update(senders)
        if sink is not None:
            sink.offer_columns(senders, np.array(seq, dtype=np.int64), t0, ctrl, v_max, status,
                               degree, horizon[0])

    def _on_datagram(self, data: bytes) -> None:
        try:
            frame = unpack(data)
        except ProtocolError as exc:
            self.drops.drop(drop_reason(exc), f"datagram: {exc}")
            return
        key, payload = frame.key, frame.payload
        if not key.endswith("/plan") or self._last_datagram.get(key) == payload:
            return  # a hello, telemetry (the coordinator's), or a copy of the last one
        if len(self._last_datagram) >= 4096:  # bounded, whatever a rogue sends
            self._last_datagram.clear()
        self._last_datagram[key] = payload
        if self._on_keyed_plan(key, payload, "datagram: "):
            self.datagram_plans += 1

    def _on_keyed_plan(self, key: str, payload: bytes, what: str = "") -> bool:
        """A plan that came as bytes on ``key`` (a datagram, a batch entry): the same checks
        as a zenoh sample on that key; True if it was a valid plan."""
        try:
            msg = decode_from_key(key, payload, Plan, self.swarm)
        except ProtocolError as exc:
            self.drops.drop(drop_reason(exc), f"{what}{exc}")
            return False
        if not isinstance(msg, Plan):  # never: decode_from_key checked the type
            return False
        self._take_plan(msg)
        return True

    def _take_plan(self, msg: Plan) -> None:
        self._take(neighbour_plan_from_wire(msg))

    def _take(self, plan: NeighbourPlan) -> None:
        """A neighbour's valid plan, however it came: offered to the neighbour table if
        :meth:`_admit` lets it in."""
        sink = self._sink
        if self._admit(plan, self.clock()) and sink is not None:
            sink.offer(plan)

    def _admit(self, plan: NeighbourPlan, now: float) -> bool:
        """False for our own plan and (counted as dropped) one that starts too far in the
        future or the past; else True, and the plan counts as heard at ``now``."""
        if plan.sender == self.agent_id:
            return False
        if plan.t0 > now + MAX_FUTURE_S:
            self.drops.drop("future", f"{plan.sender}: plan starts {plan.t0 - now:.1f} s ahead")
            return False
        if plan.t0 < now - MAX_PAST_S:
            self.drops.drop("stale", f"{plan.sender}: plan started {now - plan.t0:.1f} s ago")
            return False
        if not seq_plausible(plan.seq, now):  # protocol.sequence: a forged seq must not
            self.drops.drop("seq", f"{plan.sender}: implausible seq {plan.seq}")  # silence it
            return False
        self.received_plans += 1
        self.last_rx = now
        if self.on_plan_latency is not None:  # metrics: the plan's start to its arrival
            self.on_plan_latency(now - plan.t0)
        if len(self._planned) < MAX_SENDERS:  # bounded, whatever ids a rogue makes up
            self._planned.add(plan.sender)
        return True

    def _on_mission(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.rpartition("/")[2] in self._planned:
            return  # a drone that plans already: its mission no longer matters here (nor
            # counts as hearing the swarm: only a valid mission does, this agent's own is)
        msg = self._decode(sample, Mission)
        if msg is None or not self._from_ground(msg):
            return
        self.last_rx = self.clock()  # a valid mission: the coordinator is heard
        if self._first_mission is None:
            self._first_mission = self.last_rx
        target = keys.agent_id_from_key(key, self.swarm)
        if target == self.agent_id:
            self._mission = msg
            return
        # Another drone's mission: until its agent's first plan arrives, that drone is at
        # its start (where the scenario puts it): a fixed obstacle while its agent is not
        # alive, an uncertain one once it is (see agent.neighbours).
        if target in self._starts or len(self._starts) < MAX_SENDERS:
            self._starts[target] = np.asarray(msg.start_m, dtype=float)
            self._offer_start(target)

    def _from_ground(self, msg: Mission | Control) -> bool:
        """True if ``msg`` comes from a ground service (the coordinator or the dashboard:
        :data:`protocol.keys.GROUND_SENDERS`) and is stamped near this clock; else counted
        (``sender``, ``implausible``)."""
        if msg.sender not in keys.GROUND_SENDERS:
            self.drops.drop("sender", f"{type(msg).__name__} from {msg.sender!r}: refused")
            return False
        why = self._stamps.stamp(msg.stamp_ns)
        if why is not None:
            self.drops.drop("implausible", f"{type(msg).__name__} from {msg.sender!r}: {why}")
            return False
        return True

    def _offer_start(self, target: str) -> None:
        sink, start = self._sink, self._starts.get(target)
        if sink is None or start is None or target in self._planned:
            return
        sink.offer(start_obstacle(target, start, self.clock(), alive=target in self.peers,
                                  layout=self.layout))

    def _on_control(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Control)
        if msg is not None and self._from_ground(msg):
            self._command = msg.command  # zenoh keeps one publisher's samples in order
            self.last_rx = self.clock()  # the coordinator is heard (1 Hz while flying)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            peer = keys.agent_id_from_key(str(sample.key_expr), self.swarm)
        except ProtocolError as exc:
            self.drops.drop("invalid", str(exc))
            return
        if peer == self.agent_id or self._sink is None:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            log.info("%s: neighbour %s gone (liveliness vanished)", self.agent_id, peer)
            self.peers.discard(peer)
            self._sink.mark_lost(peer, self.clock())
        else:
            log.info("%s: neighbour %s alive", self.agent_id, peer)
            self.peers.add(peer)
            self._sink.mark_alive(peer)
            self._offer_start(peer)
