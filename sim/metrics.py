"""The sim process's Prometheus metrics (:mod:`protocol.metrics`), read at each scrape from
:class:`sim.process.SimProcess`: plant steps (all and late), commands taken, dropped inputs
by reason, violation steps and failsafe brakes (``_total`` counters), and the closest pair so
far (``swarm_sim_min_distance_meters``; absent before two drones exist)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry

from protocol.metrics import Figure, Figures


def sim_registry(sim: Any) -> CollectorRegistry:
    """A registry of ``sim``'s figures."""
    registry = CollectorRegistry()

    def figures() -> Iterator[Figure]:
        for name, text, value in (
                ("steps", "plant steps", sim.steps),
                ("late_steps", "plant steps that started late", sim.late_steps),
                ("setpoints", "setpoint commands taken", sim.setpoints),
                ("trajectories", "trajectory commands taken", sim.trajectories),
                ("violation_steps", "plant steps with a pair closer than r_min",
                 sim.violations),
                ("failsafe_brakes", "drones braked by their failsafe",
                 int(sim.failsafe_entries.sum()))):
            yield Figure(f"swarm_sim_{name}", "counter", text, value)
        for reason, n in sim.drops.as_dict().items():
            yield Figure("swarm_sim_dropped", "counter", "inputs dropped, by why", n,
                         (("reason", reason),))
        if math.isfinite(sim.min_distance):
            yield Figure("swarm_sim_min_distance_meters", "gauge",
                         "the closest pair of drones so far (ground truth)", sim.min_distance)

    registry.register(Figures(figures))
    return registry
