"""An agent's Prometheus metrics (:mod:`protocol.metrics`): its planning step, solve time,
the ages and latencies of the neighbours' plans, and its counters.

Histograms (label ``agent``): ``swarm_agent_solve_seconds`` (the QP: data update, solve and
re-solves), ``swarm_agent_step_seconds`` (the whole planning step), ``swarm_agent_plan_age_
seconds`` (the oldest neighbour plan planned with, each period) and ``swarm_agent_plan_
latency_seconds`` (a plan's start to its arrival, each plan received). Read at each scrape:
periods, missed periods, failed periods, QP fallbacks, plans received, dropped inputs by
reason (``_total`` counters); neighbours in use and in conflict (gauges).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram

from protocol.metrics import AGE_BUCKETS, SOLVE_BUCKETS, Figure, Figures


class AgentMetrics:
    """The metrics of one agent's :class:`agent.runtime.AgentRuntime` and its transport
    (anything with ``drops`` and ``received_plans``; others count as none)."""

    def __init__(self, runtime: Any, transport: Any, agent_id: str) -> None:
        self.runtime, self.transport, self.agent_id = runtime, transport, agent_id
        self.registry = CollectorRegistry()

        def hist(name: str, text: str, buckets: tuple[float, ...]) -> Any:
            return Histogram(name, text, ["agent"], buckets=buckets,
                             registry=self.registry).labels(agent_id)

        self.solve = hist("swarm_agent_solve_seconds", "QP update, solve and re-solves",
                          SOLVE_BUCKETS)
        self.step = hist("swarm_agent_step_seconds", "the whole planning step",
                         SOLVE_BUCKETS)
        self.plan_age = hist("swarm_agent_plan_age_seconds",
                             "age of the oldest neighbour plan planned with, per period",
                             AGE_BUCKETS)
        self.plan_latency = hist("swarm_agent_plan_latency_seconds",
                                 "a neighbour plan's start to its arrival", AGE_BUCKETS)
        self.registry.register(Figures(self._figures))

    def observe_step(self, report: Any) -> None:
        """One period's :class:`agent.runtime.StepReport`."""
        result = report.result
        self.solve.observe(max(0.0, result.qp_ms) / 1000.0)
        self.step.observe(max(0.0, result.step_ms) / 1000.0)
        tel = report.telemetry
        if tel is not None and tel.neighbours > 0 and math.isfinite(tel.oldest_plan_age_s):
            self.plan_age.observe(tel.oldest_plan_age_s)

    def observe_plan_latency(self, seconds: float) -> None:
        """A plan arrived ``seconds`` after its start (negative: a clock ahead; counted 0)."""
        self.plan_latency.observe(max(0.0, seconds))

    def _figures(self) -> Iterator[Figure]:
        rt, who = self.runtime, (("agent", self.agent_id),)
        counts = (("periods", "planning periods run", rt.periods),
                  ("missed_periods", "periods started late or skipped", rt.missed_periods),
                  ("step_errors", "periods that raised (each answered by braking)",
                   rt.step_errors),
                  ("fallbacks", "periods whose QP was not solved (the plan brakes)",
                   rt.fallbacks),
                  ("plans_received", "neighbour plans admitted",
                   getattr(self.transport, "received_plans", 0)))
        for name, text, value in counts:
            yield Figure(f"swarm_agent_{name}", "counter", text, value, who)
        drops = getattr(self.transport, "drops", None)
        for source, counter in (("network", drops), ("refused", rt.refused)):
            for reason, n in (counter.as_dict() if counter is not None else {}).items():
                yield Figure("swarm_agent_dropped", "counter",
                             "inputs dropped, by where and why", n,
                             (*who, ("source", source), ("reason", reason)))
        tel = rt.last.telemetry if rt.last is not None else None
        if tel is not None:
            yield Figure("swarm_agent_neighbours", "gauge", "neighbours with a usable plan",
                         tel.neighbours, who)
            yield Figure("swarm_agent_conflicts", "gauge",
                         "neighbours whose safety constraint was active", tel.conflicts, who)
