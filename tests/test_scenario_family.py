"""Scenarios nobody here flew before, in the fast simulator: corridors, goals on the box's
faces and in its corners, goals close to other goals, and dense clusters of goals. Every
scenario the validation accepts finishes (every drone arrived, r_min kept); the ones it
refuses are refused before anything flies, with the agents, their goals and the figures
named."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agent.config import held_separation, planner_config_for
from protocol.scenario import Scenario, ScenarioError, parse_scenario
from sim.fast import simulate

BOX = ((-1.8, -1.8, 0.0), (1.8, 1.8, 2.0))


def _scenario(name: str, starts: list[Any], goals: list[Any],
              box: tuple[Any, Any] = BOX) -> Scenario:
    return parse_scenario({
        "version": 1, "name": name, "r_min": 0.3, "duration": 40.0, "goal_tolerance": 0.1,
        "bounds": {"min": list(box[0]), "max": list(box[1])},
        "agents": [{"id": f"a{i}", "start": [float(x) for x in s],
                    "goal": [float(x) for x in g]}
                   for i, (s, g) in enumerate(zip(starts, goals, strict=True))]}, name)


def corridor(n: int, width: float, height: float, gap: float) -> Scenario:
    """A 6 m corridor ``width`` x ``height`` [m]: n/2 drones at each end, on a grid ``gap``
    apart across it, swap ends."""
    ny, nz = int(width // gap), int(height // gap)
    cells = [(y, z) for y in np.linspace(-width / 2 + width / (2 * ny),
                                         width / 2 - width / (2 * ny), ny)
             for z in np.linspace(height / (2 * nz), height - height / (2 * nz), nz)]
    left = [(-2.5, *cells[c]) for c in range(n // 2)]
    right = [(2.5, *cells[c]) for c in range(n // 2)]
    return _scenario(f"corridor-{n}", left + right, right + left,
                     ((-3.0, -width / 2, 0.0), (3.0, width / 2, height)))


def on_the_faces() -> list[Scenario]:
    """Four drones cross the box to goals on its x max face; four to goals on its floor;
    four to a square 0.6 m wide in the x max / y max corner, on both faces."""
    ys = np.linspace(-1.2, 1.2, 4)
    wall = _scenario("wall", [(-1.5, y, 1.0) for y in ys], [(1.8, -y, 1.0) for y in ys])
    floor = _scenario("floor", [(x, -1.5, 1.5) for x in ys], [(-x, 1.5, 0.0) for x in ys])
    c = 1.8
    corner = _scenario("corner", [(-1.5, -1.5, 1.0), (-1.5, 0.0, 1.0), (0.0, -1.5, 1.0),
                                  (-1.5, 1.5, 1.0)],
                       [(c, c, 1.0), (c - 0.6, c, 1.0), (c, c - 0.6, 1.0), (c - 0.6, c - 0.6, 1.0)])
    return [wall, floor, corner]


def goal_row(gap: float, n: int) -> Scenario:
    """n goals in a row along x, ``gap`` apart, at 1 m; the starts on a circle."""
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return _scenario(f"row-{gap}-{n}", [(1.5 * np.cos(a), 1.5 * np.sin(a), 1.0) for a in ang],
                     [((i - (n - 1) / 2) * gap, 0.0, 1.0) for i in range(n)])


def goal_stack(gap: float, n: int) -> Scenario:
    """n goals stacked in z, ``gap`` apart, from 0.3 m up."""
    return _scenario(f"stack-{gap}-{n}", [(-1.5 + i, 1.5, 1.0) for i in range(n)],
                     [(0.0, 0.0, 0.3 + i * gap) for i in range(n)])


ACCEPTED = [corridor(8, 1.0, 1.0, 0.5), corridor(12, 1.5, 1.0, 0.5), *on_the_faces(),
            goal_row(0.46, 6), goal_row(0.48, 8), goal_row(0.5, 6), goal_stack(0.45, 4)]


@pytest.mark.parametrize("scenario", ACCEPTED, ids=[s.name for s in ACCEPTED])
def test_every_accepted_scenario_of_the_family_finishes(scenario: Scenario) -> None:
    """Accepted (the planner's settings derived without a refusal), flown to the end:
    every drone arrived (ground truth), no pair closer than r_min, and no drone stuck
    when the run ended."""
    planner_config_for(scenario)
    rep = simulate(scenario).report()
    assert rep["success"] and rep["arrived"] == scenario.n, (rep["arrived"], rep["stuck"])
    assert rep["violations"] == 0 and rep["min_distance_m"] >= scenario.r_min
    assert rep["termination_time_s"] < 20.0
    assert [e for e in rep["stuck"] if e["until_s"] is None] == []


SETTINGS = [{"tilt_deg": 20.0}, {"cruise_fraction": 0.7}]


@pytest.mark.parametrize("overrides", SETTINGS, ids=["tilt20", "cruise0.7"])
@pytest.mark.parametrize("scenario", ACCEPTED, ids=[s.name for s in ACCEPTED])
def test_the_family_finishes_with_other_planner_settings(scenario: Scenario,
                                                         overrides: dict[str, float]) -> None:
    """The same with the right-hand tilt at 20 deg, or the cruise at 0.7 of v_max: each
    scenario is refused for those settings (goals too close along the faces tilted 20 deg),
    or every drone arrives within 20 s, r_min kept, no drone stuck when the run ended."""
    try:
        planner_config_for(scenario, **overrides)
    except ScenarioError as refused:
        assert "along the planner's faces (tilted 20 deg" in str(refused)
        return
    rep = simulate(scenario, planner_overrides=overrides).report()
    assert rep["success"] and rep["arrived"] == scenario.n, rep["stuck"]
    assert rep["violations"] == 0 and rep["min_distance_m"] >= scenario.r_min
    assert rep["termination_time_s"] < 20.0
    assert [e for e in rep["stuck"] if e["until_s"] is None] == []


def goal_cluster(seed: int, n: int = 12) -> Scenario:
    """n drones from a circle of radius 1.6 m to random goals at least 0.5 m apart inside a
    1.6 m x 1.6 m x 0.96 m block (placed at random in the box, clipped to it)."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform([-1.2, -1.2, 0.4], [1.2, 1.2, 1.6])
    goals: list[np.ndarray] = []
    while len(goals) < n:
        g = np.clip(centre + rng.uniform(-0.8, 0.8, 3) * np.array([1.0, 1.0, 0.6]),
                    BOX[0], BOX[1])
        if all(np.linalg.norm(g - h) >= 0.5 for h in goals):
            goals.append(g)
    ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + rng.uniform(0.0, 1.0)
    return _scenario(f"cluster-{seed}", [(1.6 * np.cos(a), 1.6 * np.sin(a), 1.0) for a in ang],
                     goals)


CLUSTERS = [goal_cluster(seed) for seed in (105, 114, 209, 214)]


@pytest.mark.parametrize("scenario", CLUSTERS, ids=[s.name for s in CLUSTERS])
def test_dense_goal_clusters_finish_and_every_wait_near_a_goal_ends(scenario: Scenario) -> None:
    """Twelve goals packed 0.5 m apart: accepted and flown to the end (every drone arrived,
    r_min kept, within 25 s). Drones wait near their goals while neighbours pass (1-5
    episodes, each reported); every wait ends, within 10 s."""
    planner_config_for(scenario)
    rep = simulate(scenario).report()
    assert rep["success"] and rep["arrived"] == scenario.n, (rep["arrived"], rep["stuck"])
    assert rep["violations"] == 0 and rep["min_distance_m"] >= scenario.r_min
    assert rep["termination_time_s"] < 25.0
    near = [e for e in rep["stuck"] if e["goal_distance_m"] <= 0.45]
    assert near and all(e["until_s"] is not None and e["until_s"] - e["since_s"] < 10.0
                        for e in near), near


def test_goals_the_planner_cannot_hold_at_once_are_refused_with_the_figures() -> None:
    """Two drones at rest 0.456 m apart side by side are 0.456 cos(10 deg) = 0.449 m apart
    along the planner's tilted faces, less than its planning radius 0.45 m: it could hold
    one of them at its goal only, and the other would hover short of its goal for good.
    The scenario is refused, naming the closest pair, its goals and both distances. Stacked
    in z (the tilt turns about z) 0.45 m is enough, and 0.46 m in a row (0.453 m along the
    faces)."""
    with pytest.raises(ScenarioError) as refused:
        planner_config_for(goal_row(0.456, 6))
    assert str(refused.value) == (
        "row-0.456-6: the goals of a2 (-0.228, 0, 1) and a3 (0.228, 0, 1) are 0.456 m apart, "
        "0.449 m along the planner's faces (tilted 10 deg about z): closer than the planning "
        "radius r_min + margin = 0.3 + 0.150 = 0.450 m, so the two cannot both hover at "
        "their goals (no tracking or estimate error configured: the margin 0.150 m as set)")
    for gap in (0.45, 0.455):
        with pytest.raises(ScenarioError, match=r"along the planner's faces"):
            planner_config_for(goal_row(gap, 4))
    pts = np.array(goal_row(0.48, 2).goals())
    assert held_separation(pts, (1.0, 1.0, 1.0), 20.0)[0, 1] == pytest.approx(
        0.48 * np.cos(np.radians(20.0)))
    pts = np.array(goal_stack(0.45, 2).goals())
    assert held_separation(pts, (1.0, 1.0, 1.0), 20.0)[0, 1] == pytest.approx(0.45)
