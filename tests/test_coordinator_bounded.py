"""What the coordinator keeps per message stays bounded: an agent (holding its own
credentials) that sends telemetry at any rate, or a steering sender that sets goal after
goal, grows its memory by a bounded amount, and the report's figures stay right."""

from __future__ import annotations

import gc
import math
import time
import tracemalloc
from typing import Any

import numpy as np
import pytest

from coordinator.process import Coordinator, CoordinatorConfig
from coordinator.report import MAX_EVENTS, AgentStats, RunRecord, Samples, build_report
from coordinator.run_state import RunMachine
from coordinator.swarm import free_port
from protocol import keys
from protocol.codec import DropCounter, encode
from protocol.messages import Mission, Phase, Telemetry
from protocol.scenario import resolve_scenario
from protocol.sequence import seq_origin
from protocol.session import ZenohConfig, open_session

SC = resolve_scenario("paper-4")
P99_REL = math.sqrt(Samples.RATIO) - 1  # the percentile's error bound (Samples)


def tel(seq: int, qp_ms: float, aid: str = "a0", stamp_ns: int = 1) -> Telemetry:
    return Telemetry(sender=aid, seq=seq, stamp_ns=stamp_ns, qp_ms=qp_ms, step_ms=1.0,
                     status="ok", slack_max=0.0, conflicts=0, neighbours=3,
                     oldest_plan_age_s=0.1, missed_periods=0, invalid_dropped=0,
                     arrived=False, goal_m=np.array([0.0, 0.0, 1.0]), blocked_by="")


def qp_values(n: int, seed: int = 7) -> np.ndarray:
    """Solve times [ms] like an agent's: mostly 0.1-1 ms, a tail of slow ones, some 0."""
    rng = np.random.default_rng(seed)
    xs = rng.lognormal(-1.5, 0.6, n)
    xs[rng.random(n) < 0.01] *= 40.0
    xs[: n // 50] = 0.0
    return xs


@pytest.mark.parametrize("n", [1, 2, 7, 300, 5000])
def test_samples_give_the_mean_and_the_p99_within_its_bound(n: int) -> None:
    xs = qp_values(n, seed=n)
    s = Samples()
    for x in xs:
        s.add(float(x))
    assert s.count == n
    assert s.mean() == pytest.approx(math.fsum(xs) / n, rel=1e-12)
    want = float(np.percentile(xs, 99))
    assert s.percentile(99) == pytest.approx(want, rel=P99_REL, abs=Samples.LOW)
    same = Samples()
    for _ in range(n):
        same.add(0.2)
    assert same.mean() == pytest.approx(0.2, rel=1e-15) and same.percentile(99) == 0.2
    assert Samples().mean() is None and Samples().percentile(99) is None


def test_merged_samples_are_those_of_all_agents() -> None:
    parts = [qp_values(n, seed=n) for n in (400, 1, 2500)]
    merged = Samples()
    for xs in parts:
        one = Samples()
        for x in xs:
            one.add(float(x))
        merged.merge(one)
    every = np.concatenate(parts)
    assert merged.count == len(every) and merged.mean() == pytest.approx(
        math.fsum(every) / len(every), rel=1e-12)
    assert merged.percentile(99) == pytest.approx(float(np.percentile(every, 99)),
                                                  rel=P99_REL)


def _held_bytes(fill: Any) -> int:
    """Python memory [bytes] still held after ``fill()`` ran (tracemalloc)."""
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        fill()
        gc.collect()
        return tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


def test_an_agents_telemetry_stream_grows_its_stats_by_a_bounded_amount() -> None:
    """50,000 telemetry messages (nearly 3 hours of one agent at 5 Hz) with increasing seqs:
    the agent's stats hold under 100 KB (one float each would be 1.6 MB), and the report
    has every one in its mean and p99."""
    n = 50_000
    xs = qp_values(n)
    st = AgentStats("a0", seen=True, alive=True)
    msg = tel(1, 0.0)

    def fill() -> None:
        for k in range(n):  # one message, re-stamped: only what the stats keep is measured
            object.__setattr__(msg, "seq", k + 1)
            object.__setattr__(msg, "qp_ms", float(xs[k]))
            st.add(msg)

    held = _held_bytes(fill)
    print(f"{n} telemetry messages: the stats hold {held / 1e3:.1f} KB")
    assert held < 100_000, held
    rec = RunRecord(scenario="t", ids=["a0"], goals=np.zeros((1, 3)), r_min=0.3,
                    agents={"a0": st}, duration_s=30.0)
    rep = build_report(rec)
    assert st.telemetry_seen == n and rep["qp_ms_mean"] == pytest.approx(
        math.fsum(xs) / n, rel=1e-12)
    assert rep["qp_ms_p99"] == pytest.approx(float(np.percentile(xs, 99)), rel=P99_REL)
    assert rep["per_agent"][0]["qp_ms_p99"] == rep["qp_ms_p99"]


def test_telemetry_over_zenoh_at_a_high_rate_keeps_the_coordinators_memory_bounded() -> None:
    """A real zenoh session publishes 20,000 telemetry messages of a0 (increasing seqs, as
    fast as it can) to a flying coordinator's session on loopback: every one is counted,
    and what the coordinator still holds after taking them is under 150 KB (one float
    each would be about 650 KB)."""
    port = free_port()
    listen = ZenohConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    connect = ZenohConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    n, sw = 20_000, "bounded"
    xs = qp_values(n)
    with open_session(listen) as s_coord, open_session(connect) as s_agent:
        coord = Coordinator(CoordinatorConfig(scenario="paper-4", swarm=sw, ready_timeout_s=0),
                            SC, s_coord,
                            out=lambda _: None)
        try:
            m = coord.machine
            m.sim_alive = True
            for aid in m.ids:
                m.agent_alive(aid, True)
            m.begin(time.time())
            m.step(time.time())
            assert m.phase == Phase.FLYING
            pub = s_agent.declare_publisher(keys.telemetry_key(sw, "a0"))
            seq0 = seq_origin(time.time())
            st = m.rec.agents["a0"]

            def fill() -> None:
                deadline = time.monotonic() + 120.0
                for k in range(n):
                    pub.put(encode(tel(seq0 + k, float(xs[k]), stamp_ns=time.time_ns())))
                    if k % 500 == 499:
                        coord._poll()
                while st.telemetry_seen < n and time.monotonic() < deadline:
                    coord._poll()
                    time.sleep(0.02)

            held = _held_bytes(fill)
            print(f"{n} telemetry over zenoh: {st.telemetry_seen} taken, coordinator holds "
                  f"{held / 1e3:.1f} KB more")
            assert st.telemetry_seen == n, (st.telemetry_seen, coord.drops.as_dict())
            assert held < 150_000, held
            assert st.qp_ms.mean() == pytest.approx(math.fsum(xs) / n, rel=1e-12)
        finally:
            coord.close()


def test_goal_after_goal_is_listed_up_to_a_bound_and_counted() -> None:
    """A steering sender that sets 1,000 distinct goals: the first MAX_EVENTS are listed
    (and logged), every one is counted, and the machine logs one line for the rest."""
    lines: list[str] = []
    cfg = CoordinatorConfig(scenario="paper-4", swarm="rs")
    m = RunMachine(cfg, SC, time.time, lines.append, DropCounter("test"))
    a0 = SC.agents[0]
    for k in range(1000):
        goal = np.array([0.0, -1.0 + k * 1e-3, 1.5])
        m.adopt_goal("a0", Mission(sender="dashboard", seq=k + 1, stamp_ns=1, goal_m=goal,
                                   start_m=np.asarray(a0.start), r_min_m=SC.r_min,
                                   bounds_min_m=np.asarray(SC.bounds_min),
                                   bounds_max_m=np.asarray(SC.bounds_max)))
    assert len(m.goal_changes) == MAX_EVENTS and m.goal_change_count == 1000
    assert len(lines) == MAX_EVENTS + 1, lines[-2:]
    report = m.report()
    assert len(report["goal_changes"]) == MAX_EVENTS and report["goal_changes_total"] == 1000
    assert report["goals"][0] == [0.0, round(-1.0 + 999e-3, 6), 1.5]  # the last one holds


def test_a_sim_whose_truth_seq_goes_back_again_and_again_writes_a_bounded_log() -> None:
    """Truth seqs 2, 1, 2, 1, ... (a sim restart each time it goes back): every restart is
    counted, the first MAX_EVENTS are logged, then one line for the rest."""
    from protocol.messages import Truth

    lines: list[str] = []
    m = RunMachine(CoordinatorConfig(scenario="paper-4", swarm="rs"), SC, time.time,
                   lines.append, DropCounter("test"))
    p = np.asarray(SC.starts(), dtype=float)
    for k in range(1000):
        m.take_truth(Truth(sender="sim", seq=2 - k % 2, stamp_ns=time.time_ns(),
                           positions_m=p, velocities_m_s=np.zeros_like(p), ids=tuple(m.ids),
                           min_distance_m=0.8, violations=0, failsafe=(False,) * len(p),
                           sim_time_s=1.0))
    assert m.sim_restarts == 500 and m.report()["sim_restarts"] == 500
    assert len(lines) == MAX_EVENTS + 1 and "counted, not listed" in lines[-1]
