"""The coordinator's end-of-run rule (pure: no zenoh)."""

from __future__ import annotations

import numpy as np

from coordinator.report import AgentStats, RunRecord, build_report, done


def _record(n: int = 3) -> RunRecord:
    ids = [f"a{k}" for k in range(n)]
    return RunRecord(scenario="t", ids=ids, goals=np.zeros((n, 3)), r_min=0.3,
                     agents={a: AgentStats(a, seen=True, alive=True) for a in ids},
                     duration_s=30.0)


def test_run_is_done_when_everyone_arrived() -> None:
    rec = _record()
    for k, st in enumerate(rec.agents.values()):
        st.arrival_time_s = 5.0 + k
    assert done(rec, 9.0, 5.0)
    rec.agents["a2"].arrival_time_s = None
    assert not done(rec, 9.0, 5.0)


def test_a_freshly_lost_agent_is_waited_for_until_the_grace_ends() -> None:
    """A lease that expired in a TCP stall comes back on reconnect: the run must not end
    (and count it lost, and its neighbours blocked) while that can still happen."""
    rec = _record()
    rec.agents["a0"].arrival_time_s = 6.0
    lost = rec.agents["a1"]
    lost.alive, lost.lost_at_s = False, 8.0
    blocked = rec.agents["a2"]
    blocked.blocked_by = "a1"
    assert lost.lost and blocked.blocked
    assert not done(rec, 8.5, 5.0)
    assert not done(rec, 12.9, 5.0)
    assert done(rec, 13.0, 5.0)
    assert done(rec, 8.5, 0.0)  # no grace: the old rule
    # it came back: the run goes on until it arrives
    lost.alive, lost.lost_at_s = True, None
    blocked.blocked_by = ""
    assert not done(rec, 20.0, 5.0)
    lost.arrival_time_s, blocked.arrival_time_s = 21.0, 22.0
    assert done(rec, 22.0, 5.0)
    assert build_report(rec)["lost"] == []


def test_a_lost_vehicle_is_settled_at_once() -> None:
    """An agent that says its vehicle is lost will not come back: no grace."""
    rec = _record(2)
    rec.agents["a0"].arrival_time_s = 6.0
    rec.agents["a1"].vehicle_lost = True
    rec.agents["a1"].lost_at_s = 7.9  # (its liveliness may vanish too)
    rec.agents["a1"].alive = False
    assert done(rec, 8.0, 5.0)
    assert build_report(rec)["lost"] == ["a1"]
