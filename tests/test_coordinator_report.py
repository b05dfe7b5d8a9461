"""The coordinator's end-of-run rule (pure: no zenoh)."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.report import AgentStats, RunRecord, blocker_of, build_report, done
from coordinator.summary import failsafe_times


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
    rec.positions = np.zeros((3, 3))  # the lost drone hovers on a2's goal (ground truth)
    assert lost.lost and blocker_of(rec, "a2") == "a1"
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


def test_missed_periods_count_the_flight_only_and_survive_lost_telemetry() -> None:
    """The agent counts its own missed periods from its start; the report counts those of
    the flight (from the first telemetry seen in it), over the periods the telemetry
    sequence numbers span, so telemetry lost on the way does not shrink the denominator."""
    from types import SimpleNamespace

    rec = _record(1)
    st = rec.agents["a0"]

    def tel(seq: int, missed: int) -> SimpleNamespace:
        return SimpleNamespace(seq=seq, missed_periods=missed, qp_ms=0.1, slack_max=0.0,
                               oldest_plan_age_s=0.2, invalid_dropped=0, status="ok",
                               blocked_by="", arrived=False, deadlocks=0, conflicts=0)

    st.add(tel(40, 7))  # 7 missed while starting up, before the flight
    for seq in range(41, 140, 3):  # two thirds of the telemetry lost
        st.add(tel(seq, 7 + (seq >= 100)))
    st.add(tel(139, 9))
    st.add(tel(120, 99))  # an old one, late: ignored
    assert st.periods == 100 and st.missed_periods == 2 and st.telemetry_seen == 35
    rep = build_report(rec)
    assert rep["periods"] == 102 and rep["missed_periods"] == 2
    assert rep["missed_periods_pct"] == 100.0 * 2 / 102


def test_failsafe_brakes_count_a_live_agents_entries_only() -> None:
    """Each time the sim's failsafe starts braking a live agent's drone (its commands
    stopped) counts once; a lost agent's held drone does not count."""
    rec = _record(2)
    live, dead = rec.agents["a0"], rec.agents["a1"]
    for i, fs in enumerate((True, False, True, True, True, False, False, True, False)):
        live.note_failsafe(fs, 1.5 * i)  # (the first: not commanded yet when it started)
    dead.alive = False
    for i, fs in enumerate((False, True, True)):
        dead.note_failsafe(fs, 1.5 * i)
    rep = build_report(rec)
    assert live.failsafe_brakes == 2 and dead.failsafe_brakes == 0
    assert rep["failsafe_brakes"] == 2
    assert [p["failsafe_brakes"] for p in rep["per_agent"]] == [2, 0]
    # when each began, in seconds of flight, for finding where the commands stalled
    assert [p["failsafe_at_s"] for p in rep["per_agent"]] == [[3.0, 10.5], []]
    assert failsafe_times(rep) == "; a0 at 3.0 s, a0 at 10.5 s"
    assert failsafe_times(rep, most=1) == "; a0 at 3.0 s, ..."
    assert failsafe_times(build_report(_record(2))) == ""


# Keys of `swarm simulate --json` a distributed run cannot give: the fast simulator's own
# clock and wall time (a live run has elapsed_s), its network's message counts (no process
# sees every link), and the whole planning step's time (live telemetry carries the QP time).
SIM_ONLY_KEYS = {"sim_time_s", "wall_time_s", "messages_sent", "messages_lost",
                 "step_ms_mean", "step_ms_p99"}


def test_the_run_report_has_the_fast_simulators_keys() -> None:
    """The coordinator's report carries every key of `swarm simulate --json` but those a
    distributed run cannot know; its deadlock count comes from the agents' telemetry."""
    from protocol.messages import Telemetry
    from protocol.scenario import resolve_scenario
    from sim.fast import simulate

    sim_keys = set(simulate(resolve_scenario("paper-4")).report())
    rec = _record(2)
    for seq, count in ((4, 2), (5, 2), (9, 5)):  # the first telemetry of the flight had 2
        rec.agents["a0"].add(Telemetry(
            sender="a0", seq=seq, stamp_ns=1, qp_ms=0.5, step_ms=1.0, status="ok",
            slack_max=0.0, conflicts=0, neighbours=1, oldest_plan_age_s=0.1,
            missed_periods=0, invalid_dropped=0, arrived=False, goal_m=(1.0, 0.0, 1.0),
            blocked_by="", deadlocks=count))
    report = build_report(rec)
    assert sim_keys - SIM_ONLY_KEYS <= set(report), sorted(sim_keys - set(report))
    assert report["deadlocks_resolved"] == 3
    assert [a["deadlocks"] for a in report["per_agent"]] == [3, 0]


def _blocked_run() -> RunRecord:
    """a0 and a1 arrived; a2 (goal at the origin) reports a1 blocking it; a1 sits 0.2 m
    from a2's goal (ground truth)."""
    rec = _record()
    rec.goals[:2] = [[2.0, 0.0, 1.0], [0.2, 0.0, 0.0]]
    rec.positions = rec.goals.copy()
    rec.agents["a0"].arrival_time_s, rec.agents["a1"].arrival_time_s = 5.0, 6.0
    rec.agents["a2"].blocked_by = "a1"
    rec.truth_count, rec.termination_time_s = 40, 6.0
    return rec


def test_a_blocker_live_by_the_coordinators_view_fails_the_run() -> None:
    """a2 holds a1 as a fixed obstacle, but a1 is live and flying by the coordinator's
    view: the agent's belief settles nothing, the run goes on and does not succeed."""
    rec = _blocked_run()
    assert not done(rec, 30.0, 0.0)
    rep = build_report(rec)
    a2 = rep["per_agent"][2]
    assert rep["success"] is False and rep["blocked"] == [] and rep["blocked_by"] == {}
    assert (a2["blocked"], a2["blocked_by"], a2["reported_blocked_by"]) == (False, "", "a1")
    assert a2["blocker_goal_distance_m"] == 0.2
    from coordinator.report import blocked_note
    assert blocked_note(rec) == ("; a2 not arrived (reports blocked by a1: flying, 0.20 m "
                                 "from its goal)")


def test_a_blocker_lost_by_the_coordinators_view_settles_the_agent_and_is_named() -> None:
    """a1's liveliness vanished while it hovers 0.2 m from a2's goal: a2 is blocked by it,
    the run is done and a success, and the report names a1. The same lost drone 1.5 m
    from the goal (by the truth) blocks nothing, whatever a2 believes."""
    rec = _blocked_run()
    rec.agents["a1"].alive, rec.agents["a1"].lost_at_s = False, 7.0
    assert done(rec, 30.0, 0.0)
    rep = build_report(rec)
    a2 = rep["per_agent"][2]
    assert rep["success"] is True and rep["blocked"] == ["a2"]
    assert rep["blocked_by"] == {"a2": "a1"} and rep["lost"] == ["a1"]
    assert (a2["blocked"], a2["blocked_by"], a2["blocker_state"]) == (True, "a1", "lost")
    rec.positions[1] = [1.5, 0.0, 0.0]
    assert not done(rec, 30.0, 0.0) and build_report(rec)["success"] is False
    # where the swarm holds it since the loss (the truth then): 0.3 m from a2's goal
    rec.agents["a1"].held_m = np.array([0.3, 0.0, 0.0])
    assert done(rec, 30.0, 0.0)
    a2 = build_report(rec)["per_agent"][2]
    assert (a2["blocker_goal_distance_m"], a2["blocker_held_goal_distance_m"]) == (1.5, 0.3)
    from coordinator.report import blocked_note
    assert blocked_note(rec) == ("; a2 blocked by a1 (lost, 1.50 m from its goal, held 0.30 m "
                                 "from it)")


def test_a_grounded_or_landed_blocker_by_the_truth_settles_the_agent() -> None:
    """a1's agent is live, but the truth has its drone on the floor at rest 0.2 m from a2's
    goal, where it has been since the flight began (grounded) or after it flew 1.2 m
    (landed): either blocks a2. Drifting at 0.2 m/s, or 0.15 m above the floor, it is
    flying and blocks nothing; landed on a goal of its own on the floor, its live agent may
    still move it to make room, and it blocks nothing until it is lost. The run itself is
    done only once a1, live, arrived or is lost."""
    rec = _blocked_run()
    start = np.array([0.2, 0.0, 1.0])
    a1 = rec.agents["a1"]
    a1.seen = a1.alive = True
    a1.arrival_time_s, rec.goals[1] = None, [1.0, 1.0, 1.0]  # it has a goal elsewhere
    a1.note_truth(np.array([0.2, 0.0, 0.0]), 0.0, 0.0, start)
    assert (a1.grounded, a1.flown, a1.held_m) == (True, False, None)
    assert blocker_of(rec, "a2") == "a1" and not done(rec, 30.0, 0.0)  # a1 has not arrived
    a2 = build_report(rec)["per_agent"][2]
    assert (a2["blocked_by"], a2["blocker_state"]) == ("a1", "grounded")
    a1.note_truth(np.array([0.2, 0.0, 0.0]), 0.2, 0.0, start)
    assert not a1.grounded and blocker_of(rec, "a2") == ""
    a1.note_truth(np.array([0.2, 0.0, 0.15]), 0.0, 0.0, start)
    assert not a1.grounded and blocker_of(rec, "a2") == ""
    a1.note_truth(np.array([1.4, 0.0, 1.0]), 1.0, 0.0, start)
    a1.note_truth(np.array([0.2, 0.0, 0.05]), 0.05, 0.0, start)
    assert (a1.grounded, a1.flown) == (True, True) and blocker_of(rec, "a2") == "a1"
    assert build_report(rec)["per_agent"][2]["blocker_state"] == "landed"
    a1.arrival_time_s = 6.0  # landed at its own goal, its agent live
    assert blocker_of(rec, "a2") == "" and not done(rec, 30.0, 0.0)
    a1.alive = False
    assert blocker_of(rec, "a2") == "a1" and done(rec, 30.0, 0.0)


def test_a_lost_drone_is_held_where_the_truth_had_it_at_the_loss_or_at_its_start() -> None:
    """A drone lost after it flew is held where the first truth after the loss put it;
    one that never flew (its agent died on the ground) at its start, 1 m above the floor
    where the truth has it; a revived one is held nowhere."""
    flew, never = AgentStats("a0"), AgentStats("a1")
    start = np.array([1.2, 1.2, 1.0])
    for st in (flew, never):
        st.seen = st.alive = True
        st.note_truth(np.array([1.2, 1.2, 0.0]), 0.0, 0.0, start)
    flew.note_truth(np.array([1.2, 1.2, 0.8]), 0.5, 0.0, start)
    for st in (flew, never):
        st.alive = False
        st.note_truth(st.first_m + [0.0, 0.0, 0.9 if st is flew else 0.0], 0.3, 0.0, start)
    assert flew.held_m.tolist() == [1.2, 1.2, 0.9] and never.held_m.tolist() == start.tolist()
    flew.note_truth(np.array([0.0, 0.0, 1.0]), 0.0, 0.0, start)  # drifts on: held stays
    assert flew.held_m.tolist() == [1.2, 1.2, 0.9]
    flew.alive = True
    flew.note_truth(np.array([0.0, 0.0, 1.0]), 0.0, 0.0, start)
    assert flew.held_m is None


def test_the_report_and_the_summary_carry_the_flights_efficiency() -> None:
    """From the coordinator's 10 Hz ground truth: a0 flies 1 m straight, a1 1 m with one
    sample 0.5 m up at the midpoint (path 0.8 + 2 hypot(0.1, 0.5) = 1.82 m): worst a1 at
    1.82, total (1 + 1.82) / 2, excursion 0.5 m; the summary table prints them."""
    from coordinator.summary import summary_table

    rec = _record(2)
    rec.starts = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 1.0]])
    rec.goals = rec.starts + [1.0, 0.0, 0.0]
    xs = np.linspace(0.0, 1.0, 11)
    for k, x in enumerate(xs):
        up = 0.5 if k == 5 else 0.0
        rec.trajectory.append([[x, 0.0, 1.0], [x, 2.0, 1.0 + up]])
    rep = build_report(rec)
    a1 = 0.8 + 2 * np.hypot(0.1, 0.5)
    assert rep["path_ratio_worst"] == "a1" and rep["path_ratio_max"] == pytest.approx(a1, abs=1e-4)
    assert rep["path_ratio"] == pytest.approx((1.0 + a1) / 2, abs=1e-4)
    assert rep["altitude_excursion_m"] == 0.5
    assert rep["per_agent"][0]["path_ratio"] == 1.0
    assert rep["per_agent"][1]["altitude_excursion_m"] == 0.5
    table = summary_table(rep)
    assert "path / straight line (total, worst)" in table and "altitude excursion max [m]" in table
