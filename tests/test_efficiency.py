"""protocol.efficiency: path ratio, altitude excursion and squared jerk of a flight."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.efficiency import efficiency


def test_a_straight_flight_a_detour_and_a_hover() -> None:
    """a0 flies straight 2 m along x; a1 goes 2 m along x over a half circle of radius 1 m
    in the x-z plane (path pi m, ratio pi / 2, 1 m above the line); a2 stays on its start
    (no ratio of its own, but its path counts in the total)."""
    t = np.linspace(0.0, 1.0, 2001)
    a0 = np.stack([2.0 * t, np.zeros_like(t), np.ones_like(t)], axis=1)
    phi = np.pi * t
    a1 = np.stack([1.0 - np.cos(phi), np.ones_like(t), 1.0 + np.sin(phi)], axis=1)
    a2 = np.tile([5.0, 5.0, 1.0], (len(t), 1))
    traj = np.stack([a0, a1, a2], axis=1)
    starts, goals = traj[0], traj[-1]
    fig = efficiency(traj, starts, goals, ["a0", "a1", "a2"], dt=0.001)
    per = fig["per_agent"]
    assert per[0]["path_ratio"] == pytest.approx(1.0, abs=1e-4)
    assert per[0]["altitude_excursion_m"] == pytest.approx(0.0, abs=1e-9)
    assert per[1]["path_ratio"] == pytest.approx(np.pi / 2, abs=1e-3)
    assert per[1]["altitude_excursion_m"] == pytest.approx(1.0, abs=1e-4)
    assert per[2]["path_ratio"] is None and per[2]["path_length_m"] == 0.0
    assert fig["path_ratio"] == pytest.approx((2.0 + np.pi) / 4.0, abs=1e-3)
    assert (fig["path_ratio_worst"], fig["altitude_excursion_m"]) == ("a1", pytest.approx(1.0))
    assert fig["path_ratio_max"] == pytest.approx(np.pi / 2, abs=1e-3)


def test_squared_jerk_of_a_cubic_and_a_climb_on_a_sloped_line() -> None:
    """x = t^3 for 2 s has jerk 6 m/s^3: its squared jerk integrates to 36 * 2 = 72
    m^2/s^5, less the 0.2 s the 10 Hz samples' third differences lose at the ends (exact
    for a cubic: 18 of them, 0.1 s each).
    On a line from (0, 0, 1) to (2, 0, 2), a drone at (1, 0, 1.75) projects onto the line at
    0.55 of its length (z 1.55): its excursion is 0.2 m, not the 0.75 m above its start."""
    t = np.arange(0.0, 2.0 + 1e-9, 0.1)
    x = np.stack([t**3, np.zeros_like(t), np.zeros_like(t)], axis=1)[:, None]
    fig = efficiency(x, x[0], x[-1], ["a0"])
    assert fig["jerk_sq_integral"] == pytest.approx(36.0 * 1.8, rel=1e-6)
    assert fig["per_agent"][0]["path_ratio"] == pytest.approx(1.0)
    line = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.75], [2.0, 0.0, 2.0]])[:, None]
    fig = efficiency(line, line[0], line[-1], ["a0"])
    assert fig["altitude_excursion_m"] == pytest.approx(0.2)
    none = efficiency(np.zeros((1, 1, 3)), np.zeros((1, 3)), np.ones((1, 3)), ["a0"])
    assert none["path_ratio"] is None and none["per_agent"][0]["jerk_sq_integral"] is None


def test_paper_4_in_the_fast_simulator_reports_its_ways_round() -> None:
    """The fast simulator's report and its summary carry the figures of paper-4 as it flies
    (termination 5.47 s): 1.061 times the straight-line distance in total, a3 worst at
    1.104, 0.518 m the largest altitude excursion of a planar swap; every drone's own."""
    from coordinator.summary import summary_table
    from protocol.scenario import resolve_scenario
    from sim.fast import simulate

    rep = simulate(resolve_scenario("paper-4")).report()
    assert rep["termination_time_s"] == pytest.approx(5.47, abs=1e-9)
    assert (rep["path_ratio"], rep["path_ratio_worst"], rep["path_ratio_max"]) == (
        pytest.approx(1.061, abs=5e-4), "a3", pytest.approx(1.104, abs=5e-4))
    assert rep["altitude_excursion_m"] == pytest.approx(0.518, abs=5e-4)
    assert rep["jerk_sq_integral"] == pytest.approx(127.0, abs=0.1)
    per = rep["per_agent"]
    assert [a["straight_line_m"] for a in per] == [pytest.approx(3.3941, abs=1e-4)] * 4
    assert sum(a["path_length_m"] for a in per) == pytest.approx(1.061 * 4 * 3.3941, abs=0.01)
    assert "1.061 (a3 1.104)" in summary_table(rep)
