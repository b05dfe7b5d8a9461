"""The coordinator's Prometheus metrics (:mod:`protocol.metrics`), read at each scrape from
its :class:`coordinator.run_state.RunMachine`: the run's phase (``swarm_run_phase`` with a
``phase`` label, 1 for the current one), its elapsed time, the drones that arrived, the
closest pair and violation steps the sim reported, the truths received and the inputs
dropped by reason."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry

from protocol.messages import Phase
from protocol.metrics import Figure, Figures


def coordinator_registry(machine: Any) -> CollectorRegistry:
    """A registry of ``machine``'s figures (read under its lock)."""
    registry = CollectorRegistry()

    def figures() -> Iterator[Figure]:
        with machine.lock:
            rec, phase = machine.rec, machine.phase
            arrived = sum(1 for s in rec.agents.values()
                          if getattr(s, "arrival_time_s", None) is not None)
            values = (rec.elapsed_s, arrived, len(rec.ids), rec.violations, rec.truth_count,
                      rec.min_distance_m)
        for p in Phase:
            yield Figure("swarm_run_phase", "gauge", "1 for the run's current phase",
                         1.0 if p == phase else 0.0, (("phase", str(p)),))
        elapsed, arrived, agents, violations, truths, dmin = values
        yield Figure("swarm_run_elapsed_seconds", "gauge", "time since the run started",
                     elapsed)
        yield Figure("swarm_run_arrived_agents", "gauge", "agents that arrived", arrived)
        yield Figure("swarm_run_agents", "gauge", "agents of the scenario", agents)
        yield Figure("swarm_run_violation_steps", "counter",
                     "plant steps with a pair closer than r_min, as the sim reported",
                     violations)
        yield Figure("swarm_run_truths", "counter", "ground-truth messages received", truths)
        if math.isfinite(dmin):
            yield Figure("swarm_run_min_distance_meters", "gauge",
                         "the closest pair of the run so far (ground truth)", dmin)
        for reason, n in machine.drops.as_dict().items():
            yield Figure("swarm_coordinator_dropped", "counter", "inputs dropped, by why", n,
                         (("reason", reason),))

    registry.register(Figures(figures))
    return registry
