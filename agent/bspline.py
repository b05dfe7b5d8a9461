"""Clamped uniform B-splines: knots, basis matrices and derivative maps.

Everything here is computed once per planner and then reused: the basis at fixed sample
times never changes, and the derivative control points are a fixed linear map of the
position control points.

Shapes: a spline in R^3 with ``n`` control points has control points ``P`` of shape (n, 3);
a basis matrix ``B`` of shape (k, n) evaluates it at k times as ``B @ P`` (k, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np


def clamped_uniform_knots(degree: int, n_ctrl: int, horizon_s: float) -> np.ndarray:
    """Knot vector [s] of a clamped uniform spline on [0, horizon_s]: ``degree + 1``
    repeated knots at each end and ``n_ctrl - degree - 1`` equally spaced interior knots.
    Shape (n_ctrl + degree + 1,)."""
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    if n_ctrl < degree + 1:
        raise ValueError(f"n_ctrl must be >= degree + 1 = {degree + 1}, got {n_ctrl}")
    if not horizon_s > 0:
        raise ValueError(f"horizon_s must be > 0, got {horizon_s}")
    n_seg = n_ctrl - degree
    inner = np.linspace(0.0, horizon_s, n_seg + 1)
    return np.concatenate([np.zeros(degree), inner, np.full(degree, horizon_s)])


def basis_matrix(knots: np.ndarray, degree: int, ts: np.ndarray) -> np.ndarray:
    """Cox-de Boor basis values B[k, m] = B_{m,degree}(ts[k]), shape (len(ts), n_ctrl).

    Times are clamped to the knot span; the right end evaluates to the last control point.
    """
    knots = np.asarray(knots, dtype=float)
    ts = np.clip(np.atleast_1d(np.asarray(ts, dtype=float)), knots[0], knots[-1])
    n_ctrl = len(knots) - degree - 1
    # degree-0 basis: indicator of [t_m, t_{m+1}); the last non-empty span is closed.
    n0 = len(knots) - 1
    b = np.zeros((len(ts), n0))
    last = int(np.nonzero(knots[:-1] < knots[1:])[0][-1])
    for m in range(n0):
        lo, hi = knots[m], knots[m + 1]
        if lo < hi:
            inside = (ts >= lo) & ((ts < hi) | ((m == last) & (ts <= hi)))
            b[inside, m] = 1.0
    for p in range(1, degree + 1):
        nb = np.zeros((len(ts), n0 - p))
        for m in range(n0 - p):
            d1 = knots[m + p] - knots[m]
            d2 = knots[m + p + 1] - knots[m + 1]
            if d1 > 0:
                nb[:, m] += (ts - knots[m]) / d1 * b[:, m]
            if d2 > 0:
                nb[:, m] += (knots[m + p + 1] - ts) / d2 * b[:, m + 1]
        b = nb
    return b[:, :n_ctrl]


def derivative_map(knots: np.ndarray, degree: int) -> np.ndarray:
    """Matrix M, shape (n_ctrl - 1, n_ctrl), with Q = M @ P the control points of the
    derivative spline (degree - 1, knots ``knots[1:-1]``)."""
    n_ctrl = len(knots) - degree - 1
    m = np.zeros((n_ctrl - 1, n_ctrl))
    for i in range(n_ctrl - 1):
        c = degree / (knots[i + degree + 1] - knots[i + 1])
        m[i, i] = -c
        m[i, i + 1] = c
    return m


@dataclass(frozen=True)
class SplineBasis:
    """A clamped uniform spline layout with its derivative maps.

    ``degree`` p, ``n_ctrl`` control points, defined on [0, ``horizon_s``] seconds.
    """

    degree: int = 3
    n_ctrl: int = 6
    horizon_s: float = 3.0

    @cached_property
    def knots(self) -> np.ndarray:
        return clamped_uniform_knots(self.degree, self.n_ctrl, self.horizon_s)

    @cached_property
    def vel_map(self) -> np.ndarray:
        """(n_ctrl - 1, n_ctrl): velocity control points [m/s] from position ones [m]."""
        return derivative_map(self.knots, self.degree)

    @cached_property
    def acc_map(self) -> np.ndarray:
        """(n_ctrl - 2, n_ctrl): acceleration control points [m/s^2] from position ones."""
        if self.degree < 2:
            return np.zeros((0, self.n_ctrl))
        inner = derivative_map(self.knots[1:-1], self.degree - 1)
        return inner @ self.vel_map

    @property
    def segment_s(self) -> float:
        """Length [s] of one polynomial piece."""
        return self.horizon_s / (self.n_ctrl - self.degree)

    @cached_property
    def _poly(self) -> np.ndarray:
        """Per-segment polynomial coefficients of every basis function and its first two
        derivatives: shape (3, n_seg, degree + 1, n_ctrl); row k multiplies u**k, u the time
        since the segment's start. Fitted once per layout from Cox-de Boor at interior
        points (shared, read-only)."""
        return _layout_poly(self.degree, self.n_ctrl, self.horizon_s)[0]

    @cached_property
    def _poly_flat(self) -> np.ndarray:
        """:attr:`_poly` as (3, degree + 1, n_seg * n_ctrl): one matrix per derivative."""
        return _layout_poly(self.degree, self.n_ctrl, self.horizon_s)[1]

    def basis(self, ts: np.ndarray, deriv: int = 0) -> np.ndarray:
        """Basis of the ``deriv``-th derivative (0, 1 or 2) at times ``ts`` [s], shape
        (len(ts), n_ctrl), so that ``basis(ts, d) @ P`` is the d-th derivative of the spline
        at ``ts``. Times are clamped to [0, horizon_s]."""
        if deriv not in (0, 1, 2):
            raise ValueError(f"deriv must be 0, 1 or 2, got {deriv}")
        ts = np.asarray(ts, dtype=float).reshape(-1)
        k, p, n = len(ts), self.degree, self.n_ctrl
        if k == 1:  # one time: its piece and powers on Python floats, the same product
            return self._basis_at(float(ts[0]), deriv)
        n_seg, segment_s = n - p, self.segment_s
        ts = np.minimum(np.maximum(ts, 0.0), self.horizon_s)  # np.clip, without its overhead
        at = ts * (1.0 / segment_s)
        np.minimum(at, n_seg - 1.0, out=at)  # the last piece also holds its end
        seg = at.astype(np.intp)
        powers = np.empty((p + 1, k))  # u**0 .. u**p by rows (contiguous writes)
        powers[0] = 1.0
        u = np.subtract(ts, seg * segment_s, out=powers[1])
        for j in range(2, p + 1):
            np.multiply(powers[j - 1], u, out=powers[j])
        # every segment's polynomials at once (a few flops more), then each time's segment
        every = powers.T @ self._poly_flat[deriv]  # (k, n_seg * n)
        seg += self._row_starts(k)  # its row of every's (k * n_seg, n) view
        return every.reshape(k * n_seg, n).take(seg, axis=0)

    def _basis_at(self, t: float, deriv: int) -> np.ndarray:
        """:meth:`basis` at the one time ``t`` [s], shape (1, n_ctrl)."""
        p, n_seg = self.degree, self.n_ctrl - self.degree
        t = min(max(t, 0.0), self.horizon_s)
        seg = int(min(t * (1.0 / self.segment_s), n_seg - 1.0))
        u = t - seg * self.segment_s
        powers = [1.0, u]
        for _ in range(2, p + 1):
            powers.append(powers[-1] * u)
        # (1, p + 1) with the strides of :meth:`basis`'s powers.T: the same product
        every = np.array(powers)[:, None].T @ self._poly_flat[deriv]
        return every[:, seg * self.n_ctrl:(seg + 1) * self.n_ctrl]

    def _row_starts(self, k: int) -> np.ndarray:
        """0, n_seg, 2 n_seg, ... (k,): the first row of each of ``k`` times in
        :meth:`basis`'s (k * n_seg, n_ctrl) view (kept per k, read-only)."""
        starts = self._starts.get(k)
        if starts is None:
            starts = np.arange(0, k * (self.n_ctrl - self.degree), self.n_ctrl - self.degree)
            starts.flags.writeable = False
            if len(self._starts) < 64:
                self._starts[k] = starts
        return starts

    @cached_property
    def _starts(self) -> dict[int, np.ndarray]:
        return {}

    @cached_property
    def _exponents(self) -> np.ndarray:
        """0., 1., ..., degree (read-only)."""
        out = np.arange(self.degree + 1, dtype=float)
        out.flags.writeable = False
        return out

    def evaluate(self, ctrl: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [m], velocity [m/s], acceleration [m/s^2] at time ``t`` [s] from the
        spline start; t is clamped to [0, horizon_s] (beyond the end: the end point, at rest
        only if the plan ends at rest). Each shape (3,)."""
        tt = min(max(float(t), 0.0), self.horizon_s)
        seg = min(int(tt * (1.0 / self.segment_s)), self.n_ctrl - self.degree - 1)
        u = tt - seg * self.segment_s
        powers = u ** self._exponents
        rows = powers @ self._poly[:, seg]  # (3, n_ctrl): position, velocity, acceleration
        p, v, a = (row.copy() for row in rows @ np.asarray(ctrl, dtype=float))
        if t > self.horizon_s:
            # past the horizon the plan holds its end point
            v = np.zeros(3)
            a = np.zeros(3)
        return p, v, a

    def evaluate_many(self, ctrls: np.ndarray, ts: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`evaluate` for many splines at once: ``ctrls`` shape (n, n_ctrl, 3), ``ts``
        [s] shape (n,) each from its own spline's start. Returns position, velocity and
        acceleration, each shape (n, 3); past the horizon each holds its end point at rest."""
        ts = np.asarray(ts, dtype=float)
        ctrls = np.asarray(ctrls, dtype=float)
        out = [np.einsum("kn,knj->kj", self.basis(ts, d), ctrls) for d in (0, 1, 2)]
        past = ts > self.horizon_s
        out[1][past] = 0.0
        out[2][past] = 0.0
        return out[0], out[1], out[2]

    def check(self) -> None:
        """Raise ValueError unless this layout's basis can be built: a valid degree, n_ctrl
        and horizon, and pieces whose fit stays inside the floats. A piece of ``dt`` seconds
        is fitted on the powers u**k (k <= degree) of times u < dt, with coefficients of
        about dt**-k: both are kept within 2**±900, inside the float range with a margin,
        so a horizon so short that they underflow, or divide by zero, fails here and not at
        the first evaluation. Cheap: the basis itself is still fitted on first use."""
        if not 0.0 < self.horizon_s < math.inf:
            raise ValueError(f"horizon_s must be finite and > 0, got {self.horizon_s}")
        self.knots  # noqa: B018 - validates degree and n_ctrl
        dt = self.segment_s
        if not (dt > 0.0 and abs(self.degree * math.log2(dt)) <= 900):
            raise ValueError(f"no spline basis for degree {self.degree} over pieces of "
                             f"{dt:g} s: their powers leave the float range")

    def segment_of(self, t: float) -> int:
        """Index of the polynomial piece that contains time ``t`` [s]."""
        n_seg = self.n_ctrl - self.degree
        return min(max(int(t / self.segment_s), 0), n_seg - 1)


@lru_cache(maxsize=64)
def _layout_poly(degree: int, n_ctrl: int, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """:attr:`SplineBasis._poly` and :attr:`SplineBasis._poly_flat` of a layout, both
    read-only: every spline of that layout (each planner, each neighbour table's block)
    shares them."""
    knots = clamped_uniform_knots(degree, n_ctrl, horizon_s)
    p, n_seg = degree, n_ctrl - degree
    dt = horizon_s / n_seg
    u = (np.arange(p + 1) + 0.5) / (p + 1) * dt
    vander = np.vander(u, p + 1, increasing=True)  # (p+1, p+1)
    out = np.zeros((3, n_seg, p + 1, n_ctrl))
    for s in range(n_seg):
        vals = basis_matrix(knots, p, s * dt + u)  # (p+1, n_ctrl)
        c = np.linalg.solve(vander, vals)
        out[0, s] = c
        for d in (1, 2):
            prev = out[d - 1, s]
            der = np.zeros_like(prev)
            der[:-1] = prev[1:] * np.arange(1, p + 1)[:, None]
            out[d, s] = der
    flat = np.ascontiguousarray(out.transpose(0, 2, 1, 3).reshape(3, p + 1, n_seg * n_ctrl))
    out.flags.writeable = False
    flat.flags.writeable = False
    return out, flat
