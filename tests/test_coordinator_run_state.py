"""coordinator.run_state.RunMachine without Zenoh: a run's transitions (waiting -> flying ->
done or failed), its timers and its inputs, driven by a fake clock and plain messages."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from coordinator.process import CoordinatorConfig
from coordinator.run_state import (
    MISSION_MIN_GAP_S,
    MISSION_PERIOD_FLYING_S,
    MISSION_PERIOD_S,
    READY_STREAK,
    RunMachine,
    Step,
)
from protocol.clock import to_ns
from protocol.codec import DropCounter
from protocol.messages import Mission, Phase, Plan, Telemetry, Truth
from protocol.scenario import resolve_scenario

SC = resolve_scenario("paper-4")


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def machine(**kw: Any) -> tuple[RunMachine, Clock, list[str]]:
    clock, lines = Clock(), []
    cfg = CoordinatorConfig(scenario="paper-4", swarm="rs", **kw)
    m = RunMachine(cfg, SC, clock, lines.append, DropCounter("test"))
    m.begin(clock())
    return m, clock, lines


def everyone_alive(m: RunMachine) -> None:
    m.sim_alive = True
    for aid in m.ids:
        m.agent_alive(aid, True)


def tel(aid: str, seq: int, age: float = 0.3) -> Telemetry:
    return Telemetry(sender=aid, seq=seq, stamp_ns=1, qp_ms=0.2, step_ms=1.0, status="hold",
                     slack_max=0.0, conflicts=0, neighbours=3, oldest_plan_age_s=age,
                     missed_periods=0, invalid_dropped=0, arrived=False,
                     goal_m=np.array([0.0, 0.0, 1.0]), blocked_by="")


def truth(seq: int, t: float, positions: Any, dmin: float = 0.9) -> Truth:
    n = SC.n
    return Truth(sender="sim", seq=seq, stamp_ns=to_ns(t),
                 positions_m=np.asarray(positions, dtype=float),
                 velocities_m_s=np.zeros((n, 3)), ids=tuple(a.id for a in SC.agents),
                 min_distance_m=dmin, violations=0, failsafe=(False,) * n, sim_time_s=1.0)


def fly(m: RunMachine, clock: Clock) -> None:
    everyone_alive(m)
    step = m.step(clock())
    assert m.phase == Phase.FLYING and step.control and not step.ended


def test_waiting_publishes_status_and_missions_on_their_periods() -> None:
    m, clock, _ = machine()
    assert m.missions_due(clock()) and not m.missions_due(clock())
    assert m.step(clock()) == Step(status=True)
    clock.t += 0.3
    assert m.step(clock()) == Step() and not m.missions_due(clock())
    clock.t += 0.3
    assert m.step(clock()) == Step(status=True)
    clock.t += MISSION_PERIOD_S
    assert m.missions_due(clock())
    assert m.phase == Phase.WAITING


def test_the_flight_starts_once_everyone_is_alive_and_ready() -> None:
    m, clock, lines = machine(ready_timeout_s=20.0)
    everyone_alive(m)
    assert m.missions_due(clock())  # the first round (and the agents that joined)
    m.step(clock())
    assert m.phase == Phase.WAITING  # alive, but no telemetry yet
    for seq in range(READY_STREAK):
        clock.t += 0.2
        for aid in m.ids:
            m.take_telemetry(tel(aid, seq))
    step = m.step(clock())
    assert m.phase == Phase.FLYING and step.control
    assert m.rec.started_at == clock() and m.not_ready == []
    assert m.ready_wait_s == pytest.approx(0.2 * READY_STREAK)
    assert lines[-2].startswith("run started: 4 agents alive, all planning")
    assert lines[-1].startswith("  t=  0.0 s  alive 4/4")
    # no mission burst at the start: the next round comes a flying period later
    assert not m.missions_due(clock() + MISSION_PERIOD_FLYING_S - 0.1)
    assert m.missions_due(clock() + MISSION_PERIOD_FLYING_S)


def test_after_the_ready_timeout_the_flight_starts_naming_who_was_not_ready() -> None:
    m, clock, lines = machine(ready_timeout_s=1.0)
    everyone_alive(m)
    for seq in range(8):
        for aid in m.ids:
            m.take_telemetry(tel(aid, seq, age=2.0 if aid == "a2" else 0.3))
        m.step(clock())
        clock.t += 0.2
    assert m.phase == Phase.FLYING and m.not_ready == ["a2"]
    assert any("not ready after 1 s" in line and line.endswith(": a2") for line in lines)


def test_the_wait_for_the_swarm_runs_out() -> None:
    m, clock, _ = machine(wait_timeout_s=5.0)
    m.sim_alive = True
    m.agent_alive("a0", True)
    clock.t += 5.1
    assert m.step(clock()) == Step(ended=True)
    assert m.phase == Phase.FAILED
    assert m.rec.message == "gave up after 5 s: sim up, 1/4 agents alive"


def test_the_run_is_done_when_everyone_arrived() -> None:
    m, clock, _ = machine(ready_timeout_s=0.0)
    fly(m, clock)
    clock.t += 1.0
    m.take_truth(truth(1, clock(), SC.starts()))
    assert not m.step(clock()).ended  # start (repeated) and status, no end yet
    clock.t += 2.0
    m.take_truth(truth(2, clock(), SC.goals(), dmin=0.7))
    m.take_truth(truth(2, clock(), SC.starts()))  # a repeat of the same truth is ignored
    assert m.step(clock()).ended and m.phase == Phase.DONE
    assert m.rec.termination_time_s == pytest.approx(3.0)
    report = m.report()
    assert report["success"] and report["arrived"] == 4 and m.phase == Phase.DONE
    assert report["min_distance_m"] == pytest.approx(0.7)


def test_the_duration_runs_out() -> None:
    m, clock, _ = machine(ready_timeout_s=0.0, duration_s=3.0)
    fly(m, clock)
    clock.t += 3.1
    assert m.step(clock()).ended and m.phase == Phase.FAILED
    assert m.rec.message == "duration of 3 s ran out"
    assert not m.report()["success"]


def test_an_interrupted_run_fails_and_an_ended_one_stays() -> None:
    m, clock, _ = machine(ready_timeout_s=0.0)
    fly(m, clock)
    m.interrupt()
    assert m.phase == Phase.FAILED and m.rec.message == "interrupted"
    m2, _, _ = machine(wait_timeout_s=0.0)
    m2.interrupt()
    assert m2.phase == Phase.FAILED


def test_a_steered_goal_replaces_the_scenarios_and_wants_the_missions_out() -> None:
    m, clock, lines = machine()
    assert m.missions_due(clock())
    goal = np.array([0.0, -1.5, 1.5])
    msg = Mission(sender="dashboard", seq=1, stamp_ns=1, goal_m=goal, start_m=np.zeros(3),
                  r_min_m=SC.r_min, bounds_min_m=np.asarray(SC.bounds_min),
                  bounds_max_m=np.asarray(SC.bounds_max))
    m.adopt_goal("a0", msg)
    assert lines[-1] == "goal of a0 set to [0.0, -1.5, 1.5] by dashboard"
    assert m.missions()[0].goal_m.tolist() == goal.tolist()
    assert m.goal_changes == [("a0", [0.0, -1.5, 1.5], "dashboard")]
    assert not m.missions_due(clock() + MISSION_MIN_GAP_S / 2)  # at most every min gap
    assert m.missions_due(clock() + MISSION_MIN_GAP_S)
    m.adopt_goal("zz", msg)
    assert m.drops.as_dict().get("unknown") == 1


def test_a_lost_agent_is_revived_by_a_plan_made_after_the_loss() -> None:
    m, clock, lines = machine()
    m.agent_alive("a1", True)
    m.agent_alive("a1", False)
    assert m.is_lost("a1") and not m.rec.agents["a1"].alive

    def plan(t0: float) -> Plan:
        ctrl = np.linspace([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], 6)
        return Plan(sender="a1", seq=1, stamp_ns=1, ctrl_pts_m=ctrl, t0_ns=to_ns(t0),
                    horizon_s=3.0, degree=3, r_safe_m=0.3, v_max_mps=1.0, status="ok")

    m.revive(plan(clock() - 0.1))  # made before the loss: nothing
    assert m.is_lost("a1")
    m.revive(plan(clock() + 0.1))
    assert not m.is_lost("a1") and m.rec.agents["a1"].alive and m.rec.agents["a1"].revived == 1
    assert lines[-1].startswith("a1: liveliness lost but its plans still come")


def test_a_drone_without_progress_is_reported_live_and_in_the_report() -> None:
    """Three drones arrive by 1 s; the fourth hovers 0.16 m beyond its goal (no drone near,
    0.44 m from the box's x max face) and reports blocked by a neighbour it holds as a
    fixed obstacle, while that neighbour is live and flying: 3 s after its last progress the coordinator says so in a line and
    in its status; the duration runs out, the run fails naming it and its claim."""
    m, clock, lines = machine(ready_timeout_s=0.0, duration_s=8.0)
    fly(m, clock)
    t0 = clock()
    goals = SC.goals()
    held = goals.copy()
    held[3] += [0.16, 0.0, 0.0]
    m.take_telemetry(Telemetry(
        sender="a3", seq=5, stamp_ns=1, qp_ms=0.2, step_ms=1.0, status="ok", slack_max=0.0,
        conflicts=1, neighbours=3, oldest_plan_age_s=0.2, missed_periods=0,
        invalid_dropped=0, arrived=False, goal_m=goals[3], blocked_by="a1"))
    for k in range(1, 90):  # 10 Hz truths for 8.9 s
        clock.t = t0 + 0.1 * k
        m.take_truth(truth(k, clock(), held if k >= 10 else SC.starts()))
        if m.step(clock()).ended:
            break
    assert m.phase == Phase.FAILED
    stuck_lines = [s for s in lines if "stuck since" in s]
    assert stuck_lines == [f"a3 stuck since 1.0 s at {held[3].round(3).tolist()}, 0.16 m "
                           "from its goal; box x max; reports blocked by a1; status ok, "
                           "1 conflicts"]
    report = m.report()
    (ep,) = report["stuck"]
    assert (ep["id"], ep["since_s"], ep["detected_s"], ep["until_s"]) == ("a3", 1.0, 4.0, None)
    assert ep["goal_distance_m"] == 0.16 and ep["blocked_by"] == "a1"
    assert not report["success"] and report["blocked"] == []
    assert m.rec.message.startswith("duration of 8 s ran out; a3 not arrived (reports blocked "
                                    "by a1: flying, ")
    assert m.rec.message.endswith("; stuck: a3 since 1.0 s (0.16 m from its goal)")
    m.rec.message = ""  # while it flew, the status named it
    assert m.status_message() == "stuck: a3 since 1.0 s (0.16 m from its goal)"


def _claim(aid: str, seq: int, blocker: str) -> Telemetry:
    return Telemetry(sender=aid, seq=seq, stamp_ns=1, qp_ms=0.2, step_ms=1.0, status="ok",
                     slack_max=0.0, conflicts=1, neighbours=3, oldest_plan_age_s=0.2,
                     missed_periods=0, invalid_dropped=0, arrived=False,
                     goal_m=SC.goals()[int(aid[1:])], blocked_by=blocker)


def test_a_drone_held_behind_a_killed_one_is_blocked_by_where_the_swarm_holds_it() -> None:
    """a0 flies 0.3 m from its start (a2's goal), its agent dies at 1 s, and its drone
    drifts on to 1 m from there; a2 hovers 0.16 m from its goal behind a0 as the swarm
    holds it (where the truth had it at the loss). a2 is reported stuck at 4.1 s with the
    held a0 named (not near it by the truth); once it reports a0 as its blocker, the run
    is done and a success, the message naming a0 with both distances."""
    m, clock, lines = machine(ready_timeout_s=0.0, duration_s=20.0, lost_grace_s=0.0,
                              quiet=True)
    fly(m, clock)
    t0, starts, goals = clock(), np.array(SC.starts()), np.array(SC.goals())
    way = (goals[0] - starts[0]) / np.linalg.norm(goals[0] - starts[0])
    p = starts.copy()
    m.take_telemetry(_claim("a2", 3, ""))
    for k in range(1, 80):
        clock.t = t0 + 0.1 * k
        if k == 5:
            p[0] = starts[0] + 0.3 * way
        if k == 10:
            m.agent_alive("a0", False)
        if k == 11:
            p[0] = starts[0] + 1.0 * way
            p[1], p[3] = goals[1], goals[3]
            p[2] = goals[2] + [-0.16, 0.0, 0.0]
        if k == 50:
            m.take_telemetry(_claim("a2", 4, "a0"))
        m.take_truth(truth(k, clock(), p))
        if m.step(clock()).ended:
            break
    assert (m.phase, k) == (Phase.DONE, 50)
    assert m.rec.agents["a0"].held_m.round(3).tolist() == (starts[0] + 0.3 * way).round(
        3).tolist()
    (line,) = [s for s in lines if "stuck since" in s]
    assert line == ("a2 stuck since 1.1 s at [-1.36, -1.2, 1.0], 0.16 m from its goal; held "
                    "a0 0.43 m (lost); box x min; status ok, 1 conflicts")
    rep = m.report()
    a2 = rep["per_agent"][2]
    assert rep["success"] and rep["blocked_by"] == {"a2": "a0"} and rep["lost"] == ["a0"]
    assert (a2["blocker_state"], a2["blocker_goal_distance_m"],
            a2["blocker_held_goal_distance_m"]) == ("lost", 1.0, 0.3)
    assert rep["message"] == ("all live, unblocked agents arrived; a2 blocked by a0 (lost, "
                              "1.00 m from its goal, held 0.30 m from it)")
    assert rep["stuck"][0]["held"] == [{"id": "a0", "distance_m": 0.428, "state": "lost"}]


def test_a_drone_whose_goal_is_a_grounded_drones_start_is_blocked_by_it() -> None:
    """a2's agent dies before the flight and its drone sits on the floor 1 m below its
    start (arming refused), which is a0's goal: the swarm holds a2 at that start. a0 stops
    0.3 m short and reports a2: a2 is grounded by the truth, a0 blocked by it, the run a
    success. The same claim against a live a2 hovering 0.5 m below its start (flying)
    settles nothing: the run fails naming the claim."""
    for dies, z, phase in ((True, 0.0, Phase.DONE), (False, 0.5, Phase.FAILED)):
        m, clock, _ = machine(ready_timeout_s=0.0, duration_s=6.0, lost_grace_s=0.0,
                              quiet=True, start_with=("a0", "a1", "a3"))
        everyone_alive(m)
        if dies:
            m.agent_alive("a2", False)
        m.step(clock())
        assert m.phase == Phase.FLYING
        t0, starts, goals = clock(), np.array(SC.starts()), np.array(SC.goals())
        p = starts.copy()
        p[2, 2] = z
        m.take_truth(truth(1, t0, p))
        p[0] = goals[0] - [0.3, 0.0, 0.0]
        p[1], p[3] = goals[1], goals[3]
        m.take_telemetry(_claim("a0", 3, "a2"))
        for k in range(2, 70):
            clock.t = t0 + 0.1 * k
            m.take_truth(truth(k, clock(), p))
            if m.step(clock()).ended:
                break
        assert m.phase == phase
        rep = m.report()
        a0 = rep["per_agent"][0]
        assert a0["reported_blocked_by"] == "a2" and rep["per_agent"][2]["grounded"] is dies
        if dies:
            assert rep["success"] and (a0["blocked_by"], a0["blocker_state"]) == (
                "a2", "grounded")
            assert rep["message"] == ("all live, unblocked agents arrived; a0 blocked by a2 "
                                      "(grounded, 1.00 m from its goal, held 0.00 m from it)")
        else:
            assert not rep["success"] and a0["blocked_by"] == ""
            assert rep["message"].startswith("duration of 6 s ran out; a0 not arrived "
                                             "(reports blocked by a2: flying, 0.50 m from "
                                             "its goal)")


def test_the_roll_call_the_verdict_was_made_on_stays_in_the_report() -> None:
    """Once the run ended, a liveliness token that vanishes (a lease expiring on a lossy
    link while the coordinator stops the swarm) changes neither the live agents nor the
    verdict in the report."""
    m, clock, _ = machine(ready_timeout_s=0.0, duration_s=8.0)
    fly(m, clock)
    goals = SC.goals()
    for k in range(1, 30):
        clock.t += 0.1
        m.take_truth(truth(k, clock(), goals))
        if m.step(clock()).ended:
            break
    assert m.phase == Phase.DONE
    m.agent_alive("a2", False)
    report = m.report()
    assert report["lost"] == [] and report["success"] and m.rec.agents["a2"].alive
    assert not m.is_lost("a2")
