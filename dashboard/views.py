"""What the dashboard computes from its store's picture: the closest pair and the alerts
(pure functions of the snapshot's plain data; the metrics are :mod:`dashboard.metrics`).

Pairwise work is vectorised (one distance matrix) and its output bounded: with hundreds of
agents the snapshot stays cheap, and at most :data:`MAX_PAIR_ALERTS` pair alerts are listed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from protocol.progress import parse_stuck_status

__all__ = ["LOW_BATTERY", "MAX_PAIR_ALERTS", "QP_BUCKETS_MS", "alerts", "closest_pair"]

QP_BUCKETS_MS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)
"""Upper bounds [ms] of the QP-time histogram buckets of `/metrics` (plus ``+Inf``)."""
MAX_PAIR_ALERTS = 50
"""At most this many ``too_close`` alerts (the closest pairs first); the rest are counted in
one more alert of kind ``too_close_more``."""
LOW_BATTERY = 0.15
"""Charge left (a fraction) below which a drone's battery is low: PX4's warning level
(``BAT_LOW_THR``'s default)."""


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
    """Pairs closer than ``r_min`` (closest first, at most :data:`MAX_PAIR_ALERTS`), each
    agent's own (:func:`_agent_alerts`), and the drones the coordinator's run ``status``
    names stuck while flying (no progress toward their goals,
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
        out.extend(_agent_alerts(a, stale_after_s))
    if status is not None and status.get("phase") == "flying":
        for aid, text in parse_stuck_status(str(status.get("message") or "")):
            out.append({"kind": "stuck", "agents": [aid], "text": text})
    return out


def _agent_alerts(a: dict[str, Any], stale_after_s: float) -> list[dict[str, Any]]:
    """Agent ``a`` lost, or alive with a plan older than ``stale_after_s``; its battery below
    :data:`LOW_BATTERY` (the last figure its telemetry reported)."""
    out: list[dict[str, Any]] = []
    if a["status"] == "lost":
        why = ("its plan says so" if a["lost_for_s"] is None
               else f"liveliness gone {a['lost_for_s']:.1f} s ago")
        out.append({"kind": "lost", "agents": [a["id"]], "text": f"{a['id']} lost ({why})"})
    elif a["alive"] and a["plan_age_s"] is not None and a["plan_age_s"] > stale_after_s:
        out.append({"kind": "stale", "agents": [a["id"]],
                    "text": f"{a['id']}: plan is {a['plan_age_s']:.1f} s old"})
    tel = a.get("telemetry") or {}
    charge = tel.get("battery_remaining")
    if charge is not None and charge < LOW_BATTERY:
        volts = tel.get("battery_voltage_v")
        at = "" if volts is None else f", {volts:.2f} V"
        out.append({"kind": "low_battery", "agents": [a["id"]], "remaining": charge,
                    "text": f"{a['id']}: battery low, {100 * charge:.0f} % left{at}"})
    return out
