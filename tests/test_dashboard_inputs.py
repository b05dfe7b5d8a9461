"""What the dashboard takes from the network, through its bridge's own callbacks (samples
as zenoh hands them over, without a session): plausibility by meaning (inside the agent's
mission volume with a margin, drone speeds, stamps near now), a bounded agent table and
bounded live reports; refusals are counted by reason; no message makes a handler raise
(hypothesis: arbitrary valid-looking messages)."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dashboard.bridge import MAX_TABLE_AGENTS, SwarmStore, ZenohBridge
from protocol import keys
from protocol.codec import encode
from protocol.messages import (
    MAX_COORD_M,
    MIN_HORIZON_S,
    Message,
    Mission,
    Phase,
    Plan,
    PlanStatus,
    RunStatus,
    State,
    Telemetry,
    Truth,
)
from protocol.messages import MAX_RADIUS_M as CODEC_MAX_RADIUS_M
from protocol.plausible import MARGIN_M, MAX_SPEED_MPS, MAX_STAMP_SKEW_S
from protocol.session import ZenohConfig

SW = "inp"
BMIN, BMAX = np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 2.0])


def sample(key: str, payload: bytes, kind: Any = zenoh.SampleKind.PUT) -> Any:
    return SimpleNamespace(key_expr=key, payload=payload, kind=kind)


def bridge(clock: Any = time.time, **kw: Any) -> ZenohBridge:
    """A bridge never started: its callbacks are driven by hand."""
    return ZenohBridge(SwarmStore(SW, clock=clock, **kw), ZenohConfig(mode="peer"))


def now_ns() -> int:
    return time.time_ns()


def plan(aid: str, pos: Any = (0.0, 0.0, 1.0), stamp: int | None = None, **kw: Any) -> Plan:
    t = now_ns() if stamp is None else stamp
    ctrl = np.repeat(np.asarray(pos, float)[None], 6, 0)
    return Plan(sender=aid, seq=1, stamp_ns=t, ctrl_pts_m=ctrl, t0_ns=t, horizon_s=3.0,
                degree=3, r_safe_m=kw.get("r_safe_m", 0.4), v_max_mps=kw.get("v_max", 1.7),
                status=PlanStatus.OK)


def state(aid: str, pos: Any = (0.0, 0.0, 1.0), vel: Any = (0.0, 0.0, 0.0),
          stamp: int | None = None) -> State:
    return State(sender=aid, seq=1, stamp_ns=now_ns() if stamp is None else stamp,
                 position_m=pos, velocity_m_s=vel, failsafe=False)


def mission(goal: Any = (1.0, 1.0, 1.0), r_min: float = 0.3, lo: Any = BMIN,
            hi: Any = BMAX) -> Mission:
    return Mission(sender="coordinator", seq=1, stamp_ns=now_ns(), goal_m=goal,
                   start_m=(0.0, 0.0, 1.0), r_min_m=r_min, bounds_min_m=lo, bounds_max_m=hi)


def feed(b: ZenohBridge, aid: str, msg: Message) -> None:
    if isinstance(msg, Mission):
        b._on_mission(sample(keys.mission_key(SW, aid), encode(msg)))
    elif isinstance(msg, Truth):
        b._on_truth(sample(keys.truth_key(SW), encode(msg)))
    elif isinstance(msg, RunStatus):
        b._on_status(sample(keys.status_key(SW), encode(msg)))
    else:
        key = {Plan: keys.plan_key, State: keys.state_key,
               Telemetry: keys.telemetry_key}[type(msg)](SW, aid)
        b._on_agent_msg(sample(key, encode(msg)))


def test_implausible_messages_are_refused_and_counted() -> None:
    b = bridge()
    feed(b, "a0", mission())
    feed(b, "a0", plan("a0"))
    feed(b, "a0", state("a0"))
    ok = b.store.snapshot()["agents"][0]
    assert ok["plan"] is not None and ok["position_m"] == [0.0, 0.0, 1.0]
    edge = BMAX[0] + MARGIN_M - 0.01
    old = now_ns() - round((MAX_STAMP_SKEW_S + 5) * 1e9)
    refused = [
        state("a0", pos=(edge + 0.02, 0.0, 1.0)),  # just outside a0's volume + margin
        state("a0", pos=(5e3, 0.0, 1.0)),  # 5 km away, inside what the codec admits
        state("a0", stamp=old),  # a replay from a minute ago
        state("a0", stamp=now_ns() + round(3600e9)),  # from the future
        plan("a0", pos=(0.0, 0.0, -50.0)),
        plan("a0", r_safe_m=15.0),  # the codec admits 20 m, no scenario asks for it
        plan("a0", stamp=0),
        mission(r_min=15.0),
        mission(goal=(0.0, 0.0, 50.0)),
        mission(goal=(0.0, 0.0, 5e3)),  # far outside its own volume
        Truth(sender="sim", seq=1, stamp_ns=now_ns(), positions_m=[[0.0, 0.0, 5e3]],
              velocities_m_s=[[0.0, 0.0, 0.0]], ids=("a0",), min_distance_m=1e6,
              violations=0, failsafe=(False,), sim_time_s=1.0),
        RunStatus(sender="coordinator", seq=1, stamp_ns=now_ns(), phase=Phase.FLYING,
                  alive=2**62, expected=8, arrived=0, min_distance_m=1.0, elapsed_s=1.0,
                  message=""),
    ]
    for msg in refused:
        feed(b, "a0", msg)
    assert b.store.drops.as_dict() == {"implausible": len(refused)} == {"implausible": 12}
    snap = b.store.snapshot()
    assert snap["agents"][0]["position_m"] == [0.0, 0.0, 1.0]  # the last good one kept
    assert snap["agents"][0]["mission"]["r_min_m"] == 0.3 and snap["truth"] is None
    feed(b, "a0", state("a0", pos=(edge, 0.0, 1.0)))  # inside the margin: believed
    assert b.store.snapshot()["agents"][0]["position_m"] == [round(edge, 4), 0.0, 1.0]


def test_the_agent_table_is_bounded_and_new_senders_beyond_it_are_counted() -> None:
    t = [time.time()]
    b = bridge(clock=lambda: t[0], forget_after_s=30.0)
    n = MAX_TABLE_AGENTS + 88
    for i in range(n):
        feed(b, f"f{i}", state(f"f{i}", stamp=round(t[0] * 1e9)))
    assert len(b.store.agent_ids()) == MAX_TABLE_AGENTS == 512
    assert b.store.drops.as_dict() == {"too_many_agents": 88}
    feed(b, "f0", plan("f0", stamp=round(t[0] * 1e9)))  # a known sender still updates
    assert b.store.drops.count("too_many_agents") == 88
    for i in range(3000):  # liveliness tokens of fake nodes: bounded too
        b._on_alive(sample(keys.alive_key(SW, keys.Role.SIM, f"s{i}"), b""))
    assert b.store.alive_count("sim") == 512
    assert b.store.drops.count("too_many_agents") == 88 + 3000 - 512
    t[0] += 31.0  # none alive, none heard for forget_after_s: forgotten, room again
    feed(b, "late", state("late", stamp=round(t[0] * 1e9)))
    assert b.store.agent_ids() == ["late"]


def test_live_reports_are_bounded_in_size_and_depth() -> None:
    b = bridge()
    key = keys.report_key(SW)
    b._on_report(sample(key, json.dumps({"success": True, "arrived": 3}).encode()))
    b._on_report(sample(key, b"[" * 100_000 + b"]" * 100_000))
    b._on_report(sample(key, json.dumps({"a": [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]
                                                                     ]]]]]]]]]]]]]]]]]]]]]]]}
                                        ).encode()))
    b._on_report(sample(key, b'{"pad": "' + b"x" * (5 * 2**20) + b'"}'))
    b._on_report(sample(key, b"\xff\xfe"))
    b._on_report(sample(key, b"[1, 2]"))
    assert [r["report"] for r in b.store.reports()] == [{"success": True, "arrived": 3}]
    assert b.store.drops.as_dict() == {"invalid": 5}


# --------------------------------------------------------------------------- hypothesis
# Messages a receiver can get: anything the codec admits (it refuses the rest, e.g. 1e308
# coordinates; tests/test_protocol_codec.py), so every number up to the codec's own bounds.
WIDE = st.floats(min_value=-MAX_COORD_M, max_value=MAX_COORD_M, allow_nan=False)
SMALL = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)
POS = st.floats(min_value=0.0, max_value=1e308, allow_nan=False)
RADIUS = st.floats(min_value=0.0, max_value=CODEC_MAX_RADIUS_M, allow_nan=False).filter(bool)
SPEED = st.floats(min_value=0.0, max_value=MAX_SPEED_MPS, allow_nan=False)
NUM = st.one_of(SMALL, WIDE)
U63 = st.integers(min_value=0, max_value=2**63 - 1)
IDS = st.sampled_from(["a0", "a1", "a2", "sim", "coordinator", "dashboard"])
NEAR_NOW = st.integers(min_value=-10**11, max_value=10**11).map(
    lambda d: max(0, time.time_ns() + d))  # within 100 s of now: mostly believed
STAMP = st.one_of(NEAR_NOW, NEAR_NOW, U63)
VEC = st.tuples(NUM, NUM, NUM)
VEL = st.tuples(st.one_of(SMALL, SPEED), SPEED, st.one_of(SMALL, SPEED.map(lambda v: -v)))


@st.composite
def messages(draw: Any) -> tuple[str, Message]:
    aid, seq, stamp = draw(IDS), draw(U63), draw(STAMP)
    head = {"sender": aid, "seq": seq, "stamp_ns": stamp}
    kind = draw(st.sampled_from(["plan", "state", "telemetry", "mission", "truth", "status"]))
    if kind == "plan":
        deg = draw(st.integers(1, 5))
        n = draw(st.integers(max(deg + 1, 4), 8))
        ctrl = np.array(draw(st.lists(VEC, min_size=n, max_size=n)))
        return aid, Plan(**head, ctrl_pts_m=ctrl, t0_ns=draw(STAMP),
                         horizon_s=draw(st.floats(MIN_HORIZON_S, 60.0)), degree=deg,
                         r_safe_m=draw(RADIUS), v_max_mps=draw(SPEED.filter(bool)),
                         status=draw(st.sampled_from(list(PlanStatus))))
    if kind == "state":
        return aid, State(**head, position_m=draw(VEC), velocity_m_s=draw(VEL),
                          failsafe=draw(st.booleans()))
    if kind == "telemetry":
        return aid, Telemetry(**head, qp_ms=draw(POS), step_ms=draw(POS), status="ok",
                              slack_max=draw(POS), conflicts=draw(U63), neighbours=draw(U63),
                              oldest_plan_age_s=draw(POS), missed_periods=draw(U63),
                              invalid_dropped=draw(U63), arrived=draw(st.booleans()),
                              goal_m=draw(VEC), blocked_by=draw(st.sampled_from(["", "a1"])),
                              deadlocks=draw(U63))
    if kind == "mission":
        lo = np.array(draw(VEC))
        hi = np.minimum(lo + np.abs(np.array(draw(VEC))) + 1.0, MAX_COORD_M)
        lo = np.minimum(lo, hi - 1e-3)
        return aid, Mission(sender="coordinator", seq=seq, stamp_ns=stamp, goal_m=draw(VEC),
                            start_m=draw(VEC), r_min_m=draw(RADIUS),
                            bounds_min_m=lo, bounds_max_m=hi)
    if kind == "truth":
        ids = draw(st.lists(IDS, min_size=0, max_size=4, unique=True))
        n = len(ids)
        return aid, Truth(sender="sim", seq=seq, stamp_ns=stamp,
                          positions_m=np.array(draw(st.lists(VEC, min_size=n, max_size=n))
                                               ).reshape(n, 3),
                          velocities_m_s=np.array(draw(st.lists(VEL, min_size=n, max_size=n))
                                                  ).reshape(n, 3),
                          ids=tuple(ids), min_distance_m=draw(POS), violations=draw(U63),
                          failsafe=tuple(draw(st.booleans()) for _ in ids),
                          sim_time_s=draw(POS))
    return aid, RunStatus(sender="coordinator", seq=seq, stamp_ns=stamp,
                          phase=draw(st.sampled_from(list(Phase))), alive=draw(U63),
                          expected=draw(U63), arrived=draw(U63), min_distance_m=draw(POS),
                          elapsed_s=draw(POS), message="m")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(messages(), min_size=1, max_size=12), st.sampled_from([True, False]))
def test_no_message_makes_a_handler_raise(batch: list[tuple[str, Message]],
                                          alive: bool) -> None:
    b = bridge()
    feed(b, "a0", mission())  # one sane agent among whatever comes
    for aid, msg in batch:
        feed(b, aid, msg)
        b._on_alive(sample(keys.alive_key(SW, keys.Role.AGENT, aid), b"",
                           zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE))
    snap = b.store.snapshot()
    json.dumps(snap, allow_nan=False)  # the page gets plain, finite JSON
    from prometheus_client.parser import text_string_to_metric_families

    from dashboard.metrics import DashboardMetrics

    text = DashboardMetrics(b.store, lambda: None).text().decode()
    assert {f.name for f in text_string_to_metric_families(text)} >= {"swarm_agents_known"}
    assert set(b.store.drops.as_dict()) <= {"implausible", "spoofed", "invalid"}


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=80), st.booleans())
def test_no_liveliness_key_makes_the_handler_raise(suffix: str, put: bool) -> None:
    b = bridge()
    for key in (f"swarm/{SW}/alive/{suffix}", f"swarm/{SW}/alive/agent/{suffix}", suffix):
        b._on_alive(sample(key, b"", zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE))
    json.dumps(b.store.snapshot(), allow_nan=False)
    assert sum(len(v) for v in b.store.snapshot()["alive"].values()) <= 3


def test_the_flood_fills_the_table_to_its_cap_and_keeps_the_swarms_own_agents() -> None:
    """faults.flood's states, two rounds through the bridge's handler after the swarm's
    own 8 agents: the table holds 512 (the 8 among them), the fakes beyond it are refused
    as ``too_many_agents`` and the liars' stale states as ``implausible``."""
    from faults.flood import FLOOD_LIARS, flood_ids, flood_round

    br = bridge()
    own = [f"a{i}" for i in range(8)]
    for a in own:
        br._on_agent_msg(sample(keys.plan_key(SW, a), encode(plan(a))))
    fakes = flood_ids(400)
    sent = {"flood_state": 0, "flood_implausible": 0}
    for k in range(2):
        for kind, key, payload in flood_round(SW, fakes, k, now_ns()):
            sent[kind] += 1
            br._on_agent_msg(sample(key, payload))
    ids = br.store.agent_ids()
    drops = br.store.drops.as_dict()
    assert len(ids) == MAX_TABLE_AGENTS and set(own) <= set(ids)
    assert sent["flood_implausible"] == drops["implausible"] == 2 * FLOOD_LIARS
    beyond = len(own) + len(fakes) - FLOOD_LIARS - MAX_TABLE_AGENTS  # 16 find no row
    assert beyond == 16 and drops["too_many_agents"] == 2 * beyond  # a state each round
