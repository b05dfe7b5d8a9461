"""The dashboard's ``/metrics`` (Prometheus, with ``prometheus_client``): the swarm's health as
the dashboard sees it, read from its store at each scrape.

Gauges: agents alive, known and lost; per agent its plan's age and its last QP time
(seconds) and its battery's charge left (a fraction, when its vehicle reports one); the
closest pair now and so far (the sim's truth), r_min; alerts by kind; the Zenoh session;
WebSocket clients. Counters (``_total``): messages the dashboard dropped by reason, what each
agent says it dropped, the sim's violation steps, frames not sent to slow clients. Histograms: the QP times the agents' telemetry reported (``swarm_dashboard_qp_
seconds``, per agent), and the time each WebSocket frame took to build
(``swarm_dashboard_frame_build_seconds``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import HistogramMetricFamily
from prometheus_client.registry import Collector

from dashboard.views import QP_BUCKETS_MS
from protocol.metrics import Figure, Figures

ALERT_KINDS = ("too_close", "lost", "stale", "stuck", "low_battery")
#: frame build buckets [s]: 0.1 is the frame period
FRAME_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0)


def _figures(snap: dict[str, Any], hub: Any) -> Iterator[Figure]:
    agents = snap["agents"]
    yield Figure("swarm_agents_alive", "gauge", "agents whose liveliness token is present",
                 sum(a["alive"] for a in agents))
    yield Figure("swarm_agents_known", "gauge", "agents the dashboard knows of", len(agents))
    yield Figure("swarm_agents_lost", "gauge", "agents whose liveliness token vanished",
                 sum(a["status"] == "lost" for a in agents))
    for a in agents:
        who = (("agent", a["id"]),)
        if a["plan_age_s"] is not None:
            yield Figure("swarm_plan_age_seconds", "gauge",
                         "time since the agent's last plan arrived", a["plan_age_s"], who)
        tel = a["telemetry"]
        if tel is not None:
            yield Figure("swarm_agent_last_qp_seconds", "gauge",
                         "the agent's last QP solve time (its telemetry)", tel["qp_ms"] / 1e3,
                         who)
            yield Figure("swarm_agent_invalid_dropped", "counter",
                         "messages the agent dropped as invalid (its telemetry)",
                         tel["invalid_dropped"], who)
            if tel["battery_remaining"] is not None:
                yield Figure("swarm_agent_battery_ratio", "gauge",
                             "charge left in the drone's battery (its telemetry)",
                             tel["battery_remaining"], who)
    if snap["min_distance_m"] is not None:
        yield Figure("swarm_min_distance_meters", "gauge",
                     "current smallest distance between two agents", snap["min_distance_m"])
    yield from _truth_figures(snap)
    for reason, n in sorted(snap["dropped"].items()) or [("invalid", 0)]:
        yield Figure("swarm_dashboard_dropped_messages", "counter",
                     "messages the dashboard dropped, by reason", n, (("reason", reason),))
    yield Figure("swarm_dashboard_connected", "gauge", "1 while the Zenoh session is open",
                 int(snap["connected"]))
    for kind in ALERT_KINDS:
        yield Figure("swarm_alerts", "gauge", "active alerts, by kind",
                     sum(al["kind"] == kind for al in snap["alerts"]), (("kind", kind),))
    if hub is not None:
        yield Figure("swarm_dashboard_ws_clients", "gauge", "connected WebSocket clients",
                     len(hub.clients))
        yield Figure("swarm_dashboard_ws_frames_skipped", "counter",
                     "frames not sent to a slow client", hub.skipped)


def _truth_figures(snap: dict[str, Any]) -> Iterator[Figure]:
    truth = snap["truth"]
    if truth is not None:
        if truth["min_distance_so_far_m"] is not None:
            yield Figure("swarm_min_distance_so_far_meters", "gauge",
                         "smallest distance seen by the sim this run",
                         truth["min_distance_so_far_m"])
        yield Figure("swarm_violation_steps", "counter", "plant steps with a pair closer than "
                     "r_min (the sim's ground truth, this run)", truth["violations"])
    if snap["r_min_m"] is not None:
        yield Figure("swarm_r_min_meters", "gauge", "separation the mission asks for",
                     snap["r_min_m"])


class _QpHistogram(Collector):
    """The agents' reported QP times as one histogram family, in seconds."""

    def __init__(self, read: Callable[[], dict[str, tuple[list[int], float, int]]]) -> None:
        self._read = read

    def collect(self) -> Iterator[Any]:
        fam = HistogramMetricFamily("swarm_dashboard_qp_seconds",
                                    "QP solve times the agents' telemetry reported",
                                    labels=["agent"])
        for aid, (counts, total_ms, n) in sorted(self._read().items()):
            if n == 0:
                continue
            acc, buckets = 0, []
            for b, c in zip((*QP_BUCKETS_MS, math.inf), counts, strict=True):
                acc += c
                buckets.append(("+Inf" if math.isinf(b) else f"{b / 1e3:g}", acc))
            fam.add_metric([aid], buckets, total_ms / 1e3)
        yield fam


def _snapshot(store: Any, hub: Any) -> dict[str, Any]:
    """The WebSocket hub's last snapshot while it is fresh (frames are being built anyway),
    else the store's own."""
    snap = hub.fresh_snapshot() if hub is not None else None
    return snap if snap is not None else store.snapshot()


class DashboardMetrics:
    """A registry over ``store`` (a :class:`dashboard.bridge.SwarmStore`) and the WebSocket
    hub ``hub()`` returns (None: none yet)."""

    def __init__(self, store: Any, hub: Callable[[], Any]) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(Figures(lambda: _figures(_snapshot(store, hub()), hub())))
        self.registry.register(_QpHistogram(store.qp_histograms))
        self.frame_build = Histogram(
            "swarm_dashboard_frame_build_seconds", "time to build one WebSocket frame (the "
            "snapshot and its JSON)", buckets=FRAME_BUCKETS, registry=self.registry)

    def text(self) -> bytes:
        """The exposition, as ``/metrics`` serves it."""
        return generate_latest(self.registry)
