"""Buffered Voronoi half-planes between predicted trajectories (paper eqs. 15-22).

A half-plane is ``w @ x <= beta`` on a position x [m] (world frame). With the ellipsoidal
scaling Theta (diagonal, shape (3,)), distances are measured as ||(x_i - x_j) / theta||.

The vectorized functions (:func:`conflict_entries`, :func:`half_planes`) serve the planner's
hot path; :func:`first_conflict` and :func:`buffered_half_plane` are the same computations
for one pair.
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


def conflict_entries(
    own: np.ndarray, preds: np.ndarray, first: np.ndarray, radius: np.ndarray,
    theta: np.ndarray, in_conflict: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions of i and of each neighbour at the *entry* into the conflict radius.

    own (S, 3): i's prediction; preds (K, S, 3): the neighbours'; first (K,): index of the
    first sample inside ``radius`` (K,) for each. The entry is interpolated linearly between
    samples first - 1 and first: the sampled positions alone would miss the approach
    direction when two fast agents jump from well apart to already crossed between two
    samples; the entry keeps the side each came from. Where ``in_conflict`` is False the
    sample ``first`` itself is returned. Returns x_i (K, 3), x_j (K, 3).
    """
    kk = np.arange(len(first))
    s0 = np.maximum(first - 1, 0)
    pi0, pi1 = own[s0], own[first]
    pj0, pj1 = preds[kk, s0], preds[kk, first]
    d0 = (pj0 - pi0) / theta
    e = (pj1 - pi1) / theta - d0
    qa = np.einsum("kd,kd->k", e, e)
    qb = 2.0 * np.einsum("kd,kd->k", d0, e)
    qc = np.einsum("kd,kd->k", d0, d0) - radius * radius
    disc = qb * qb - 4.0 * qa * qc
    ok = (qa > 1e-12) & (disc >= 0.0) & (first > 0)
    if in_conflict is not None:
        ok &= in_conflict
    root = (-qb - np.sqrt(np.maximum(disc, 0.0))) / np.where(ok, 2.0 * qa, 1.0)
    a = np.where(ok, np.clip(root, 0.0, 1.0), 1.0)[:, None]
    return pi0 + a * (pi1 - pi0), pj0 + a * (pj1 - pj0)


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
    dist2 = np.einsum("ksd,ksd->ks", d, d)  # (K, S)
    rad = detect_radius + extra
    close = dist2 < (rad * rad)[:, None]
    firsts = close.argmax(axis=1).tolist()
    conflicts = close.any(axis=1).tolist()
    rad_l = rad.tolist()
    if all(conflicts):  # the usual case: only neighbours in conflict are at hand
        keys = sorted(zip(firsts, range(len(firsts)), strict=True))
        return keys[:max_count], rad_l
    closest = dist2.min(axis=1).tolist()
    at = [0] * len(firsts) if guard_at_current else dist2.argmin(axis=1).tolist()
    keys = []
    for j, gr in enumerate((guard_radius + extra).tolist()):
        if conflicts[j]:
            keys.append((firsts[j], j))
        elif closest[j] < gr * gr:
            keys.append((n_s + at[j], j))
    keys.sort()
    return keys[:max_count], rad_l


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

    The distance matrix is one numpy expression; the per-neighbour geometry (a handful of
    3-vectors) runs on Python floats, which is several times faster than numpy at this size.
    The result equals :func:`conflict_entries` followed by :func:`half_planes`.
    """
    n_s = own.shape[0]
    keys, rad_l = _ranked_neighbours(own, preds, extra, detect_radius=detect_radius,
                                   guard_radius=guard_radius, theta=theta,
                                   max_count=max_count, guard_at_current=guard_at_current)
    if not keys:
        empty = np.zeros(0, dtype=int)
        return empty, empty, np.zeros((0, 3)), np.zeros(0)
    tx, ty, tz = theta.tolist()
    ct, st = math.cos(tilt_rad), math.sin(tilt_rad)
    own_l = own.tolist()
    extra_l, coop_l = extra.tolist(), cooperative.tolist()
    half = 0.5 * r_plan
    ws, betas, sel, firsts = [], [], [], []
    for key, j in keys:
        s1 = key % n_s
        s0 = s1 - 1 if s1 > 0 else 0
        ax, ay, az = own_l[s0]
        bx, by, bz = own_l[s1]
        cx, cy, cz = preds[j, s0].tolist()
        ex, ey, ez = preds[j, s1].tolist()
        a = 1.0
        if key < n_s and s1 > 0:
            # entry into the radius between samples s0 and s1: |d0 + a e| = r
            d0x, d0y, d0z = (cx - ax) / tx, (cy - ay) / ty, (cz - az) / tz
            e1, e2, e3 = (ex - bx) / tx - d0x, (ey - by) / ty - d0y, (ez - bz) / tz - d0z
            qa = e1 * e1 + e2 * e2 + e3 * e3
            qb = 2.0 * (d0x * e1 + d0y * e2 + d0z * e3)
            r = rad_l[j]
            qc = d0x * d0x + d0y * d0y + d0z * d0z - r * r
            disc = qb * qb - 4.0 * qa * qc
            if qa > 1e-12 and disc >= 0.0:
                a = min(max((-qb - math.sqrt(disc)) / (2.0 * qa), 0.0), 1.0)
        xix, xiy, xiz = ax + a * (bx - ax), ay + a * (by - ay), az + a * (bz - az)
        xjx, xjy, xjz = cx + a * (ex - cx), cy + a * (ey - cy), cz + a * (ez - cz)
        nx, ny, nz = (xjx - xix) / tx, (xjy - xiy) / ty, (xjz - xiz) / tz
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm < 1e-9:
            nx, ny, nz = 1.0, 0.0, 0.0
        else:
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        nx, ny = ct * nx - st * ny, st * nx + ct * ny
        wx, wy, wz = nx / tx, ny / ty, nz / tz
        if coop_l[j]:
            beta = 0.5 * (wx * (xix + xjx) + wy * (xiy + xjy) + wz * (xiz + xjz)) - half
        else:
            beta = wx * xjx + wy * xjy + wz * xjz - r_plan
        ws.append((wx, wy, wz))
        betas.append(beta - extra_l[j])
        sel.append(j)
        firsts.append(s1)
    return (np.array(sel, dtype=int), np.array(firsts, dtype=int), np.array(ws),
            np.array(betas))


def first_conflict(
    p_i: np.ndarray, p_j: np.ndarray, radius: float, theta: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray] | None:
    """Where two predictions, sampled at the same times (S, 3), first come closer than
    ``radius`` [m, scaled]: (first sample inside, x_i, x_j at the entry), or None if they
    never do within the horizon. See :func:`conflict_entries`."""
    close = np.nonzero(scaled_distances(p_i, p_j, theta) < radius)[0]
    if not len(close):
        return None
    s = np.array([int(close[0])])
    x_i, x_j = conflict_entries(p_i, p_j[None], s, np.array([radius]), theta)
    return int(s[0]), x_i[0], x_j[0]


def half_planes(
    x_i: np.ndarray, x_j: np.ndarray, radius: float, theta: np.ndarray, *,
    cooperative: np.ndarray, extra: np.ndarray, tilt_rad: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Agent i's sides of the buffered Voronoi faces with K neighbours.

    x_i, x_j (K, 3): the pairs of positions; cooperative (K,) bool: j also keeps clear, so
    each keeps ``radius / 2`` from the bisector, else j is a fixed obstacle (lost, landed) and
    i keeps the whole ``radius``; extra (K,): uncertainty [m] about j (a stale plan), taken
    wholly by i. ``tilt_rad`` rotates every normal about world +z (counter-clockwise seen
    from above), which makes every pair pass on the right; both agents rotating by the same
    angle keeps the pair's half-planes parallel and ``radius`` apart, so the separation holds
    along the tilted normal. Coincident points get the normal +x (a deterministic choice).
    Returns w (K, 3) and beta (K,).
    """
    d = (x_j - x_i) / theta
    norm = np.sqrt(np.einsum("kd,kd->k", d, d))
    tiny = norm < 1e-9
    d = np.where(tiny[:, None], np.array([1.0, 0.0, 0.0]), d)
    n = d / np.where(tiny, 1.0, norm)[:, None]
    if tilt_rad:
        c, s = np.cos(tilt_rad), np.sin(tilt_rad)
        n = np.stack([c * n[:, 0] - s * n[:, 1], s * n[:, 0] + c * n[:, 1], n[:, 2]], axis=1)
    w = n / theta
    mid = np.einsum("kd,kd->k", w, 0.5 * (x_i + x_j)) - 0.5 * radius
    obstacle = np.einsum("kd,kd->k", w, x_j) - radius
    beta = np.where(cooperative, mid, obstacle) - extra
    return w, beta


def buffered_half_plane(
    x_i: np.ndarray, x_j: np.ndarray, radius: float, theta: np.ndarray, *,
    cooperative: bool = True, extra: float = 0.0, tilt_rad: float = 0.0, sample: int = 0,
) -> HalfPlane:
    """One pair's :func:`half_planes`."""
    w, beta = half_planes(np.atleast_2d(x_i), np.atleast_2d(x_j), radius, np.asarray(theta, float),
                          cooperative=np.array([cooperative]), extra=np.array([extra]),
                          tilt_rad=tilt_rad)
    return HalfPlane(w=w[0], beta=float(beta[0]), sample=sample)
