"""protocol.progress.StuckWatch: drones without progress toward their goals, and how the
coordinator's status and the dashboard's alerts show them."""

from __future__ import annotations

import numpy as np
import pytest

from dashboard.views import alerts
from protocol.progress import StuckWatch, parse_stuck_status, stuck_status, stuck_text

IDS = ["a0", "a1", "a2"]
GOALS = np.array([[0.0, 0.0, 0.3], [0.4, 0.0, 0.3], [3.0, 0.0, 1.0]])


def _positions(t: float) -> np.ndarray:
    """a0 flies 1 m along x to 0.16 m short of its goal by 2 s, hovers there until 7 s,
    then goes on to its goal; a1 sits on its goal (0.4 m beyond a0's), a2 is far away,
    closing in at 0.2 m/s."""
    x0 = -1.0 + (0.84 * min(t, 2.0) / 2.0) + (0.16 * min(max(t - 7.0, 0.0), 1.0))
    return np.array([[x0, 0.0, 0.3], [0.4, 0.0, 0.3], [3.0 + 5.0 - 0.2 * t, 0.0, 1.0]])


def test_a_drone_hovering_close_to_its_goal_is_stuck_since_its_last_progress() -> None:
    watch = StuckWatch(IDS, tolerance=0.1, near_m=0.9, bounds=((-2, -2, 0), (2, 2, 2)))
    began: dict[float, list[str]] = {}
    for k in range(0, 101):  # 10 s at 10 Hz
        t = 0.1 * k
        new = watch.update(t, _positions(t), GOALS, context=lambda i: {"status": "ok",
                                                                       "conflicts": 1})
        if new:
            began[round(t, 1)] = [e["id"] for e in new]
    # it comes 5 cm closer every 0.2 s until 2.0 s (0.244 m -> 0.16 m); 3 s later it is
    # stuck, until 7.4 s, when it is 0.096 m from its goal (within the tolerance)
    assert began == {5.0: ["a0"]}
    (ep,) = watch.episodes
    assert (ep["since_s"], ep["detected_s"], ep["until_s"]) == (2.0, 5.0, 7.4)
    assert ep["goal_distance_m"] == 0.16 and ep["position_m"] == [-0.16, 0.0, 0.3]
    assert ep["near"] == [{"id": "a1", "distance_m": 0.56, "at_its_goal": True}]
    assert ep["box"] == ["z min"] and ep["status"] == "ok"
    assert stuck_text(ep) == ("a0 stuck since 2.0 s at [-0.16, 0.0, 0.3], 0.16 m from its "
                              "goal; near a1 0.56 m (at its goal); box z min; status ok, "
                              "1 conflicts; moving again at 7.4 s")
    assert watch.stuck_now() == [] and watch.count == 1


def test_a_new_goal_or_an_unwatched_drone_starts_afresh() -> None:
    """Three drones hover away from their goals: a1 is stuck 3 s after the start; a0's goal
    changes at 2.1 s, so 1.4 s later (3.5 s) it is not stuck yet; a2 (unwatched, lost) is
    never reported."""
    watch = StuckWatch(IDS, tolerance=0.1, near_m=0.9)
    p = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    goals = p + 1.0
    began = {}
    for k in range(36):
        if k == 21:
            goals[0] += 1.0
        new = watch.update(0.1 * k, p, goals, watch=[True, True, False])
        began.update({e["id"]: round(0.1 * k, 1) for e in new})
    assert began == {"a1": 3.0}
    assert [e["id"] for e in watch.stuck_now()] == ["a1"]


def test_the_status_message_names_the_stuck_drones_and_the_dashboard_alerts() -> None:
    ep = {"id": "a3", "since_s": 4.2, "goal_distance_m": 0.163,
          "near": [{"id": "a5", "distance_m": 0.47, "at_its_goal": True}], "box": []}
    msg = stuck_status([ep, dict(ep, id="a7", near=[])])
    assert msg == ("stuck: a3 since 4.2 s (0.16 m from its goal, near a5) | "
                   "a7 since 4.2 s (0.16 m from its goal)")
    assert parse_stuck_status(msg) == [
        ("a3", "a3 stuck since 4.2 s (0.16 m from its goal, near a5)"),
        ("a7", "a7 stuck since 4.2 s (0.16 m from its goal)")]
    assert parse_stuck_status("all live, unblocked agents arrived") == []
    flying = {"phase": "flying", "message": msg}
    out = alerts([], None, 1.0, flying)
    assert [(a["kind"], a["agents"]) for a in out] == [("stuck", ["a3"]), ("stuck", ["a7"])]
    assert alerts([], None, 1.0, dict(flying, phase="done")) == []


def test_the_fast_simulator_reports_the_drones_a_frozen_agent_holds_up() -> None:
    """paper-4 flies without a stuck drone. With a0 frozen from 1 s to 6 s (its drone
    brakes to a hover on the plant's failsafe), a0 makes no progress from 1.7 s, the three
    others, planning around its stale plan, from 3.3-3.5 s; each is reported 3 s later and
    moves again once a0 plans again; the run still ends, every drone arrived."""
    from protocol.scenario import resolve_scenario
    from sim.fast import simulate

    assert simulate(resolve_scenario("paper-4")).report()["stuck"] == []
    rep = simulate(resolve_scenario("paper-4"), stalls={"a0": (1.0, 6.0)}).report()
    assert rep["success"] and rep["arrived"] == 4
    got = [(e["id"], e["since_s"], e["detected_s"], e["until_s"], e["status"])
           for e in rep["stuck"]]
    assert got == [("a0", 1.7, 4.7, 6.3, "ok"), ("a2", 3.3, 6.3, 6.5, "ok"),
                   ("a3", 3.4, 6.4, 6.6, "ok"), ("a1", 3.5, 6.5, 6.6, "ok")]
    a0 = rep["stuck"][0]
    assert a0["goal_distance_m"] == 2.27 and [n["id"] for n in a0["near"]] == ["a3"]


def test_swarm_simulate_prints_each_stuck_drone(capsys: pytest.CaptureFixture[str]) -> None:
    """`swarm simulate` prints a line per stuck episode after its summary table."""
    from sim.cli import main

    assert main(["paper-4", "--quiet", "--stall", "a0:1:6"]) == 0
    out = capsys.readouterr().out
    lines = [s for s in out.splitlines() if " stuck since " in s]
    assert [s.split()[0] for s in lines] == ["a0", "a2", "a3", "a1"]
    assert lines[0].startswith("a0 stuck since 1.7 s at [-0.305, -0.499, 0.964], 2.27 m from "
                               "its goal; near a3 0.68 m; status ok, 3 conflicts; moving again "
                               "at 6.3 s")
    assert "stuck (no progress 3 s)" in out and "4: a0 1.7 s 2.27 m from goal" in out
