"""A scorecard row from one case's run report, and its verdict.

The row's figures come from the coordinator's run report (the sim's ground truth) and from
the plan monitor's arrival times (:mod:`faults.planmonitor`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from faults.catalogue import ALL_FAULTS

__all__ = [
    "build_row",
    "close_pairs",
    "dashboard_columns",
    "max_gap",
    "min_distance_to",
    "resume_after",
    "verdict",
]


def _traj_times(report: dict[str, Any]) -> np.ndarray:
    """Trajectory samples [n, N, 3] of the report (about 10 Hz from the start)."""
    return np.asarray(report.get("trajectory_10hz") or [], dtype=float)


def close_pairs(report: dict[str, Any], below_m: float) -> list[dict[str, Any]]:
    """Pairs that came closer than ``below_m`` in the report's 10 Hz ground-truth samples:
    ``{"pair": [a, b], "min_distance_m", "at_s"}`` (time since start, about 0.1 s
    resolution), closest first."""
    traj = _traj_times(report)
    ids = report.get("ids") or []
    if traj.ndim != 3 or len(traj) == 0:
        return []
    d = np.linalg.norm(traj[:, :, None] - traj[:, None], axis=-1)  # [T, N, N]
    out = []
    n = d.shape[1]
    for i in range(n):
        for j in range(i + 1, n):
            k = int(np.argmin(d[:, i, j]))
            if d[k, i, j] < below_m:
                out.append({"pair": [ids[i], ids[j]], "min_distance_m": round(float(d[k, i, j]), 3),
                            "at_s": round(0.1 * k, 1)})
    return sorted(out, key=lambda p: p["min_distance_m"])


def min_distance_to(report: dict[str, Any], agent: str) -> float | None:
    """Smallest distance between ``agent`` and any other drone in the 10 Hz samples [m]."""
    traj = _traj_times(report)
    ids = report.get("ids") or []
    if traj.ndim != 3 or len(traj) == 0 or agent not in ids:
        return None
    i = ids.index(agent)
    d = np.linalg.norm(traj - traj[:, i : i + 1], axis=-1)
    d[:, i] = np.inf
    return float(d.min())


def resume_after(arrivals: dict[str, list[float]], agents: Sequence[str],
                 t: float) -> float | None:
    """Longest time, over ``agents``, from ``t`` to the monitor's first plan of that agent
    after ``t`` [s]; ``inf`` if one never came back, None without data."""
    worst: float | None = None
    for a in agents:
        later = [x for x in arrivals.get(a, []) if x >= t]
        dt = (later[0] - t) if later else math.inf
        worst = dt if worst is None else max(worst, dt)
    return worst


def max_gap(arrivals: dict[str, list[float]], agent: str, t_from: float,
            t_to: float) -> float | None:
    """Largest gap between consecutive plans of ``agent`` in ``[t_from, t_to]`` [s]."""
    xs = [x for x in arrivals.get(agent, []) if t_from <= x <= t_to]
    if len(xs) < 2:
        return None
    return float(np.max(np.diff(xs)))


def _settled(agent: dict[str, Any], lost: list[str]) -> bool:
    """A report's agent entry is done with: lost, arrived (ground truth), or blocked by a
    drone the coordinator holds lost, grounded or landed (``blocker_state``; a lost one
    also among the report's ``lost``). An agent's own claim (``reported_blocked_by``) is
    not enough."""
    if agent.get("lost") or agent.get("arrived"):
        return True
    blocker, state = agent.get("blocked_by") or "", agent.get("blocker_state") or ""
    return bool(agent.get("blocked") and blocker and (
        (state == "lost" and blocker in lost) or state in ("grounded", "landed")))


def build_row(scenario: str, fault: str, n: int, r_min: float,
              report: dict[str, Any] | None, arrivals: dict[str, list[float]],
              events: dict[str, float], victims: list[str], error: str | None,
              wall_s: float) -> dict[str, Any]:
    """The scorecard row of one case: its figures from ``report`` (None: the case did not
    run; the row then only says so) and, for partitions, freezes and router restarts, how
    long the ``victims``' plans took to reach the monitor again after the fault's end."""
    row: dict[str, Any] = {"scenario": scenario, "fault": fault, "agents": n}
    if report is None:
        row.update(live_agents=None, arrived=None, min_distance_m=None, violations=None,
                   termination_time_s=None, max_plan_age_s=None, max_slack=None,
                   invalid_dropped=None, safe=False, complete=False, error=error,
                   wall_s=round(wall_s, 1))
        return row
    per = report.get("per_agent", [])
    lost = list(report.get("lost", []))
    blocked = list(report.get("blocked", []))
    live = n - len(lost)
    arrived = int(report["arrived"])
    dmin = report.get("min_distance_m")
    viol = int(report.get("violations", 0))
    ages = [a.get("max_neighbour_plan_age_s") or 0.0 for a in per]
    missed = {a["id"]: a.get("missed_periods", 0) for a in per}
    worst_missed = max(missed, key=lambda k: missed[k]) if missed else ""
    if dmin is None or not report.get("periods"):
        error = error or "no ground truth or no telemetry in the report (sim or agents down)"
    safe = viol == 0 and dmin is not None and dmin >= r_min
    expected_live = n - (len(victims) if ALL_FAULTS[fault].action == "kill" else 0)
    complete = live >= expected_live and all(_settled(a, lost) for a in per)
    row.update(
        live_agents=live,
        arrived=arrived,
        min_distance_m=None if dmin is None else round(float(dmin), 3),
        violations=viol,
        termination_time_s=(None if report.get("termination_time_s") is None
                            else round(float(report["termination_time_s"]), 2)),
        max_plan_age_s=round(float(max(ages, default=0.0)), 2),
        max_slack=round(float(report.get("max_slack") or 0.0), 4),
        invalid_dropped=int(report.get("invalid_dropped") or 0),
        sim_restarts=int(report.get("sim_restarts") or 0),
        failsafe_brakes=int(report.get("failsafe_brakes") or 0),
        success=bool(report.get("success")),
        safe=bool(safe),
        complete=bool(complete),
        lost=lost,
        blocked=blocked,
        min_pair=report.get("min_pair"),
        missed_periods=int(report.get("missed_periods") or 0),
        missed_periods_pct=(None if report.get("missed_periods_pct") is None
                            else round(float(report["missed_periods_pct"]), 2)),
        most_missed=f"{worst_missed}:{missed.get(worst_missed, 0)}" if missed else "",
        qp_ms_p99=(None if report.get("qp_ms_p99") is None
                   else round(float(report["qp_ms_p99"]), 2)),
        message=report.get("message", ""),
        error=error,
        wall_s=round(wall_s, 1),
    )
    if not safe:
        row["close_pairs"] = close_pairs(report, r_min)[:5]
    if victims:
        row["victims"] = victims
        row["min_distance_to_victims_m"] = min(
            (d for d in (min_distance_to(report, v) for v in victims) if d is not None),
            default=None)
        if row["min_distance_to_victims_m"] is not None:
            row["min_distance_to_victims_m"] = round(row["min_distance_to_victims_m"], 3)
    row.update(_recovery(fault, arrivals, events, victims))
    return row


def dashboard_columns(seen: dict[str, Any]) -> dict[str, Any]:
    """The rogue case's dashboard columns from the rogue's flood result (``rogue dashboard``
    of :mod:`faults.rogue`, with ``process_alive`` added by the case): alive at the end,
    the flood's fake senders and rate, the frames made in its window and their intervals'
    median, 90th percentile and largest [ms] (and the median and 90th percentile in the
    2 s before it), the frames that took longer than the 100 ms period to build and the bucket
    bound under which 99 % were built, the fewest of the swarm's own agents a frame
    showed, the dashboard's refusals by reason, and ``dashboard_ok`` (alive, frames on their
    10 Hz period: :meth:`faults.flood.DashboardFlood.result`). An empty ``seen``: no result
    came."""
    return {
        "dashboard_alive": bool(seen.get("process_alive") and seen.get("alive")),
        "dashboard_flood_senders": seen.get("senders"),
        "dashboard_flood_hz": seen.get("hz"),
        "dashboard_window_s": seen.get("window_s"),
        "dashboard_frames": seen.get("frames"),
        "dashboard_frame_p50_ms": seen.get("interval_p50_ms"),
        "dashboard_frame_p90_ms": seen.get("interval_p90_ms"),
        "dashboard_frame_max_ms": seen.get("interval_max_ms"),
        "dashboard_before_p50_ms": (seen.get("before") or {}).get("interval_p50_ms"),
        "dashboard_before_p90_ms": (seen.get("before") or {}).get("interval_p90_ms"),
        "dashboard_builds_over_100ms": seen.get("builds_over_period"),
        "dashboard_build_p99_le_ms": seen.get("build_p99_le_ms"),
        "dashboard_agents_shown": (f"{seen['ids_shown']}/{seen['ids']}"
                                   if "ids" in seen else None),
        "dashboard_refused": dict(seen.get("dropped") or {}),
        "dashboard_ok": bool(seen.get("ok") and seen.get("process_alive")),
    }


def _recovery(fault: str, arrivals: dict[str, list[float]], events: dict[str, float],
              victims: list[str]) -> dict[str, Any]:
    """``resume_s`` (partition, freeze, router restart: from the fault's end to the victims'
    first plan at the monitor) or ``restart_used_s`` (agent restart: from the restarted
    agent's start of flight to its first plan the monitor takes in seq order, as its
    neighbours do); ``"never"`` if none came."""
    action = ALL_FAULTS[fault].action
    name, t = (("resume_s", events.get("fault_end")) if action in ("partition", "stop", "router")
               else ("restart_used_s", events.get("restarted")) if action == "restart"
               else ("", None))
    if t is None or not arrivals:
        return {}
    r = resume_after(arrivals, victims, t)
    return {name: None if r is None else (round(r, 2) if math.isfinite(r) else "never")}



def verdict(row: dict[str, Any]) -> str:
    """``ok`` (safe, and ``complete``: every live agent arrived or is blocked by a lost,
    grounded or landed drone by the coordinator's view, and the report says ``success``),
    ``safe, incomplete``,
    ``UNSAFE`` or ``ERROR`` (the case did not run: no report, no ground truth)."""
    if row.get("violations") is None or row.get("error"):
        return "ERROR"
    if not row.get("safe"):
        return "UNSAFE"
    return "ok" if row.get("complete") and row.get("success") else "safe, incomplete"
