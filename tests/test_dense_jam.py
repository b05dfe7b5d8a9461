"""A jam caught from a distributed 64-agent run flies out (fast simulator, slow suite)."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.scenario import resolve_scenario
from sim.fast import simulate

JAM = Path(__file__).parent / "data" / "jam-64.toml"


@pytest.mark.slow
def test_a_jam_of_33_drones_in_the_centre_flies_out() -> None:
    """tests/data/jam-64.toml: where `swarm up --agents 64` left the drones after its 94 s
    (31 at their goals, 33 packed within 0.9 m of the centre). With the deadlock offset at
    0.6 m the fast simulator keeps the jam (32/64 arrived in 94 s); at 1.2 m every drone
    arrives in about 32 s."""
    sc = resolve_scenario(str(JAM))
    r = simulate(sc)
    assert r.arrived == 64 and r.success
    assert r.termination_time_s is not None and r.termination_time_s < 60.0
    assert r.violations == 0 and r.min_distance_m >= sc.r_min


RING = Path(__file__).parent / "data" / "jam-64-ring.toml"


@pytest.mark.slow
def test_a_drone_stuck_at_the_goal_ring_escapes() -> None:
    """tests/data/jam-64-ring.toml: a perturbed jam-64 where one drone ends up pressed
    against the ring of drones hovering at their goals, and the right-hand rule pushes it
    further into them. Without escalation it stayed stuck (62/64 in 60 s) until session 12
    changed when a stall is detected (a whole window, also at unaligned planning instants);
    since then the right-hand rule alone gets it out too, in 23.3 s. With escalation (right
    again, left, left and over/under, ...) every drone arrives."""
    sc = resolve_scenario(str(RING))
    r = simulate(sc)
    assert r.arrived == 64 and r.success
    assert r.termination_time_s is not None and r.termination_time_s < 40.0
    assert r.violations == 0 and r.min_distance_m >= sc.r_min
