"""Which plans can constrain which agent: the relevance filter of the personal plan batches
(:class:`protocol.batch.PlanBatcher` with ``near``; docs/architecture.md, "Neighbour
handling").

A clamped B-spline stays inside the box of its control points, and a drone that replans
starts its new plan where it is on the old one and then flies at most its speed bound. So
from a plan of sender ``k`` (box ``lo_k``..``hi_k`` [m], speed bound ``v_k`` [m/s], start
``t0_k`` [s]), drone ``k`` is, at any time up to ``now + window_s``, inside that box grown
on each side by ``v_k * (now + window_s - t0_k)`` (:func:`grown_boxes`): by the window, and by
the plan's age, so that a plan that stopped being renewed (a frozen or dead agent) grows
with it and stays visible. Two agents whose grown boxes are farther apart than ``reach_m``
(:func:`near_matrix`) are farther apart than that all through the window, and neither plan
can come within the radius at which a planner looks at a neighbour before the next batch
is decided.
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_of", "grown_boxes", "near_matrix"]


def box_of(ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box ``(lo, hi)`` [m], each shape (3,), of control points ``ctrl`` (n, 3)."""
    return ctrl.min(axis=0), ctrl.max(axis=0)


def grown_boxes(lo: np.ndarray, hi: np.ndarray, v_max: np.ndarray, t0: np.ndarray,
                now: float, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each drone can be until ``now + window_s`` [s]: its plan's box ``lo``..``hi``
    (n, 3) [m] grown on each side by ``v_max`` (n,) [m/s] times the time from the plan's
    start ``t0`` (n,) [s] to the end of the window (never less than the window)."""
    grow = v_max * np.maximum(now + window_s - t0, window_s)
    return lo - grow[:, None], hi + grow[:, None]


def near_matrix(lo: np.ndarray, hi: np.ndarray, reach_m: float) -> np.ndarray:
    """``near[i, j]``: grown boxes ``i`` and ``j`` (``lo``, ``hi`` (n, 3) [m]) are closer
    than ``reach_m`` [m] (Euclidean distance between the boxes; a box is near itself);
    shape (n, n) bool, symmetric."""
    gap = np.maximum(0.0, np.maximum(lo[None, :, :] - hi[:, None, :],
                                     lo[:, None, :] - hi[None, :, :]))
    return np.einsum("ijd,ijd->ij", gap, gap) < reach_m * reach_m
