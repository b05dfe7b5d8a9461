"""What the dashboard computes from its store's picture: the closest pair, the alerts and
the Prometheus metrics (pure functions of the snapshot's plain data).

Pairwise work is vectorised (one distance matrix) and its output bounded: with hundreds of
agents the snapshot stays cheap, and at most :data:`MAX_PAIR_ALERTS` pair alerts are listed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from protocol.progress import parse_stuck_status

__all__ = ["MAX_PAIR_ALERTS", "QP_BUCKETS_MS", "alerts", "closest_pair", "metrics_text"]

QP_BUCKETS_MS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
"""Upper bounds [ms] of the QP-time histogram buckets in `/metrics` (plus ``+Inf``)."""
MAX_PAIR_ALERTS = 50
"""At most this many ``too_close`` alerts (the closest pairs first); the rest are counted in
one more alert of kind ``too_close_more``."""


def metrics_text(snap: dict[str, Any], hist: dict[str, tuple[list[int], float, int]]) -> str:
    """Prometheus text exposition (format 0.0.4) of a snapshot and the per-agent QP-time
    histograms (agent -> bucket counts, sum [ms], count)."""
    out: list[str] = []

    def metric(name: str, kind: str, text: str, rows: list[tuple[str, float]]) -> None:
        out.append(f"# HELP {name} {text}")
        out.append(f"# TYPE {name} {kind}")
        out.extend(f"{name}{labels} {_num(v)}" for labels, v in rows)

    agents = snap["agents"]
    metric("swarm_agents_alive", "gauge", "agents whose liveliness token is present",
           [("", sum(a["alive"] for a in agents))])
    metric("swarm_agents_known", "gauge", "agents the dashboard knows of",
           [("", len(agents))])
    metric("swarm_agents_lost", "gauge", "agents whose liveliness token vanished",
           [("", sum(a["status"] == "lost" for a in agents))])
    metric("swarm_plan_age_seconds", "gauge", "time since the agent's last plan arrived",
           [(f'{{agent="{a["id"]}"}}', a["plan_age_s"]) for a in agents
            if a["plan_age_s"] is not None])
    metric("swarm_agent_qp_ms", "gauge", "last QP solve time of the agent [ms]",
           [(f'{{agent="{a["id"]}"}}', a["telemetry"]["qp_ms"]) for a in agents
            if a["telemetry"] is not None])
    rows: list[tuple[str, float]] = []
    for aid, (counts, total, n) in sorted(hist.items()):
        if n == 0:
            continue
        acc = 0
        for b, c in zip((*QP_BUCKETS_MS, math.inf), counts, strict=True):
            acc += c
            le = "+Inf" if math.isinf(b) else f"{b:g}"
            rows.append((f'_bucket{{agent="{aid}",le="{le}"}}', acc))
        rows.append((f'_sum{{agent="{aid}"}}', total))
        rows.append((f'_count{{agent="{aid}"}}', n))
    out.append("# HELP swarm_qp_ms QP solve times reported in telemetry [ms]")
    out.append("# TYPE swarm_qp_ms histogram")
    out.extend(f"swarm_qp_ms{labels} {_num(v)}" for labels, v in rows)
    if snap["min_distance_m"] is not None:
        metric("swarm_min_distance_meters", "gauge",
               "current smallest distance between two agents", [("", snap["min_distance_m"])])
    truth = snap["truth"]
    if truth is not None:
        if truth["min_distance_so_far_m"] is not None:
            metric("swarm_min_distance_so_far_meters", "gauge",
                   "smallest distance seen by the sim this run",
                   [("", truth["min_distance_so_far_m"])])
        metric("swarm_violations", "gauge", "plant steps with a pair closer than r_min "
               "(sim ground truth, this run)", [("", truth["violations"])])
    if snap["r_min_m"] is not None:
        metric("swarm_r_min_meters", "gauge", "separation the mission asks for",
               [("", snap["r_min_m"])])
    metric("swarm_agent_invalid_dropped", "gauge",
           "messages the agent dropped as invalid (telemetry)",
           [(f'{{agent="{a["id"]}"}}', a["telemetry"]["invalid_dropped"]) for a in agents
            if a["telemetry"] is not None])
    drops = snap["dropped"]
    metric("swarm_dashboard_dropped_messages_total", "counter",
           "messages the dashboard dropped, by reason",
           [(f'{{reason="{r}"}}', n) for r, n in sorted(drops.items())] or
           [('{reason="invalid"}', 0)])
    metric("swarm_dashboard_connected", "gauge", "1 while the Zenoh session is open",
           [("", int(snap["connected"]))])
    metric("swarm_alerts", "gauge", "active alerts, by kind",
           [(f'{{kind="{k}"}}', sum(al["kind"] == k for al in snap["alerts"]))
            for k in ("too_close", "lost", "stale", "stuck")])
    return "\n".join(out) + "\n"




def _num(v: float) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, int):
        return str(v)
    return repr(float(v))


def closest_pair(agents: list[dict[str, Any]]) -> tuple[float | None, list[str] | None]:
    """The smallest distance [m] between two flying agents now, and their ids."""
    pts = [(a["id"], a["position_m"]) for a in agents
           if a["position_m"] is not None and a["status"] not in ("lost", "landed")]
    if len(pts) < 2:
        return None, None
    d = _distances(pts)
    i, j = divmod(int(np.argmin(d)), len(pts))
    return round(float(d[i, j]), 4), sorted([pts[i][0], pts[j][0]])


def _distances(pts: list[tuple[str, Any]]) -> np.ndarray:
    """Pairwise distances [m] of ``(id, position)`` points (one C loop: 400 points in a few
    milliseconds), the diagonal infinite."""
    p = np.array([q for _, q in pts], dtype=float).reshape(-1, 3)
    d = cdist(p, p)
    d[np.diag_indices(len(p))] = np.inf
    return d


def alerts(agents: list[dict[str, Any]], r_min: float | None,
           stale_after_s: float, status: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Pairs closer than ``r_min`` (closest first, at most :data:`MAX_PAIR_ALERTS`), lost
    agents, alive agents whose plan is older than ``stale_after_s``, and the drones the
    coordinator's run ``status`` names stuck while flying (no progress toward their goals,
    :func:`protocol.progress.stuck_status`)."""
    out: list[dict[str, Any]] = []
    if r_min is not None:
        pts = [(a["id"], a["position_m"]) for a in agents
               if a["position_m"] is not None and a["status"] != "lost"]
        if len(pts) > 1:
            d = _distances(pts)
            ii, jj = np.nonzero(np.triu(d < r_min, 1))
            order = np.argsort(d[ii, jj], kind="stable")
            for k in order[:MAX_PAIR_ALERTS]:
                ia, ib, dist = pts[ii[k]][0], pts[jj[k]][0], float(d[ii[k], jj[k]])
                out.append({"kind": "too_close", "agents": [ia, ib],
                            "distance_m": round(dist, 4),
                            "text": f"{ia} and {ib} are {dist:.3f} m apart "
                                    f"(r_min {r_min:g} m)"})
            if len(order) > MAX_PAIR_ALERTS:
                more = len(order) - MAX_PAIR_ALERTS
                out.append({"kind": "too_close_more", "agents": [], "count": more,
                            "text": f"{more} more pairs closer than r_min {r_min:g} m"})
    for a in agents:
        if a["status"] == "lost":
            why = ("its plan says so" if a["lost_for_s"] is None
                   else f"liveliness gone {a['lost_for_s']:.1f} s ago")
            out.append({"kind": "lost", "agents": [a["id"]], "text": f"{a['id']} lost ({why})"})
        elif a["alive"] and a["plan_age_s"] is not None and a["plan_age_s"] > stale_after_s:
            out.append({"kind": "stale", "agents": [a["id"]],
                        "text": f"{a['id']}: plan is {a['plan_age_s']:.1f} s old"})
    if status is not None and status.get("phase") == "flying":
        for aid, text in parse_stuck_status(str(status.get("message") or "")):
            out.append({"kind": "stuck", "agents": [aid], "text": text})
    return out
