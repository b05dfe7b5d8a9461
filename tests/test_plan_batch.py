"""Plan batches (protocol.batch): the frame, and a real router session batching plans for
an agent transport that reads only the batches."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from agent.neighbours import NeighbourTable
from agent.zenoh_transport import ZenohTransport
from coordinator.launcher import AGENT_STATE_HZ, agent_state_rate, batches_wanted, free_port
from protocol import keys
from protocol.batch import MAX_BATCH_PLANS, PlanBatcher, pack_batch, unpack_batch
from protocol.codec import encode
from protocol.errors import ProtocolError, SwarmError
from protocol.messages import Plan
from protocol.session import ZenohConfig, declare_stream_publisher, open_session

SW = "pb"


def plan(sender: str, seq: int) -> Plan:
    ctrl = np.linspace([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], 6)
    return Plan(sender=sender, seq=seq, stamp_ns=time.time_ns(), ctrl_pts_m=ctrl,
                t0_ns=time.time_ns(), horizon_s=3.0, degree=3, r_safe_m=0.3, v_max_mps=1.0,
                status="ok")


def test_batch_frame_round_trip_and_malformed_batches_are_rejected() -> None:
    items = [(keys.plan_key(SW, f"a{i}"), encode(plan(f"a{i}", i))) for i in range(5)]
    assert unpack_batch(pack_batch(items)) == items
    assert unpack_batch(pack_batch([])) == []
    bad = [b"junk", msgpack.packb([1, 2]), msgpack.packb({"v": 2, "plans": []}),
           msgpack.packb({"v": 1, "plans": "x"}), msgpack.packb({"v": 1, "plans": [["k"]]}),
           msgpack.packb({"v": 1, "plans": [[1, b"x"]]}),
           msgpack.packb({"v": 1, "plans": [["k", "not bytes"]]}),
           msgpack.packb({"v": 1, "plans": [], "extra": 1})]
    for data in bad:
        with pytest.raises(ProtocolError):
            unpack_batch(data)
    with pytest.raises(ValueError):
        pack_batch([("k", b"")] * (MAX_BATCH_PLANS + 1))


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
