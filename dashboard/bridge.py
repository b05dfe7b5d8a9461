"""The dashboard's view of the swarm: a thread-safe store of the newest messages, and the
Zenoh shell that fills it and publishes steering messages.

- :class:`SwarmStore` is pure (no networking, injected clock): ``add_*`` methods take decoded
  messages and keep the newest per agent ("latest value wins") under one lock;
  :meth:`SwarmStore.snapshot` builds the JSON-able picture the page and the API serve.
- :class:`~dashboard.feed.StoreFeed` is the one way a sample reaches the store: decoded,
  checked, stored (the live bridge below, and a recording's replay,
  :mod:`dashboard.replay`).
- :class:`ZenohBridge` opens the session (retrying with backoff while no router answers, so
  the dashboard can start before the swarm), subscribes to plans, states, telemetry,
  missions, truth, run status, reports and liveliness tokens, and hands the samples to the
  store. The streams (plans, states, telemetry, missions, truth, status) go into ring
  buffers held by zenoh (no Python on zenoh's threads); the bridge's own thread drains them
  every ``intake_period_s`` (:class:`Intake`) and decodes only the newest sample of each key
  (all of them on telemetry keys, whose QP times are counted), so its work grows with the
  keys, not with the rate anyone publishes at. Reports and liveliness changes, rare and each
  one meaningful, come by callback. Anything that fails validation (:mod:`protocol.codec`)
  or plausibility (:mod:`protocol.plausible`, against the agent's last mission), or would
  grow the agent table past ``max_agents``, is dropped and counted in a
  :class:`~protocol.codec.DropCounter`.

Times: ``stamp_ns`` fields are the senders' clocks; ages (plan age, telemetry age) are
measured from the dashboard's own receipt time, so they stay right across hosts whose
clocks differ.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dashboard.feed import MAX_LIVE_REPORT_BYTES, StoreFeed
from dashboard.intake import Intake
from dashboard.views import QP_BUCKETS_MS, alerts, closest_pair
from protocol import keys
from protocol.clock import to_ns
from protocol.codec import DropCounter, encode
from protocol.errors import ConfigError
from protocol.messages import (
    NO_PAIR_M,
    Command,
    Control,
    Message,
    Mission,
    Plan,
    RunStatus,
    State,
    Telemetry,
    Truth,
)
from protocol.session import ZenohConfig

__all__ = [
    "MAX_LIVE_REPORT_BYTES",
    "QP_BUCKETS_MS",
    "Bridge",
    "GoalError",
    "SwarmStore",
    "ZenohBridge",
    "goal_mission",
]

log = logging.getLogger("dashboard")

SENDER = keys.DASHBOARD_ID
MAX_REPORTS = 20
MAX_TABLE_AGENTS = 512
"""Most agents the dashboard's table holds (twice the largest swarm a Truth describes)."""
ROLES = frozenset(r.value for r in keys.Role)
INTAKE_PERIOD_S = 0.1
"""How often the bridge drains its ring buffers [s] (the default frame period)."""
RING_CAPACITY = 8192
"""Samples each stream's ring buffer holds between two drains: 256 agents' states at 50 Hz
fill a sixth of it in a period; beyond it the oldest samples are dropped first (by zenoh,
uncounted), so the memory a flood can hold is bounded by what the link carries in one
period."""
INTAKE_BUDGET = 0.1
"""Share of each intake period the samples of agents without a liveliness token may take
(the rest of the process's time builds and sends the frames)."""
BEHIND_SHARE = 0.25
"""The share of that budget they get when the intake woke late (the process is short of
CPU: the frames and the swarm's own agents first)."""
MAX_WAITING_PER_AGENT = 4
"""Keys that may wait for the intake, per agent the table holds (an agent has 4 streams)."""
FORGET_EVERY_S = 1.0
"""A full agent table looks for agents to forget at most this often [s] (not per refusal)."""


def _vec(a: Any) -> list[Any]:
    """``a`` as (nested) lists of floats rounded to 0.1 mm (keeping its shape); a vector
    without numpy's per-call overhead (the snapshot makes two per agent)."""
    v = np.asarray(a, dtype=float)
    if v.ndim == 1:
        return [round(x, 4) for x in v.tolist()]
    return np.round(v, 4).tolist()  # type: ignore[no-any-return]


@dataclass
class _Agent:
    """Newest messages of one agent, each with its local receipt time [s, store clock]."""

    id: str
    plan: Plan | None = None
    plan_at: float | None = None
    state: State | None = None
    state_at: float | None = None
    telemetry: Telemetry | None = None
    telemetry_at: float | None = None
    mission: Mission | None = None
    mission_at: float | None = None
    plan_view: dict[str, Any] | None = None  # the plan, mission and state's position and
    mission_view: dict[str, Any] | None = None  # velocity as the snapshot shows them,
    state_view: tuple[list[float], list[float]] | None = None  # made once when they arrive
    alive: bool = False
    seen_alive: bool = False
    lost_at: float | None = None
    last_heard: float = 0.0
    qp_counts: list[int] = field(default_factory=lambda: [0] * (len(QP_BUCKETS_MS) + 1))
    qp_sum_ms: float = 0.0
    qp_n: int = 0


class SwarmStore:
    """Newest swarm picture; every method is thread-safe.

    :param swarm: swarm id.
    :param clock: wall clock [s] (``time.time``); the page evaluates plans against it.
    :param stale_after_s: a plan not renewed for this long is stale [s].
    :param forget_after_s: an agent neither alive nor heard from for this long is dropped [s].
    :param max_agents: most agents the table holds (and nodes per liveliness role); a new
        sender beyond it is refused and counted (reason ``too_many_agents``) until agents
        are forgotten.
    """

    def __init__(self, swarm: str = "default", clock: Callable[[], float] = time.time,
                 stale_after_s: float = 0.5, forget_after_s: float = 30.0,
                 max_agents: int = MAX_TABLE_AGENTS) -> None:
        self.swarm = keys.validate_id(swarm, "swarm id")
        self.clock = clock
        self.max_agents = int(max_agents)
        self.stale_after_s = float(stale_after_s)
        self.forget_after_s = float(forget_after_s)
        self.drops = DropCounter(SENDER)
        self._lock = threading.Lock()
        self._agents: dict[str, _Agent] = {}
        self._truth: Truth | None = None
        self._truth_at: float | None = None
        self._status: RunStatus | None = None
        self._status_at: float | None = None
        self._reports: deque[dict[str, Any]] = deque(maxlen=MAX_REPORTS)
        self._alive: dict[str, set[str]] = {}
        self._forgot_at = float("-inf")
        self.connected = False
        self.published = 0

    # ------------------------------------------------------------------ ingest
    def _agent(self, agent_id: str, now: float) -> _Agent | None:
        """``agent_id``'s entry (made if new), None if the table is full (caller holds the
        lock; then calls :meth:`_refused`)."""
        a = self._agents.get(agent_id)
        if a is None:
            if len(self._agents) >= self.max_agents:
                if now - self._forgot_at >= FORGET_EVERY_S:
                    self._forget(now)
                if len(self._agents) >= self.max_agents:
                    return None
            a = self._agents[agent_id] = _Agent(agent_id)
        a.last_heard = now
        return a

    def _refused(self, a: _Agent | None, agent_id: str) -> None:
        if a is None:
            self.drops.drop("too_many_agents", f"{agent_id!r}: the agent table is full "
                            f"({self.max_agents} agents)")

    def add_plan(self, msg: Plan) -> None:
        now = self.clock()
        with self._lock:
            a = self._agent(msg.sender, now)
            if a is not None:
                a.plan, a.plan_at = msg, now
                a.plan_view = {"ctrl_pts_m": _vec(msg.ctrl_pts_m), "degree": msg.degree,
                               "horizon_s": msg.horizon_s, "t0_ns": msg.t0_ns,
                               "status": str(msg.status), "r_safe_m": msg.r_safe_m,
                               "seq": msg.seq}
        self._refused(a, msg.sender)

    def add_state(self, msg: State) -> None:
        now = self.clock()
        view = (_vec(msg.position_m), _vec(msg.velocity_m_s))
        with self._lock:
            a = self._agent(msg.sender, now)
            if a is not None:
                a.state, a.state_at, a.state_view = msg, now, view
        self._refused(a, msg.sender)

    def add_telemetry(self, msg: Telemetry) -> None:
        now = self.clock()
        with self._lock:
            a = self._agent(msg.sender, now)
            if a is None:
                new = False
            else:
                new = a.telemetry is None or msg.seq != a.telemetry.seq
                a.telemetry, a.telemetry_at = msg, now
            if new and a is not None:
                k = next((i for i, b in enumerate(QP_BUCKETS_MS) if msg.qp_ms <= b),
                         len(QP_BUCKETS_MS))
                a.qp_counts[k] += 1
                a.qp_sum_ms += msg.qp_ms
                a.qp_n += 1
        self._refused(a, msg.sender)

    def add_mission(self, agent_id: str, msg: Mission) -> None:
        now = self.clock()
        with self._lock:
            a = self._agent(agent_id, now)
            if a is not None:
                a.mission, a.mission_at = msg, now
                a.mission_view = {"goal_m": _vec(msg.goal_m), "start_m": _vec(msg.start_m),
                                  "r_min_m": msg.r_min_m, "bounds_min_m": _vec(msg.bounds_min_m),
                                  "bounds_max_m": _vec(msg.bounds_max_m), "sender": msg.sender}
        self._refused(a, agent_id)

    def add_truth(self, msg: Truth) -> None:
        now = self.clock()
        with self._lock:
            self._truth, self._truth_at = msg, now

    def add_status(self, msg: RunStatus) -> None:
        now = self.clock()
        with self._lock:
            self._status, self._status_at = msg, now

    def add_report(self, report: dict[str, Any]) -> None:
        now = self.clock()
        with self._lock:
            self._reports.append({"source": "zenoh", "received_at": now, "report": report})

    def reset(self) -> None:
        """Forget every message, agent and liveliness token (a replay going back in time);
        the drops stay counted."""
        with self._lock:
            self._agents.clear()
            self._truth = self._truth_at = self._status = self._status_at = None
            self._reports.clear()
            self._alive.clear()

    def set_alive(self, role: str, node: str, alive: bool) -> None:
        """A liveliness token of ``role``/``node`` appeared (``alive``) or vanished; roles
        other than :class:`~protocol.keys.Role`'s, and nodes beyond ``max_agents`` per
        role, are refused and counted."""
        if role not in ROLES:
            self.drops.drop("invalid", f"liveliness of unknown role {role[:64]!r}")
            return
        now = self.clock()
        a: _Agent | None = None
        with self._lock:
            nodes = self._alive.setdefault(role, set())
            full = alive and node not in nodes and len(nodes) >= self.max_agents
            if not alive:
                nodes.discard(node)
            elif not full:
                nodes.add(node)
            if role == keys.Role.AGENT and not full:
                a = self._agent(node, now) if alive else self._agents.get(node)
                if a is not None and alive:
                    a.alive = a.seen_alive = True
                    a.lost_at = None
                elif a is not None:
                    a.last_heard = now
                    if a.alive:
                        a.alive = False
                        a.lost_at = now
        if full or (alive and a is None and role == keys.Role.AGENT):
            self._refused(None, node)

    # ------------------------------------------------------------------ queries
    def alive_count(self, role: str) -> int:
        """How many nodes of ``role`` hold a liveliness token now."""
        with self._lock:
            return len(self._alive.get(role, set()))

    def alive_ids(self, role: str) -> set[str]:
        """The nodes of ``role`` that hold a liveliness token now (a copy)."""
        with self._lock:
            return set(self._alive.get(role, ()))

    def agent_ids(self) -> list[str]:
        with self._lock:
            self._forget(self.clock())
            return sorted(self._agents)

    def mission(self, agent_id: str) -> Mission | None:
        with self._lock:
            a = self._agents.get(agent_id)
            return None if a is None else a.mission

    def volume(self, ids: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """The flight volume [m] the last missions of agents ``ids`` span (their bounds'
        union), None if none of them has one yet."""
        with self._lock:
            ms = [a.mission for i in ids if (a := self._agents.get(i)) is not None
                  and a.mission is not None]
        if len(ms) < 2:  # one agent's (the common case): no copying
            return None if not ms else (ms[0].bounds_min_m, ms[0].bounds_max_m)
        return (np.min([m.bounds_min_m for m in ms], axis=0),
                np.max([m.bounds_max_m for m in ms], axis=0))

    def reports(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._reports)

    def _forget(self, now: float) -> None:
        self._forgot_at = now
        gone = [k for k, a in self._agents.items()
                if not a.alive and now - a.last_heard > self.forget_after_s]
        for k in gone:
            del self._agents[k]

    def _position(self, a: _Agent, truth_rows: dict[str, int]) -> tuple[
            list[float] | None, int | None, int | None, str]:
        """Position [m], its stamp [ns], the message's seq, and its source."""
        if a.state is not None and a.state_view is not None:
            return a.state_view[0], a.state.stamp_ns, a.state.seq, "state"
        t = self._truth
        if t is not None and a.id in truth_rows:
            return _vec(t.positions_m[truth_rows[a.id]]), t.stamp_ns, t.seq, "truth"
        return None, None, None, ""

    def _agent_view(self, a: _Agent, now: float, truth_rows: dict[str, int]) -> dict[str, Any]:
        pos, stamp, seq, source = self._position(a, truth_rows)
        plan: dict[str, Any] | None = None
        if a.plan_view is not None and a.plan_at is not None:
            plan = {**a.plan_view, "age_s": round(now - a.plan_at, 3)}
        tel: dict[str, Any] | None = None
        if a.telemetry is not None and a.telemetry_at is not None:
            t = a.telemetry
            tel = {"qp_ms": t.qp_ms, "step_ms": t.step_ms, "status": t.status,
                   "slack_max": t.slack_max, "conflicts": t.conflicts,
                   "neighbours": t.neighbours, "oldest_plan_age_s": t.oldest_plan_age_s,
                   "missed_periods": t.missed_periods, "invalid_dropped": t.invalid_dropped,
                   "arrived": t.arrived, "goal_m": _vec(t.goal_m), "blocked_by": t.blocked_by,
                   "battery_remaining": t.battery_remaining,
                   "battery_voltage_v": t.battery_voltage_v,
                   "age_s": round(now - a.telemetry_at, 3)}
        mission = None if a.mission_view is None else dict(a.mission_view)
        goal = tel["goal_m"] if tel is not None else (mission["goal_m"] if mission else None)
        stale = plan is not None and plan["age_s"] > self.stale_after_s
        if a.lost_at is not None:
            status = "lost"
        elif plan is None:
            status = "waiting"
        elif stale:
            status = "stale"
        else:
            status = plan["status"]
        return {
            "id": a.id, "alive": a.alive, "status": status, "position_m": pos,
            "position_stamp_ns": stamp, "position_seq": seq, "position_source": source,
            "velocity_m_s": a.state_view[1] if a.state_view is not None else None,
            "failsafe": bool(a.state.failsafe) if a.state is not None else False,
            "goal_m": goal, "plan": plan, "telemetry": tel, "mission": mission,
            "plan_age_s": plan["age_s"] if plan is not None else None,
            "lost_for_s": round(now - a.lost_at, 3) if a.lost_at is not None else None,
        }

    def snapshot(self) -> dict[str, Any]:
        """The whole swarm as plain JSON types (see docs/dashboard.md)."""
        now = self.clock()
        with self._lock:
            self._forget(now)
            t = self._truth
            truth_rows = {} if t is None else {a: i for i, a in enumerate(t.ids)}
            agents = [self._agent_view(self._agents[k], now, truth_rows)
                      for k in sorted(self._agents)]
            truth = None
            if t is not None and self._truth_at is not None:
                truth = {"sim_time_s": t.sim_time_s, "violations": t.violations,
                         "min_distance_so_far_m": (t.min_distance_m
                                                   if t.min_distance_m < NO_PAIR_M else None),
                         "age_s": round(now - self._truth_at, 3), "stamp_ns": t.stamp_ns,
                         "n": len(t.ids)}
            status = None
            if self._status is not None and self._status_at is not None:
                s = self._status
                status = {"phase": str(s.phase), "alive": s.alive, "expected": s.expected,
                          "arrived": s.arrived, "elapsed_s": s.elapsed_s, "message": s.message,
                          "min_distance_m": s.min_distance_m if s.min_distance_m < NO_PAIR_M
                          else None, "age_s": round(now - self._status_at, 3)}
            alive_roles = {r: sorted(n) for r, n in self._alive.items() if n}
            connected = self.connected
        missions = [a["mission"] for a in agents if a["mission"] is not None]
        r_min = missions[0]["r_min_m"] if missions else None
        bounds = None
        if missions:
            bounds = {"min_m": [min(m["bounds_min_m"][i] for m in missions) for i in range(3)],
                      "max_m": [max(m["bounds_max_m"][i] for m in missions) for i in range(3)]}
        dmin, pair = closest_pair(agents)
        return {
            "swarm": self.swarm, "now_ns": to_ns(now), "connected": connected,
            "has_data": bool(agents), "agents": agents, "truth": truth, "status": status,
            "alive": alive_roles, "r_min_m": r_min, "bounds": bounds,
            "min_distance_m": dmin, "closest_pair": pair,
            "alerts": alerts(agents, r_min, self.stale_after_s, status),
            "dropped": self.drops.as_dict(),
        }

    def qp_histograms(self) -> dict[str, tuple[list[int], float, int]]:
        """Per agent the QP times its telemetry reported: bucket counts (bounds
        :data:`QP_BUCKETS_MS`, then +Inf), their sum [ms] and count (:mod:`dashboard.metrics`)."""
        with self._lock:
            return {k: (list(a.qp_counts), a.qp_sum_ms, a.qp_n) for k, a in self._agents.items()}


# --------------------------------------------------------------------------- steering
class GoalError(ValueError):
    """A goal request the dashboard refuses; ``status`` is the HTTP status to answer."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def goal_mission(store: SwarmStore, agent_id: str, goal: tuple[float, float, float],
                 seq: int, now: float) -> Mission:
    """The Mission that moves ``agent_id`` to ``goal``, keeping start, r_min and bounds of
    the last mission seen for it.

    :raises GoalError: 404 unknown agent, 409 no mission seen yet, 422 goal outside bounds.
    """
    if not keys.is_valid_id(agent_id) or agent_id not in store.agent_ids():
        raise GoalError(404, f"unknown agent {agent_id!r}")
    last = store.mission(agent_id)
    if last is None:
        raise GoalError(409, f"no mission seen for agent {agent_id!r} yet: its start, r_min and "
                             "bounds are unknown, so its goal cannot be changed")
    g = np.asarray(goal, dtype=float)
    lo, hi = np.asarray(last.bounds_min_m), np.asarray(last.bounds_max_m)
    if not np.isfinite(g).all() or (g < lo).any() or (g > hi).any():
        raise GoalError(422, f"goal {_vec(g)} is outside the swarm bounds: min {_vec(lo)}, "
                             f"max {_vec(hi)} [m]")
    return Mission(sender=SENDER, seq=seq, stamp_ns=to_ns(now), goal_m=g,
                   start_m=last.start_m, r_min_m=last.r_min_m, bounds_min_m=lo, bounds_max_m=hi)


class Bridge(Protocol):
    """What the web app needs: the store and a way to publish."""

    store: SwarmStore

    def publish(self, key: str, msg: Message) -> None: ...

    def next_seq(self, topic: str) -> int: ...


# --------------------------------------------------------------------------- zenoh shell
class ZenohBridge(StoreFeed):
    """Fills a :class:`SwarmStore` from Zenoh and publishes steering messages.

    :meth:`start` runs a thread that opens the session, retrying with backoff (0.5 s up to
    5 s) while it cannot (client mode with no router yet), then drains the stream buffers
    every ``intake_period_s`` (:class:`Intake`; when it wakes more than half a period late,
    the strangers get :data:`BEHIND_SHARE` of their budget) and watches the router link; zenoh
    reconnects an open client session to a restarted router by itself. :meth:`close`
    undeclares and closes.
    """

    def __init__(self, store: SwarmStore, zenoh_config: ZenohConfig,
                 intake_period_s: float = INTAKE_PERIOD_S) -> None:
        super().__init__(store)
        self.cfg = zenoh_config
        self.intake_period_s = float(intake_period_s)
        self.intake = Intake(store.drops, INTAKE_BUDGET * self.intake_period_s,
                             MAX_WAITING_PER_AGENT * store.max_agents,
                             lambda: store.alive_ids(keys.Role.AGENT))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: Any = None
        self._decl: list[Any] = []
        self._pub_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._supervise, name="dashboard-zenoh",
                                            daemon=True)
            self._thread.start()

    def wait_connected(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not self.store.connected and time.monotonic() < deadline:
            self._stop.wait(0.05)
        return self.store.connected

    def _supervise(self) -> None:
        import zenoh

        delay = 0.5
        while not self._stop.is_set():
            try:
                session = zenoh.open(self.cfg.to_zenoh())
            except (zenoh.ZError, ConfigError) as exc:
                log.log(logging.INFO if delay == 0.5 else logging.DEBUG,
                        "no zenoh session yet (%s); retrying with backoff", exc)
                self._stop.wait(delay)
                delay = min(5.0, delay * 2)
                continue
            try:
                self._declare(session)
            except zenoh.ZError:
                session.close()
                raise
            self._session = session
            break
        link_due = 0.0
        t = time.monotonic()
        while not self._stop.is_set():
            s = self._session
            if s is None:
                break
            now = time.monotonic()
            late = now - t > 1.5 * self.intake_period_s  # since the last take's start
            t = now
            self.intake.take(BEHIND_SHARE if late else 1.0)
            if t >= link_due:  # watch the router link (client mode)
                self.store.connected = self._linked(s)
                link_due = t + 0.5
            self._stop.wait(max(0.0, t + self.intake_period_s - time.monotonic()))
        self.store.connected = False

    def _linked(self, s: Any) -> bool:
        try:
            return self.cfg.mode != "client" or bool(list(s.info.routers_zid()))
        except Exception:  # the session is closing
            return False

    def _declare(self, s: Any) -> None:
        import zenoh

        sw = self.swarm
        streams = [(keys.all_missions_key(sw), self._on_mission, False),  # first: the
                   # others are checked against the missions' volumes
                   (keys.all_plans_key(sw), self._on_agent_msg, False),
                   (keys.all_states_key(sw), self._on_agent_msg, False),
                   (keys.all_telemetry_key(sw), self._on_agent_msg, True),
                   (keys.truth_key(sw), self._on_truth, False),
                   (keys.status_key(sw), self._on_status, False)]
        for key, handler, every in streams:
            sub = s.declare_subscriber(key, zenoh.handlers.RingChannel(RING_CAPACITY))
            self._decl.append(sub)
            self.intake.add(sub, handler, every)
        lv = s.liveliness()
        self._decl += [
            s.declare_subscriber(keys.report_key(sw), self._on_report),
            lv.declare_subscriber(keys.all_alive_key(sw), self._on_alive, history=True),
            lv.declare_token(keys.alive_key(sw, keys.Role.DASHBOARD, SENDER)),
        ]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        s, self._session = self._session, None
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except Exception:  # the session may be gone already
                pass
        self._decl.clear()
        self.intake.streams.clear()
        if s is not None:
            s.close()
        self.store.connected = False

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._set_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    # ------------------------------------------------------------------ publishing
    def publish(self, key: str, msg: Message) -> None:
        """Put one message (reliable, blocking congestion control: steering must arrive).

        :raises ConfigError: no session yet.
        """
        import zenoh

        s = self._session
        if s is None:
            raise ConfigError("not connected to the swarm yet (no zenoh session)")
        with self._pub_lock:
            s.put(key, encode(msg), congestion_control=zenoh.CongestionControl.BLOCK)
        self.store.published += 1


def control_message(command: Command, seq: int, now: float) -> Control:
    """A :class:`Control` from the dashboard."""
    return Control(sender=SENDER, seq=seq, stamp_ns=to_ns(now), command=command)
