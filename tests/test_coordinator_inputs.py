"""What the coordinator takes from the network, through its own input handlers (its
subscriptions' ring buffers and callbacks, on a stand-in session): implausible telemetry,
truth and missions are refused and counted with a reason, and no message, however odd,
makes a handler or the run loop raise (hypothesis)."""

from __future__ import annotations

import json
import time
from collections import deque
from types import SimpleNamespace
from typing import Any

import numpy as np
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coordinator.process import Coordinator, CoordinatorConfig
from protocol import keys
from protocol.codec import encode
from protocol.datagram import pack
from protocol.messages import (
    MAX_COORD_M,
    MAX_RADIUS_M,
    MAX_SPEED_MPS,
    Message,
    Mission,
    Phase,
    Plan,
    PlanStatus,
    Telemetry,
    Truth,
)
from protocol.plausible import MAX_STAMP_SKEW_S
from protocol.scenario import resolve_scenario

SW = "cin"
SC = resolve_scenario("paper-4")


class Sub:
    """A declared subscriber: a ring channel (``try_recv``) or a callback."""

    def __init__(self, handler: Any) -> None:
        self.handler = handler
        self.queue: deque[Any] = deque()

    def try_recv(self) -> Any:
        return self.queue.popleft() if self.queue else None

    def undeclare(self) -> None:
        pass


class Session:
    """The part of a zenoh session the coordinator uses; ``put`` records."""

    def __init__(self) -> None:
        self.subs: dict[str, Sub] = {}
        self.put_keys: list[str] = []

    def declare_subscriber(self, key: str, handler: Any, history: bool = False) -> Sub:
        self.subs[key] = Sub(handler)
        return self.subs[key]

    def declare_token(self, key: str) -> Sub:
        return Sub(None)

    def liveliness(self) -> Session:
        return self

    def put(self, key: str, payload: bytes, **kw: Any) -> None:
        self.put_keys.append(key)


def sample(key: str, payload: bytes, kind: Any = zenoh.SampleKind.PUT) -> Any:
    return SimpleNamespace(key_expr=key, payload=payload, kind=kind)


class Datagrams:
    """The datagram path: what the relay would hand over."""

    def __init__(self) -> None:
        self.queue: list[bytes] = []

    def drain(self) -> list[bytes]:
        out, self.queue = self.queue, []
        return out


def coordinator(clock: Any = time.time) -> tuple[Coordinator, Session]:
    s = Session()
    cfg = CoordinatorConfig(scenario="paper-4", swarm=SW, ready_timeout_s=0.0)
    c = Coordinator(cfg, SC, s, clock=clock, out=lambda _: None,  # type: ignore[arg-type]
                    datagrams=Datagrams())  # type: ignore[arg-type]
    return c, s


def deliver(c: Coordinator, s: Session, aid: str, msg: Message, datagram: bool = False) -> None:
    if isinstance(msg, Plan | Telemetry) and datagram:
        key = (keys.plan_key if isinstance(msg, Plan) else keys.telemetry_key)(SW, aid)
        # a frame from the agent, as the link passes them on after checking the tag
        frame = pack(f"agent-{aid}", key, encode(msg), b"k" * 32, time.time_ns() // 1000)
        c.datagrams.queue.append(frame)  # type: ignore[union-attr]
    elif isinstance(msg, Telemetry):
        s.subs[keys.all_telemetry_key(SW)].queue.append(
            sample(keys.telemetry_key(SW, aid), encode(msg)))
    elif isinstance(msg, Truth):
        s.subs[keys.truth_key(SW)].queue.append(sample(keys.truth_key(SW), encode(msg)))
    elif isinstance(msg, Mission):
        c._on_mission(sample(keys.mission_key(SW, aid), encode(msg)))


def fly(c: Coordinator) -> None:
    c._on_sim_alive(sample(keys.alive_key(SW, keys.Role.SIM, "sim"), b""))
    for aid in c.machine.ids:
        c._on_agent_alive(sample(keys.alive_key(SW, keys.Role.AGENT, aid), b""))
    c.machine.begin(c.clock())
    c.machine.step(c.clock())
    assert c.machine.phase == Phase.FLYING


def tel(aid: str, seq: int = 1, stamp: int | None = None, goal: Any = (0.0, 0.0, 1.0),
        qp_ms: float = 0.5) -> Telemetry:
    return Telemetry(sender=aid, seq=seq, stamp_ns=time.time_ns() if stamp is None else stamp,
                     qp_ms=qp_ms, step_ms=1.0, status="ok", slack_max=0.0, conflicts=0,
                     neighbours=3, oldest_plan_age_s=0.1, missed_periods=0, invalid_dropped=0,
                     arrived=False, goal_m=goal, blocked_by="")


def truth(pos: Any, stamp: int | None = None, seq: int = 1) -> Truth:
    p = np.asarray(pos, float)
    return Truth(sender="sim", seq=seq, stamp_ns=time.time_ns() if stamp is None else stamp,
                 positions_m=p, velocities_m_s=np.zeros_like(p), ids=("a0", "a1", "a2", "a3"),
                 min_distance_m=0.8, violations=0, failsafe=(False,) * 4, sim_time_s=1.0)


def steer(goal: Any, stamp: int | None = None) -> Mission:
    return Mission(sender="dashboard", seq=1, stamp_ns=time.time_ns() if stamp is None
                   else stamp, goal_m=goal, start_m=SC.agents[0].start, r_min_m=0.3,
                   bounds_min_m=SC.bounds_min, bounds_max_m=SC.bounds_max)


def test_implausible_inputs_are_refused_counted_and_the_good_ones_kept() -> None:
    c, s = coordinator()
    fly(c)
    starts = np.array(SC.starts())
    deliver(c, s, "a0", tel("a0", seq=1))
    deliver(c, s, "a0", tel("a0", seq=2, qp_ms=1e300))  # an absurd solve time
    deliver(c, s, "a0", tel("a0", seq=3, goal=(0.0, 0.0, 1e3)))  # a kilometre up
    old = time.time_ns() - round((MAX_STAMP_SKEW_S + 1) * 1e9)
    deliver(c, s, "a0", tel("a0", seq=4, stamp=old))
    deliver(c, s, "a0", truth(starts))
    c._poll()
    assert c.machine.rec.agents["a0"].telemetry_seen == 1 and c.machine.rec.truth_count == 1
    far = starts.copy()
    far[2] = (0.0, 0.0, 1e3)  # one drone a kilometre up
    deliver(c, s, "a0", truth(far, seq=2))
    deliver(c, s, "a0", truth(starts, seq=3, stamp=old))
    c._poll()
    assert c.machine.rec.truth_count == 1  # the last good truth stays
    inside = np.array(SC.bounds_max) - 0.1
    for msg in (steer((0.0, 0.0, 99.0)), steer(np.array(SC.bounds_max) + 0.5),
                steer((0.0, 0.0, 1.0), stamp=old)):
        deliver(c, s, "a0", msg)
    assert c.machine.goal_changes == []
    deliver(c, s, "a0", steer(inside))
    assert [g for _, g, _ in c.machine.goal_changes] == [inside.round(3).tolist()]
    assert c.drops.as_dict() == {"implausible": 8}


# --------------------------------------------------------------------------- hypothesis
# Messages a receiver can get: anything the codec admits (it refuses the rest, e.g. 1e308
# coordinates; tests/test_protocol_codec.py), so every number up to the codec's own bounds.
NUM = st.one_of(st.floats(-3.0, 3.0), st.floats(-MAX_COORD_M, MAX_COORD_M, allow_nan=False))
POS = st.floats(0.0, 1e308, allow_nan=False)
RADIUS = st.floats(0.0, MAX_RADIUS_M, allow_nan=False).filter(bool)
SPEED = st.floats(-MAX_SPEED_MPS, MAX_SPEED_MPS, allow_nan=False)
U63 = st.integers(0, 2**63 - 1)
NEAR_NOW = st.integers(-10**11, 10**11).map(lambda d: max(0, time.time_ns() + d))
STAMP = st.one_of(NEAR_NOW, NEAR_NOW, U63)
AID = st.sampled_from(["a0", "a1", "a2", "a3", "zz"])
VEC = st.tuples(NUM, NUM, NUM)
NEARBY = st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5), st.floats(0.0, 2.5))


@st.composite
def inputs(draw: Any) -> tuple[str, Message]:
    aid = draw(AID)
    kind = draw(st.sampled_from(["telemetry", "truth", "mission", "plan"]))
    if kind == "plan":
        return aid, Plan(sender=aid, seq=draw(U63), stamp_ns=draw(STAMP),
                         ctrl_pts_m=np.array(draw(st.lists(st.one_of(NEARBY, VEC), min_size=6,
                                                           max_size=6))),
                         t0_ns=draw(STAMP), horizon_s=3.0, degree=3, r_safe_m=draw(RADIUS),
                         v_max_mps=abs(draw(SPEED.filter(bool))), status=PlanStatus.OK)
    if kind == "telemetry":
        return aid, Telemetry(
            sender=aid, seq=draw(U63), stamp_ns=draw(STAMP), qp_ms=draw(POS), step_ms=draw(POS),
            status=draw(st.sampled_from(["ok", "lost", "brake", "fallback"])),
            slack_max=draw(POS), conflicts=draw(U63), neighbours=draw(U63),
            oldest_plan_age_s=draw(POS), missed_periods=draw(U63), invalid_dropped=draw(U63),
            arrived=draw(st.booleans()), goal_m=draw(st.one_of(VEC, NEARBY)),
            blocked_by=draw(st.sampled_from(["", "a1", "zz"])), deadlocks=draw(U63))
    if kind == "truth":
        ids = draw(st.one_of(st.just(["a0", "a1", "a2", "a3"]),
                             st.lists(AID, max_size=5, unique=True)))
        n = len(ids)
        rows = draw(st.lists(st.one_of(NEARBY, VEC), min_size=n, max_size=n))
        return aid, Truth(sender="sim", seq=draw(st.one_of(st.integers(0, 50), U63)),
                          stamp_ns=draw(STAMP), positions_m=np.array(rows).reshape(n, 3),
                          velocities_m_s=np.array(draw(st.lists(st.tuples(SPEED, SPEED, SPEED),
                                                                min_size=n, max_size=n))
                                                  ).reshape(n, 3),
                          ids=tuple(ids), min_distance_m=draw(POS), violations=draw(U63),
                          failsafe=tuple(draw(st.booleans()) for _ in ids), sim_time_s=draw(POS))
    return aid, Mission(sender=draw(st.sampled_from(["dashboard", "coordinator", "x"])),
                        seq=draw(U63), stamp_ns=draw(STAMP), goal_m=draw(st.one_of(NEARBY, VEC)),
                        start_m=draw(VEC), r_min_m=draw(RADIUS),
                        bounds_min_m=SC.bounds_min, bounds_max_m=SC.bounds_max)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(inputs(), min_size=1, max_size=15), st.booleans())
def test_no_input_makes_the_coordinator_raise(batch: list[tuple[str, Message]],
                                              flying: bool) -> None:
    c, s = coordinator()
    if flying:
        fly(c)
    for k, (aid, msg) in enumerate(batch):
        deliver(c, s, aid, msg, datagram=k % 2 == 1)
        if k % 3 == 2:
            c._on_agent_alive(sample(keys.alive_key(SW, keys.Role.AGENT, aid), b"",
                                     zenoh.SampleKind.DELETE))
        c._poll()
        c._poll_datagrams()
        c.machine.step(c.clock())
    report = c.machine.report()
    json.dumps(report)
    assert c.drops.count("failed") == 0, c.drops.as_dict()
    # each refusal has its reason (a seq far from the clock: "seq"), none is a failure
    assert set(c.drops.as_dict()) <= {"implausible", "unknown", "invalid", "spoofed", "seq"}


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80), st.booleans())
def test_no_liveliness_key_makes_the_coordinator_raise(suffix: str, put: bool) -> None:
    c, _ = coordinator()
    kind = zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE
    for key in (f"swarm/{SW}/alive/agent/{suffix}", suffix):
        c._on_agent_alive(sample(key, b"", kind))
        c._on_sim_alive(sample(key, b"", kind))
    c.machine.step(c.clock())
    assert c.drops.count("failed") == 0
