"""Plan batches (protocol.batch): the frame, and a real router session batching plans for
an agent transport that reads only the batches."""

from __future__ import annotations

import math
import re
import time
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.neighbours import NeighbourTable
from agent.transport import neighbour_plan_from_wire, neighbour_plans_from_batch
from agent.zenoh_transport import ZenohTransport
from coordinator.launcher import AGENT_STATE_HZ, agent_state_rate, batches_wanted
from coordinator.swarm import free_port
from protocol import keys
from protocol.batch import BATCH_VERSION, MAX_BATCH_PLANS, PlanBatcher, pack_batch, unpack_batch
from protocol.codec import encode
from protocol.errors import ProtocolError, SwarmError
from protocol.messages import MAX_COORD_M, MAX_RADIUS_M, MIN_HORIZON_S, Plan
from protocol.session import ZenohConfig, declare_stream_publisher, open_session
from tests.test_protocol_fuzz import EDGES, FUZZ, cut_and_flipped

SW = "pb"


def plan(sender: str, seq: int) -> Plan:
    ctrl = np.linspace([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], 6)
    return Plan(sender=sender, seq=seq, stamp_ns=time.time_ns(), ctrl_pts_m=ctrl,
                t0_ns=time.time_ns(), horizon_s=3.0, degree=3, r_safe_m=0.3, v_max_mps=1.0,
                status="ok")


def _plans() -> list[Plan]:
    """Plans of several layouts and statuses, with edge values that are still valid."""
    out = []
    for i, (n, degree, status) in enumerate([(6, 3, "ok"), (4, 1, "brake"), (8, 5, "lost"),
                                             (32, 3, "fallback"), (6, 2, "hold")]):
        ctrl = np.linspace([0.0, -MAX_COORD_M, 1.0], [1e-300, MAX_COORD_M, -0.0], n)
        out.append(Plan(sender=f"a-{i}_X", seq=[0, 2**63 - 1, 7, 1, 3][i],
                        stamp_ns=time.time_ns(), ctrl_pts_m=ctrl, t0_ns=[0, 1, 2**63 - 1, 5, 9][i],
                        horizon_s=[3.0, 60.0, MIN_HORIZON_S, 0.2, 5.0][i], degree=degree,
                        r_safe_m=[0.3, 1e-9, MAX_RADIUS_M, 0.15, 1.0][i], v_max_mps=1.0 + i,
                        status=status))
    return out


RAW = [(keys.plan_key(SW, "a1"), b"junk"), (keys.plan_key(SW, "c"), encode(plan("x", 1)))]


def test_batch_round_trip_gives_the_same_plans_and_neighbour_plans_as_direct_ones() -> None:
    plans = _plans()
    batch = unpack_batch(pack_batch(plans, RAW))
    assert len(batch) == len(plans) and batch.raw == RAW
    assert batch.plans() == plans
    assert not batch.ctrl_pts_m.flags.writeable
    for got, msg in zip(neighbour_plans_from_batch(batch), plans, strict=True):
        want = neighbour_plan_from_wire(msg)
        assert got._replace(ctrl=None) == want._replace(ctrl=None)
        assert [type(x) for x in got] == [type(x) for x in want]
        assert np.array_equal(got.ctrl, want.ctrl) and got.ctrl.dtype == np.float64
        assert not got.ctrl.flags.writeable
    empty = unpack_batch(pack_batch([]))
    assert len(empty) == 0 and empty.raw == [] and empty.ctrl_pts_m.shape == (0, 3)
    with pytest.raises(ValueError):
        pack_batch([], [("k", b"")] * (MAX_BATCH_PLANS + 1))


FRAME = msgpack.unpackb(pack_batch(_plans(), RAW), raw=False)
F8_EDGES = [0.0, -0.0, -1.0, 60.0000001, math.inf, -math.inf, math.nan, 1e308 * 10]


def _f8(values: list[float]) -> bytes:
    return np.array(values, dtype="<f8").tobytes()


def _column(name: str, i: int, value: Any, frame: dict[str, Any] = FRAME) -> dict[str, Any]:
    """``frame`` with item ``i`` of column ``name`` (a list, or float64 bytes) set to
    ``value``; unchanged if it has no item ``i``."""
    out = dict(frame)
    col = out[name]
    if isinstance(col, bytes):
        if len(col) % 8 or i >= len(col) // 8:
            return out
        arr = np.frombuffer(col, dtype="<f8").copy()
        arr[i] = value
        out[name] = arr.tobytes()
    elif i < len(col):
        out[name] = [*col[:i], value, *col[i + 1:]]
    return out


# (column, item, value, what the error names): each breaks one rule of a Plan field
BROKEN = [
    ("sender", 1, "a/1", "sender[1]"), ("sender", 0, "", "sender[0]"), ("sender", 2, 7, "sender[2]"),
    ("sender", 0, "x" * 33, "sender[0]"),
    ("seq", 1, 2**63, "seq[1]"), ("seq", 0, -1, "seq[0]"), ("seq", 0, True, "seq[0]"),
    ("seq", 2, 1.0, "seq[2]"), ("stamp_ns", 3, None, "stamp_ns[3]"), ("t0_ns", 4, -5, "t0_ns[4]"),
    ("degree", 0, 0, "degree[0]"), ("degree", 2, 6, "degree[2]"), ("degree", 1, 4, "n_ctrl[1]"),
    ("n_ctrl", 3, 33, "n_ctrl[3]"), ("n_ctrl", 1, 3, "n_ctrl[1]"), ("n_ctrl", 0, 5, "ctrl_pts_m"),
    ("status", 0, "OK", "status[0]"), ("status", 4, None, "status[4]"),
    ("horizon_s", 0, 0.0, "horizon_s[0]"), ("horizon_s", 1, 60.0000001, "horizon_s[1]"),
    ("horizon_s", 2, math.nan, "horizon_s[2]"), ("horizon_s", 3, 1e-300, "horizon_s[3]"),
    ("horizon_s", 4, 0.0499, "horizon_s[4]"), ("r_safe_m", 3, -0.0, "r_safe_m[3]"),
    ("r_safe_m", 0, math.inf, "r_safe_m[0]"), ("v_max_mps", 4, math.nan, "v_max_mps[4]"),
    ("ctrl_pts_m", 7, math.nan, "ctrl_pts_m"), ("ctrl_pts_m", 0, -math.inf, "ctrl_pts_m"),
]


def test_a_batch_breaking_any_plan_rule_is_rejected_naming_the_field_and_plan() -> None:
    assert len(unpack_batch(msgpack.packb(FRAME, use_bin_type=True))) == 5
    for name, i, value, named in BROKEN:
        data = msgpack.packb(_column(name, i, value), use_bin_type=True)
        with pytest.raises(ProtocolError, match=re.escape(named)):
            unpack_batch(data)
    frames = [
        {"v": 1, "plans": []}, {**FRAME, "v": BATCH_VERSION + 1}, {**FRAME, "v": 2}, {**FRAME, "extra": 1},
        {k: v for k, v in FRAME.items() if k != "status"}, {**FRAME, "seq": FRAME["seq"][:-1]},
        {**FRAME, "sender": "a1"}, {**FRAME, "horizon_s": FRAME["horizon_s"][:-1]},
        {**FRAME, "r_safe_m": [0.3] * 5}, {**FRAME, "ctrl_pts_m": FRAME["ctrl_pts_m"] + _f8([0])},
        {**FRAME, "raw": "x"}, [1, 2],
    ]
    for frame in frames:
        with pytest.raises(ProtocolError):
            unpack_batch(msgpack.packb(frame, use_bin_type=True))
    # a malformed raw entry is skipped and counted; the plans and the good entries are kept
    good = [keys.plan_key(SW, "a1"), b"junk"]
    for bad in (["k"], [1, b"x"], ["k", "s"], 7):
        batch = unpack_batch(msgpack.packb({**FRAME, "raw": [bad, good]}, use_bin_type=True))
        assert (len(batch), batch.bad_raw, batch.raw) == (5, 1, [tuple(good)])
    for data in (b"junk", b"", msgpack.packb(FRAME, use_bin_type=True)[:-3]):
        with pytest.raises(ProtocolError):
            unpack_batch(data)


@st.composite
def mutated_frames(draw: st.DrawFn) -> dict[str, Any]:
    """FRAME with one to three items, columns or keys replaced by edge values."""
    frame = dict(FRAME)
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(sorted(FRAME)))
        op = draw(st.sampled_from(["item", "item", "column", "delete"]))
        if op == "item" and isinstance(frame.get(name), list | bytes) and name not in ("v", "raw"):
            i = draw(st.integers(0, 4))
            edges = F8_EDGES if isinstance(frame[name], bytes) else EDGES
            frame = _column(name, i, draw(st.sampled_from(edges)), frame)
        elif op == "delete":
            frame.pop(name, None)
        else:
            frame[name] = draw(st.one_of(st.sampled_from(EDGES), st.binary(max_size=64),
                                         st.lists(st.sampled_from(EDGES), max_size=6)))
    return frame


@FUZZ
@given(mutated_frames())
def test_a_mutated_batch_is_rejected_or_holds_only_valid_plans(frame: dict[str, Any]) -> None:
    """unpack_batch accepts no plan the Plan class would refuse: plans() re-checks each."""
    try:
        batch = unpack_batch(msgpack.packb(frame, use_bin_type=True))
    except ProtocolError:
        return
    plans = batch.plans()  # raises ProtocolError (failing the test) on any looser rule
    assert len(neighbour_plans_from_batch(batch)) == len(plans)


@FUZZ
@given(st.data())
def test_a_cut_or_flipped_batch_is_rejected_or_holds_only_valid_plans(data: st.DataObject) -> None:
    for payload in cut_and_flipped(pack_batch(_plans(), RAW), data):
        try:
            batch = unpack_batch(payload)
        except ProtocolError:
            continue
        batch.plans()


def test_router_batches_plans_and_a_batch_reading_agent_takes_each_once() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as rs:
        batcher = PlanBatcher(rs, 0.05).start()
        try:
            with open_session(ZenohConfig(mode="client", connect=[ep])) as sa, \
                    open_session(ZenohConfig(mode="client", connect=[ep])) as sb:
                tb = ZenohTransport(sb, SW, "b", plan_batches=True)
                table = NeighbourTable("b")
                tb.start(table)
                pub = declare_stream_publisher(sa, keys.plan_key(SW, "a"))
                spoof = declare_stream_publisher(sa, keys.plan_key(SW, "c"))
                deadline = time.monotonic() + 10.0
                seq = 0
                while table.accepted == 0 and time.monotonic() < deadline:
                    seq += 1
                    pub.put(encode(plan("a", seq)))  # until the routes exist (bounded)
                    time.sleep(0.06)
                    tb.poll()
                assert table.accepted >= 1
                # three plans within one interval: the batch carries only the newest
                n0, b0 = table.accepted, batcher.batches
                for k in range(1, 4):
                    pub.put(encode(plan("a", seq + k)))
                spoof.put(encode(plan("x", 99)))  # sender x on c's key
                time.sleep(0.3)
                tb.poll()
                assert batcher.batches > b0
                assert table.accepted - n0 <= 2  # 3 plans, batched: 1 (or 2 if split)
                assert table.predictions(time.time(), np.zeros(1))[0].id == "a"
                assert tb.drops.count("spoofed") == 1
                tb.close()
        finally:
            batcher.close()
    assert batcher.received >= 5


def test_one_junk_plan_over_4_mib_does_not_cost_the_batch_its_valid_plans() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as rs:
        batcher = PlanBatcher(rs, 0.05).start()
        try:
            with open_session(ZenohConfig(mode="client", connect=[ep])) as sa, \
                    open_session(ZenohConfig(mode="client", connect=[ep])) as sb:
                tb = ZenohTransport(sb, SW, "b", plan_batches=True)
                table = NeighbourTable("b")
                tb.start(table)
                pub = declare_stream_publisher(sa, keys.plan_key(SW, "a"))
                junk = declare_stream_publisher(sa, keys.plan_key(SW, "c"))
                deadline, seq = time.monotonic() + 10.0, 0
                while table.accepted == 0 and time.monotonic() < deadline:
                    seq += 1
                    pub.put(encode(plan("a", seq)))  # until the routes exist (bounded)
                    time.sleep(0.06)
                    tb.poll()
                n0, invalid0 = table.accepted, tb.drops.count("invalid")
                junk.put(b"\x00" * (5 * 1024 * 1024))  # over the batch limit on its own
                pub.put(encode(plan("a", seq + 1)))
                deadline = time.monotonic() + 5.0
                while table.accepted == n0 and time.monotonic() < deadline:
                    time.sleep(0.05)
                    tb.poll()
                assert table.accepted == n0 + 1  # the valid plan of that batch is used
                assert tb.drops.count("invalid") == invalid0 + 1  # the junk, counted once
                tb.close()
        finally:
            batcher.close()


def test_launcher_turns_batches_on_for_large_swarms_only_with_its_own_router() -> None:
    assert not batches_wanted("auto", 8, False)
    assert batches_wanted("auto", 32, False)
    assert not batches_wanted("auto", 64, True)
    assert batches_wanted("on", 4, False) and not batches_wanted("off", 64, False)
    with pytest.raises(SwarmError, match="--router"):
        batches_wanted("on", 8, True)


def test_launcher_downsamples_states_to_agents_with_batches_or_when_asked() -> None:
    assert agent_state_rate("auto", True, False) == AGENT_STATE_HZ
    assert agent_state_rate("auto", False, False) is None  # small swarms: every state
    assert agent_state_rate("auto", True, True) is None  # an external router: not ours
    assert agent_state_rate("all", True, False) is None
    assert agent_state_rate("25", False, False) == 25.0
    for bad in ("4", "51", "fast", "nan"):
        with pytest.raises(SwarmError, match=f"--agent-state-hz: '{bad}'"):
            agent_state_rate(bad, True, False)
    with pytest.raises(SwarmError, match="--router"):
        agent_state_rate("10", False, True)


def test_agents_get_batches_from_a_router_with_access_control() -> None:
    """The router's batcher subscribes to every swarm's plan keys at once; under the run's
    access control that subscription must still reach the agents, whose declared
    publishers send a plan to the router only while they see a subscriber for it."""
    import contextlib

    from coordinator.swarm import Swarm
    from protocol.clock import to_ns

    with Swarm("acl-batch") as swarm, contextlib.ExitStack() as stack:
        swarm.start_router(batch_plans_s=0.1, agent_ids=["a0", "a1"])
        rx = stack.enter_context(open_session(swarm.client_config("agent-a1")))
        tr = ZenohTransport(rx, "acl-batch", "a1", plan_batches=True)
        table = NeighbourTable("a1")
        tr.start(table)
        stack.callback(tr.close)
        tx = stack.enter_context(open_session(swarm.client_config("agent-a0")))
        pub = declare_stream_publisher(tx, keys.plan_key("acl-batch", "a0"))
        stack.callback(pub.undeclare)
        deadline = time.monotonic() + 10.0
        sent = 0
        while time.monotonic() < deadline and tr.received_plans < 5:
            now = time.time()
            pub.put(encode(Plan(sender="a0", seq=int(now * 1e6), stamp_ns=to_ns(now),
                                ctrl_pts_m=np.zeros((6, 3)) + [0.0, 0.0, 1.0],
                                t0_ns=to_ns(now), horizon_s=3.0, degree=3, r_safe_m=0.45,
                                v_max_mps=1.7, status="ok")))
            sent += 1
            time.sleep(0.1)
            tr.poll()
        assert tr.received_plans >= 5, f"{tr.received_plans} of {sent} plans reached a1"
        assert table.plan("a0") is not None and tr.drops.as_dict() == {}


def test_a_flush_that_raises_does_not_stop_the_batcher() -> None:
    """An unexpected error in one interval's flush is counted and logged; the next intervals
    run (a dead batcher thread would leave every batch-reading agent without plans)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohConfig(mode="router", listen=[ep])) as rs:
        batcher = PlanBatcher(rs, 0.02)
        real, calls = batcher.flush, []

        def flaky() -> None:
            calls.append(1)
            if len(calls) <= 2:
                raise RuntimeError("boom")
            real()
        batcher.flush = flaky  # type: ignore[method-assign]
        batcher.start()
        try:
            deadline = time.monotonic() + 10.0
            while len(calls) < 6 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert batcher.flush_failures == 2 and len(calls) >= 6
            assert batcher._thread.is_alive()
        finally:
            batcher.close()
