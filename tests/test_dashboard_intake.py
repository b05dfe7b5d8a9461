"""The dashboard's intake (dashboard.bridge.Intake): the newest sample of each key, a time
budget for the samples of agents without a liveliness token, the swarm's own first, a bound
on what waits. Ring buffers stand in for zenoh's (a list with ``try_recv``); the handlers
are the bridge's own where the store is involved."""

from __future__ import annotations

import time
from types import SimpleNamespace
from typing import Any

from dashboard.bridge import SwarmStore, ZenohBridge
from dashboard.intake import Intake
from protocol import keys
from protocol.codec import DropCounter, encode
from protocol.messages import State
from protocol.session import ZenohConfig

SW = "intake"


class Ring:
    """A ring-channel subscriber's ``try_recv``: the samples put, oldest first."""

    def __init__(self) -> None:
        self.samples: list[Any] = []

    def put(self, key: str, payload: bytes = b"") -> None:
        self.samples.append(SimpleNamespace(key_expr=key, payload=payload))

    def try_recv(self) -> Any:
        return self.samples.pop(0) if self.samples else None


class Clock:
    """A clock that advances ``step`` seconds each time it is read."""

    def __init__(self, step: float) -> None:
        self.t, self.step = 0.0, step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def state(aid: str, seq: int, x: float = 0.0) -> bytes:
    return encode(State(sender=aid, seq=seq, stamp_ns=time.time_ns(), position_m=(x, 0.0, 1.0),
                        velocity_m_s=(0.0, 0.0, 0.0), failsafe=False))


def test_only_the_newest_sample_of_each_key_is_decoded() -> None:
    store = SwarmStore(SW)
    br = ZenohBridge(store, ZenohConfig(mode="peer"))
    ring = Ring()
    br.intake.add(ring, br._on_agent_msg)
    for k in range(5):
        for a in ("a0", "a1", "a2"):
            ring.put(keys.state_key(SW, a), state(a, 100 + k, x=float(k)))
    assert br.intake.take() == 3
    assert (br.intake.taken, br.intake.superseded) == (15, 12)
    snap = store.snapshot()
    assert [a["position_seq"] for a in snap["agents"]] == [104] * 3
    assert [a["position_m"][0] for a in snap["agents"]] == [4.0] * 3


def test_a_budget_bounds_the_strangers_and_the_swarms_own_come_first() -> None:
    """The fake clock advances 10 ms a reading, the budget is 30 ms: of 10 strangers' keys
    2 are handled a call (the longest waiting first), while the 2 agents holding a
    liveliness token and the swarm-wide truth are handled every call."""
    seen: list[str] = []
    intake = Intake(DropCounter(), budget_s=0.030, max_waiting=100,
                    priority=lambda: {"a0", "a1"}, clock=Clock(0.010))
    ring = Ring()
    intake.add(ring, lambda s: seen.append(str(s.key_expr)))
    strangers = [keys.state_key(SW, f"f{i}") for i in range(10)]
    own = [keys.state_key(SW, "a0"), keys.state_key(SW, "a1"), keys.truth_key(SW)]
    for key in strangers + own:
        ring.put(key)
    assert intake.take() == 3 + 2
    assert seen[:3] == own and seen[3:] == strangers[:2]
    for key in own + strangers[:2]:  # newer samples: the own again, two strangers again
        ring.put(key)
    seen.clear()
    intake.take()
    assert seen[:3] == own and seen[3:] == strangers[2:4]  # the longest waiting first
    assert len(intake.waiting) == 8 and intake.superseded == 0


def test_what_waits_is_bounded_and_the_rest_is_counted() -> None:
    drops = DropCounter()
    intake = Intake(drops, budget_s=0.0, max_waiting=50, clock=Clock(0.001))
    ring = Ring()
    intake.add(ring, lambda s: None)
    for i in range(80):
        ring.put(keys.state_key(SW, f"f{i}"))
    assert intake.take() == 0
    assert len(intake.waiting) == 50 and drops.as_dict() == {"backlog": 30}


def test_telemetry_of_the_swarms_own_is_taken_sample_by_sample() -> None:
    """On an ``every`` stream the agents holding a token get each sample in order (their
    QP times are counted); a stranger's only its newest."""
    seen: list[str] = []
    intake = Intake(DropCounter(), budget_s=1.0, max_waiting=10, priority=lambda: {"a0"})
    ring = Ring()
    intake.add(ring, lambda s: seen.append(f"{s.key_expr}#{s.payload.decode()}"), every=True)
    for k in range(3):
        for a in ("a0", "f0"):
            ring.put(keys.telemetry_key(SW, a), str(k).encode())
    intake.take()
    a0, f0 = keys.telemetry_key(SW, "a0"), keys.telemetry_key(SW, "f0")
    assert seen == [f"{a0}#0", f"{a0}#1", f"{a0}#2", f"{f0}#2"]


def test_a_handler_that_raises_is_counted_and_the_others_go_on() -> None:
    drops = DropCounter()
    seen: list[str] = []

    def handler(s: Any) -> None:
        if str(s.key_expr).endswith("f1/state"):
            raise RuntimeError("boom")
        seen.append(str(s.key_expr))

    intake = Intake(drops, budget_s=1.0, max_waiting=10)
    ring = Ring()
    intake.add(ring, handler)
    for i in range(3):
        ring.put(keys.state_key(SW, f"f{i}"))
    assert intake.take() == 3
    assert len(seen) == 2 and drops.as_dict() == {"handler_failed": 1}
