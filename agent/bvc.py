"""Buffered Voronoi half-planes between predicted trajectories (paper eqs. 15-22).

A half-plane is ``w @ x <= beta`` on a position x [m] (world frame). With the ellipsoidal
scaling Theta (diagonal, shape (3,)), distances are measured as ||(x_i - x_j) / theta||.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HalfPlane:
    """``w @ x <= beta``; ``w`` shape (3,), ``beta`` [m-ish, scaled]; ``sample`` is the index
    of the first predicted conflict that produced it."""

    w: np.ndarray
    beta: float
    sample: int


def scaled_distances(p_i: np.ndarray, p_j: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """||(p_i[s] - p_j[s]) / theta|| for each sample s; inputs (k, 3), output (k,)."""
    d = (p_i - p_j) / theta
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def first_conflict(
    p_i: np.ndarray, p_j: np.ndarray, radius: float, theta: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray] | None:
    """Where two predictions, sampled at the same times (k, 3), first come closer than
    ``radius`` [m, scaled]; None if they never do within the horizon.

    Returns the first sample index ``s`` inside the radius and the two positions at the
    *entry* into the radius, interpolated linearly between samples s - 1 and s. The
    sampled positions alone would miss the approach direction when two fast agents jump
    from well apart to already crossed between two samples; the entry point keeps the side
    each came from.
    """
    dist = scaled_distances(p_i, p_j, theta)
    close = np.nonzero(dist < radius)[0]
    if not len(close):
        return None
    s = int(close[0])
    if s == 0:
        return 0, p_i[0], p_j[0]
    d0 = (p_j[s - 1] - p_i[s - 1]) / theta
    d1 = (p_j[s] - p_i[s]) / theta
    e = d1 - d0
    # |d0 + a e| = radius, smallest a in [0, 1]
    qa, qb, qc = float(e @ e), 2.0 * float(d0 @ e), float(d0 @ d0) - radius * radius
    a = 1.0
    if qa > 1e-12:
        disc = qb * qb - 4 * qa * qc
        if disc >= 0:
            root = (-qb - np.sqrt(disc)) / (2 * qa)
            a = min(max(root, 0.0), 1.0)
    x_i = p_i[s - 1] + a * (p_i[s] - p_i[s - 1])
    x_j = p_j[s - 1] + a * (p_j[s] - p_j[s - 1])
    return s, x_i, x_j


def _rotate_z(n: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]])


def buffered_half_plane(
    x_i: np.ndarray,
    x_j: np.ndarray,
    radius: float,
    theta: np.ndarray,
    *,
    cooperative: bool = True,
    extra: float = 0.0,
    tilt_rad: float = 0.0,
    tie_break: np.ndarray | None = None,
    sample: int = 0,
) -> HalfPlane:
    """Agent i's side of the buffered Voronoi face between positions ``x_i`` and ``x_j``.

    cooperative: j also keeps clear, so each keeps ``radius / 2`` from the bisector; a
    non-cooperative j (lost, landed) is a fixed obstacle and i keeps the whole ``radius``.
    extra: uncertainty [m] about j's position (a stale plan), taken wholly by i.
    tilt_rad: rotates the normal about the world z axis (counter-clockwise seen from above),
    which makes every pair pass on the right; both agents rotating the same way keeps their
    half-planes parallel and ``radius`` apart, so the separation still holds along the
    tilted normal.
    tie_break: normal to use when the two points coincide (a deterministic choice).
    """
    theta = np.asarray(theta, dtype=float)
    d = (x_j - x_i) / theta
    norm = float(np.linalg.norm(d))
    if norm < 1e-9:
        d = np.array([1.0, 0.0, 0.0]) if tie_break is None else np.asarray(tie_break, float)
        norm = float(np.linalg.norm(d))
    n = d / norm
    if tilt_rad:
        n = _rotate_z(n, tilt_rad)
    w = n / theta
    if cooperative:
        beta = float(w @ (0.5 * (x_i + x_j))) - 0.5 * radius - extra
    else:
        beta = float(w @ x_j) - radius - extra
    return HalfPlane(w=w, beta=beta, sample=sample)
