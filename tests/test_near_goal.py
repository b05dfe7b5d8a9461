"""Drones near their goals get there: the cruise term pulls a drone a short way from its
target towards it from the plan's start (it does not hold it at rest), so a drone that made
room for a neighbour, or one held a little short of its goal, is back at its goal soon after
the way is clear, in the fast simulator, with no stuck episode left; one that waits near its
goal while its neighbours pass is reported until it is home."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.commitment import Commitment
from agent.plan_layout import PlanLayout
from agent.planner_config import PlannerConfig
from agent.qp import QpProblem
from protocol.scenario import Scenario
from sim.fast import simulate
from tests.test_scenario_family import goal_cluster, goal_row, on_the_faces


def _cruise(start: tuple[float, float, float], target: tuple[float, float, float]) -> np.ndarray:
    cfg = PlannerConfig()
    layout = PlanLayout(cfg)
    problem = QpProblem(cfg, layout, Commitment(cfg, layout).rows_free)
    return problem.cruise_velocity(np.array(start), np.array(target))


def test_a_short_move_brakes_from_the_start_and_a_long_one_cruises() -> None:
    """0.15 m from the target along x: the braking speed sqrt(2 * 0.8 * 0.15) = 0.490 m/s at
    the plan's start, 0.8 m/s^2 less each second, at rest from 0.61 s (samples every 0.2 s:
    0.330, 0.170, 0.010, then 0). 3 m away: the cruise, 0.6 of v_max along x, over the whole
    3 s horizon (the braking would begin 4.6 s out); along the xy diagonal 0.6 sqrt(2)."""
    v = _cruise((0.0, 0.0, 1.0), (0.15, 0.0, 1.0))
    v0 = math.sqrt(2.0 * 0.8 * 0.15)
    assert v[:3, 0] == pytest.approx([v0 - 0.16, v0 - 0.32, v0 - 0.48], abs=1e-12)
    assert v[:3, 0] == pytest.approx([0.330, 0.170, 0.010], abs=1e-3)
    assert not v[3:].any() and not v[:, 1:].any()
    far = _cruise((-1.5, 0.0, 1.0), (1.5, 0.0, 1.0))
    assert far[:, 0] == pytest.approx(np.full(15, 0.6)) and not far[:, 1:].any()
    diag = _cruise((-1.5, -1.5, 1.0), (1.5, 1.5, 1.0))
    assert np.linalg.norm(diag, axis=1) == pytest.approx(np.full(15, 0.6 * math.sqrt(2.0)))


@pytest.mark.parametrize(("scenario", "overrides", "finish_s"), [
    # a3 pressed into the y max / floor edge behind a2 at its goal; a2 makes room for a3's
    # escape and comes back (held 0.14-0.19 m short of its goal from 8.8 s to the end,
    # termination 12.62 s, when the cruise held short moves at rest)
    (on_the_faces()[1], {"tilt_deg": 20.0, "cruise_fraction": 0.7}, 12.0),
    # the same floor: a2 held 0.17 m short of its goal 8.2-12.5 s, 12.64 s
    (on_the_faces()[1], {"cruise_fraction": 0.7}, 8.0),
    # goals 0.5 m apart in a row, faces tilted 25 deg: a2 crept 0.13 m short of its goal
    # from 6.1 s to the end, 12.18 s
    (goal_row(0.5, 8), {"tilt_deg": 25.0, "cruise_fraction": 0.8}, 8.0),
], ids=["floor-tilt20-cruise0.7", "floor-cruise0.7", "row-0.5-8-tilt25-cruise0.8"])
def test_a_drone_near_its_goal_gets_there(scenario: Scenario, overrides: dict[str, float],
                                          finish_s: float) -> None:
    """Every drone arrives, before ``finish_s``, with no drone stuck near its goal."""
    rep = simulate(scenario, planner_overrides=overrides).report()
    assert rep["success"] and rep["arrived"] == scenario.n and rep["violations"] == 0
    assert rep["termination_time_s"] < finish_s
    near = [e for e in rep["stuck"] if e["goal_distance_m"] <= 0.45]
    assert near == []


def test_a_drone_waiting_near_its_goal_is_reported_until_it_is_home() -> None:
    """Twelve goals packed 0.5 m apart (the family's cluster 102): a4 waits 0.19 m from its goal by the box's top while its
    neighbours pass (from 8.0 s); the report names it there, with the drones near it and the
    face, and its episode ends when it is home, as the last drone (the run's termination),
    also between two trajectory samples. Every drone arrives, none closer than r_min."""
    scenario = goal_cluster(102)
    rep = simulate(scenario).report()
    assert rep["success"] and rep["arrived"] == scenario.n and rep["violations"] == 0
    near = [e for e in rep["stuck"] if e["goal_distance_m"] <= 0.45]
    assert [e["id"] for e in near] == ["a4"], rep["stuck"]
    ep = near[0]
    assert ep["goal_distance_m"] == pytest.approx(0.19, abs=0.02) and ep["box"] == ["z max"]
    assert ep["near"] and ep["near"][0]["distance_m"] < 0.6
    assert ep["until_s"] == pytest.approx(rep["termination_time_s"])
    assert [e for e in rep["stuck"] if e["until_s"] is None] == []
