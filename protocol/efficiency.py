"""How efficiently a flight went from its starts to its goals, from the ground-truth
trajectories: per drone and in total, the path length over the straight-line distance, the
largest altitude excursion from the straight line, and the integral of squared jerk. The
fast simulator's report and the coordinator's report both take their figures from
:func:`efficiency`.

The jerk is the trajectories' third finite difference over the sample period (the 10 Hz
ground-truth samples both reports keep), not the planned splines' jerk: it is what the
drones flew, and it includes the tracking's own jerk.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["SAMPLE_DT_S", "efficiency", "per_agent_efficiency", "swarm_efficiency"]

SAMPLE_DT_S = 0.1  # period of the trajectory samples [s] (the reports' 10 Hz)
MIN_STRAIGHT_M = 1e-3  # a drone whose goal is its start has no path ratio


def _excursion(traj: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Per drone, the largest |z - z of the straight line| [m], the straight line's z taken
    at the sample's projection onto the segment from start to goal."""
    seg = goals - starts  # (n, 3)
    length2 = np.einsum("ij,ij->i", seg, seg)
    rel = traj - starts[None]  # (T, n, 3)
    s = np.einsum("tij,ij->ti", rel, seg) / np.maximum(length2, 1e-12)[None]
    s = np.clip(s, 0.0, 1.0)
    z_line = starts[None, :, 2] + s * seg[None, :, 2]
    return np.asarray(np.abs(traj[:, :, 2] - z_line).max(axis=0))


def efficiency(trajectory: Any, starts: Any, goals: Any, ids: Sequence[str],
               dt: float = SAMPLE_DT_S) -> dict[str, Any]:
    """The efficiency figures of one flight.

    ``trajectory`` (T, n, 3) [m]: ground-truth positions every ``dt`` [s] from the start
    (rows in ``ids`` order); ``starts``, ``goals`` (n, 3) [m]. Returns ``path_ratio`` (summed
    path length over summed straight-line distance), ``path_ratio_max`` and
    ``path_ratio_worst`` (the worst drone's ratio and id), ``altitude_excursion_m`` (the
    largest of any drone) and ``jerk_sq_integral`` (summed over the drones [m^2/s^5]), and
    ``per_agent``: per drone ``path_length_m``, ``straight_line_m``, ``path_ratio`` (None
    when its goal is its start), ``altitude_excursion_m`` and ``jerk_sq_integral``. Every
    figure is None without samples.
    """
    traj = np.asarray(trajectory, dtype=float)
    starts, goals = np.asarray(starts, dtype=float), np.asarray(goals, dtype=float)
    n = len(ids)
    if traj.ndim != 3 or len(traj) < 2 or traj.shape[1] != n:
        return {"path_ratio": None, "path_ratio_max": None, "path_ratio_worst": "",
                "altitude_excursion_m": None, "jerk_sq_integral": None,
                "per_agent": [{"id": a, "path_length_m": None, "straight_line_m": None,
                               "path_ratio": None, "altitude_excursion_m": None,
                               "jerk_sq_integral": None} for a in ids]}
    path = np.linalg.norm(np.diff(traj, axis=0), axis=-1).sum(axis=0)  # (n,)
    straight = np.linalg.norm(goals - starts, axis=-1)
    ratio = np.where(straight > MIN_STRAIGHT_M, path / np.maximum(straight, MIN_STRAIGHT_M),
                     np.nan)
    excursion = _excursion(traj, starts, goals)
    if len(traj) >= 4:
        jerk = np.diff(traj, n=3, axis=0) / dt**3  # (T - 3, n, 3) [m/s^3]
        jerk_sq = (jerk * jerk).sum(axis=-1).sum(axis=0) * dt  # (n,) [m^2/s^5]
    else:
        jerk_sq = np.zeros(n)
    per = [{"id": a, "path_length_m": round(float(path[i]), 4),
            "straight_line_m": round(float(straight[i]), 4),
            "path_ratio": None if np.isnan(ratio[i]) else round(float(ratio[i]), 4),
            "altitude_excursion_m": round(float(excursion[i]), 4),
            "jerk_sq_integral": round(float(jerk_sq[i]), 3)} for i, a in enumerate(ids)]
    total = float(straight.sum())
    worst = int(np.nanargmax(ratio)) if not np.isnan(ratio).all() else -1
    return {
        "path_ratio": round(float(path.sum()) / total, 4) if total > MIN_STRAIGHT_M else None,
        "path_ratio_max": round(float(ratio[worst]), 4) if worst >= 0 else None,
        "path_ratio_worst": ids[worst] if worst >= 0 else "",
        "altitude_excursion_m": round(float(excursion.max()), 4),
        "jerk_sq_integral": round(float(jerk_sq.sum()), 3),
        "per_agent": per,
    }


def per_agent_efficiency(figures: dict[str, Any], i: int) -> dict[str, Any]:
    """Drone ``i``'s figures of :func:`efficiency` for its ``per_agent`` entry of a report."""
    return {k: v for k, v in figures["per_agent"][i].items() if k != "id"}


def swarm_efficiency(figures: dict[str, Any]) -> dict[str, Any]:
    """The whole flight's figures of :func:`efficiency`: a report's top-level keys."""
    return {k: v for k, v in figures.items() if k != "per_agent"}
