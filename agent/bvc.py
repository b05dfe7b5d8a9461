"""Buffered Voronoi half-planes between predicted trajectories (paper eqs. 15-22).

A half-plane is ``w @ x <= beta`` on a position x [m] (world frame). With the ellipsoidal
scaling Theta (diagonal, shape (3,)), distances are measured as ||(x_i - x_j) / theta||.

The planner's hot path is :func:`select_constraints`: the distances to every neighbour in one
numpy expression, then for each constrained neighbour the entry into its conflict
(:func:`_entry`) and the face there (:func:`_face`, with the right-hand rule's tilt) on
Python floats, which at a handful of 3-vectors is faster than numpy.
:func:`first_conflict` and :func:`buffered_half_plane` are the same computations for one
pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HalfPlane:
    """``w @ x <= beta``; ``w`` shape (3,); ``sample`` is the index of the first predicted
    conflict that produced it."""

    w: np.ndarray
    beta: float
    sample: int


def scaled_distances(p_i: np.ndarray, p_j: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """||(p_i[s] - p_j[s]) / theta|| for each sample s; inputs (k, 3), output (k,)."""
    d = (p_i - p_j) / theta
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def _ranked_neighbours(
    own: np.ndarray, preds: np.ndarray, extra: np.ndarray, *, detect_radius: float,
    guard_radius: float, theta: np.ndarray, max_count: int, guard_at_current: bool,
) -> tuple[list[tuple[int, int]], list[float]]:
    """The neighbours :func:`select_constraints` constrains, in its order: (key, index) with
    key = the face's sample for a conflict, n_samples + that sample for a guarded neighbour
    (at most ``max_count``); and the conflict radii (K,) [m, scaled]."""
    n_s = own.shape[0]
    d = preds - own
    if theta[0] != 1.0 or theta[1] != 1.0 or theta[2] != 1.0:
        d = d / theta
    rows = np.einsum("ksd,ksd->ks", d, d).tolist()  # (K, S) squared distances
    # on Python floats from here: at a handful of neighbours and a first conflict within
    # the first samples, a scan of each row is faster than numpy's reductions
    rad_l = (detect_radius + extra).tolist()
    keys: list[tuple[int, int]] = []
    guarded: list[int] = []  # the neighbours not in conflict
    for j, (row, r) in enumerate(zip(rows, rad_l, strict=True)):
        r2 = r * r
        for s, v in enumerate(row):
            if v < r2:
                keys.append((s, j))
                break
        else:
            guarded.append(j)
    if guarded:
        guard_l = (guard_radius + extra).tolist()
        for j in guarded:
            row, gr = rows[j], guard_l[j]
            closest = min(row)
            if closest < gr * gr:
                keys.append((n_s + (0 if guard_at_current else row.index(closest)), j))
    keys.sort()
    return keys[:max_count], rad_l


Vec = tuple[float, float, float]


def _entry(a: Vec, b: Vec, c: Vec, e: Vec, theta: Vec, radius: float) -> float:
    """Where between two samples a pair enters the conflict radius: the fraction f in [0, 1]
    with ||(c + f (e - c)) - (a + f (b - a))|| / theta = ``radius`` [m, scaled] (a, b: i's
    positions at the two samples; c, e: the neighbour's), 1.0 when it does not. The
    sampled positions alone would miss the approach direction when two fast agents jump
    from well apart to already crossed between two samples; the entry keeps the side each
    came from."""
    tx, ty, tz = theta
    d0x, d0y, d0z = (c[0] - a[0]) / tx, (c[1] - a[1]) / ty, (c[2] - a[2]) / tz
    e1, e2, e3 = (e[0] - b[0]) / tx - d0x, (e[1] - b[1]) / ty - d0y, (e[2] - b[2]) / tz - d0z
    qa = e1 * e1 + e2 * e2 + e3 * e3
    qb = 2.0 * (d0x * e1 + d0y * e2 + d0z * e3)
    qc = d0x * d0x + d0y * d0y + d0z * d0z - radius * radius
    disc = qb * qb - 4.0 * qa * qc
    if qa > 1e-12 and disc >= 0.0:
        return min(max((-qb - math.sqrt(disc)) / (2.0 * qa), 0.0), 1.0)
    return 1.0


def _face(a: Vec, b: Vec, c: Vec, e: Vec, f: float, theta: Vec, cos_tilt: float,
          sin_tilt: float, radius: float, cooperative: bool, extra: float) -> tuple[Vec, float]:
    """Agent i's side ``w @ x <= beta`` of the buffered Voronoi face between x_i = a + f (b -
    a) and x_j = c + f (e - c) [m] (:func:`_between`; a = b, c = e for two points):
    cooperative, j also keeps clear, so each keeps ``radius / 2`` from the bisector; else j
    is a fixed obstacle (lost, landed) and i keeps the whole ``radius``; ``extra``: the
    uncertainty [m] about j (a stale plan), taken wholly by i. Both agents turning their
    normals by the same tilt keeps the pair's half-planes parallel and ``radius`` apart, so
    the separation holds along the tilted normal."""
    tx, ty, tz = theta
    ax, ay, az = a
    cx, cy, cz = c
    xix, xiy, xiz = ax + f * (b[0] - ax), ay + f * (b[1] - ay), az + f * (b[2] - az)
    xjx, xjy, xjz = cx + f * (e[0] - cx), cy + f * (e[1] - cy), cz + f * (e[2] - cz)
    dx, dy, dz = (xjx - xix) / tx, (xjy - xiy) / ty, (xjz - xiz) / tz
    # the unit normal along d, turned about world +z by the tilt (counter-clockwise seen
    # from above: the right-hand rule, which makes every pair pass on the right); +x for
    # coincident points (a deterministic choice)
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if norm < 1e-9:
        nx, ny, nz = 1.0, 0.0, 0.0
    else:
        nx, ny, nz = dx / norm, dy / norm, dz / norm
    wx = (cos_tilt * nx - sin_tilt * ny) / tx
    wy = (sin_tilt * nx + cos_tilt * ny) / ty
    wz = nz / tz
    if cooperative:
        beta = 0.5 * (wx * (xix + xjx) + wy * (xiy + xjy) + wz * (xiz + xjz)) - 0.5 * radius
    else:
        beta = wx * xjx + wy * xjy + wz * xjz - radius
    return (wx, wy, wz), beta - extra


def _between(a: Vec, b: Vec, f: float) -> Vec:
    """a + f (b - a)."""
    return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])


def select_constraints(
    own: np.ndarray, preds: np.ndarray, extra: np.ndarray, cooperative: np.ndarray, *,
    detect_radius: float, guard_radius: float, r_plan: float, theta: np.ndarray,
    tilt_rad: float, max_count: int, guard_at_current: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which neighbours to constrain and with which half-planes (the planner's hot path).

    own (S, 3) [m]: i's prediction; preds (K, S, 3) [m]: the neighbours'; extra (K,) [m]:
    their uncertainty; cooperative (K,) bool. A neighbour is constrained when its prediction
    comes closer than ``detect_radius + extra`` (a conflict: the face at the entry into that
    radius), or, not on a collision course, passes within ``guard_radius + extra`` (the face
    at the closest predicted approach, so that no new plan can cut in between two replans;
    with ``guard_at_current``, the face between the current positions instead: slower, but
    never infeasible at rest, which dense swarms need). Conflicts come first, earliest first.
    Returns the selected indices (k,), their first samples (k,), w (k, 3) and beta (k,).
    """
    n_s = own.shape[0]
    keys, rad_l = _ranked_neighbours(own, preds, extra, detect_radius=detect_radius,
                                     guard_radius=guard_radius, theta=theta,
                                     max_count=max_count, guard_at_current=guard_at_current)
    if not keys:
        empty = np.zeros(0, dtype=int)
        return empty, empty, np.zeros((0, 3)), np.zeros(0)
    th = tuple(theta.tolist())
    ct, st = math.cos(tilt_rad), math.sin(tilt_rad)
    own_l = own.tolist()
    extra_l, coop_l = extra.tolist(), cooperative.tolist()
    ws: list[float] = []  # the normals' entries, neighbour by neighbour
    betas, sel, firsts = [], [], []
    for key, j in keys:
        s1 = key % n_s
        s0 = s1 - 1 if s1 > 0 else 0
        a, b = own_l[s0], own_l[s1]
        pair = preds[j, s0 : s1 + 1].tolist()  # the neighbour at the two samples
        c, e = pair[0], pair[-1]
        f = _entry(a, b, c, e, th, rad_l[j]) if key < n_s and s1 > 0 else 1.0
        w, beta = _face(a, b, c, e, f, th, ct, st, r_plan, coop_l[j], extra_l[j])
        ws += w
        betas.append(beta)
        sel.append(j)
        firsts.append(s1)
    return (np.array(sel, dtype=int), np.array(firsts, dtype=int),
            np.array(ws).reshape(len(sel), 3), np.array(betas))


def first_conflict(
    p_i: np.ndarray, p_j: np.ndarray, radius: float, theta: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray] | None:
    """Where two predictions, sampled at the same times (S, 3), first come closer than
    ``radius`` [m, scaled]: (first sample inside, x_i, x_j at the entry, see
    :func:`_entry`), or None if they never do within the horizon."""
    close = np.nonzero(scaled_distances(p_i, p_j, theta) < radius)[0]
    if not len(close):
        return None
    s1 = int(close[0])
    s0 = max(s1 - 1, 0)
    a, b, c, e = p_i[s0].tolist(), p_i[s1].tolist(), p_j[s0].tolist(), p_j[s1].tolist()
    th = tuple(np.asarray(theta, float).tolist())
    f = _entry(a, b, c, e, th, radius) if s1 > 0 else 1.0
    return s1, np.array(_between(a, b, f)), np.array(_between(c, e, f))


def buffered_half_plane(
    x_i: np.ndarray, x_j: np.ndarray, radius: float, theta: np.ndarray, *,
    cooperative: bool = True, extra: float = 0.0, tilt_rad: float = 0.0, sample: int = 0,
) -> HalfPlane:
    """Agent i's side of the buffered Voronoi face with one neighbour (see :func:`_face`):
    x_i, x_j (3,) [m]; ``tilt_rad`` turns the normal about world +z."""
    xi = tuple(np.asarray(x_i, float).tolist())
    xj = tuple(np.asarray(x_j, float).tolist())
    w, beta = _face(xi, xi, xj, xj, 1.0, tuple(np.asarray(theta, float).tolist()),
                    math.cos(tilt_rad), math.sin(tilt_rad), radius, cooperative, extra)
    return HalfPlane(w=np.array(w), beta=beta, sample=sample)
