"""The planner's quadratic program: its matrices, the per-period refills, and the templates of
its structure per number of conflicts.

Variables x, shape (3 n_free + k,): the decision variables y of
:class:`agent.plan_layout.PlanLayout` per axis (x, then y, then z; n_free each) [m], then one
slack per constrained neighbour, in units of :data:`SLACK_UNIT` m. Constraints
``A x + s = b``, s >= 0 (no equality rows), in this order:

- the position box on the free points: ``+y <= ub``, ``-y <= -lb`` (6 n_free rows);
- the velocity and acceleration control points within +-v_max, +-a_max (convex hull);
- per constrained neighbour j and free point: ``w_j . P - SLACK_UNIT eps_j <= beta_j``
  (k n_free rows; agent.bvc's half-planes), then ``-eps_j <= 0`` (k rows);
- the commitment (:mod:`agent.commitment`): its rows are b's tail.

Objective ``0.5 x'P x + q'x``, all scaled by :data:`COST_SCALE`: tracking of the target at the
samples, acceleration, and the velocity's distance from a cruise along the straight line to
the target (:meth:`QpProblem.cruise_velocity`) per axis, ``eta eps^2 + eta_linear eps`` on the
slacks [eps in m].

The sparsity structure for k conflicts (a :class:`QpTemplate`) is built once per
configuration and k and kept by a :class:`QpTemplates`, with each solver's own form of it
(DAQP's dense one: :mod:`agent.qp_daqp`); each planner makes its own solvers from them
(:class:`agent.qp_structure.QpStructure`), and each period only q, A's data and b are refilled
in place (:class:`QpProblem`).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar, cast

import clarabel
import numpy as np
from scipy import sparse

from agent.plan_layout import PlanLayout
from agent.planner_config import PlannerConfig, PlannerError

if TYPE_CHECKING:
    from agent.qp_structure import QpStructure

T = TypeVar("T")

COST_SCALE = 1e-3  # the objective is scaled by this before a solver sees it: for Clarabel with
# equilibration off, the raw weights cost extra interior-point iterations; scaling changes
# no minimizer
SLACK_UNIT = 0.01  # the slack variables' unit [m]: in metres, with the 1e6 linear weight, the
# slack columns dwarf the rest and Clarabel needs more iterations to the same optimum
TEMPLATE_MIN_K = 8  # the smallest template built row by row; fewer conflicts are cut from it
OFF = 1e6  # a right-hand side [m] no row reaches: the row is off
SOLVED = frozenset(("Solved", "AlmostSolved"))  # the statuses of a usable solution (Clarabel's
# names, which agent.qp_daqp maps DAQP's exit flags onto)


class SolverError(PlannerError):
    """The QP was not solved; ``status`` is the solver's status name."""

    def __init__(self, status: str, message: str = "") -> None:
        super().__init__(message or f"QP not solved: {status}")
        self.status = status


class QpTemplate(NamedTuple):
    """The QP's fixed parts for k constrained neighbours."""

    a_data: np.ndarray  # A's constant nonzeros in CSC order (neighbour coefficients: 1.0)
    a: sparse.csc_matrix  # A, shape (m, 3 n_free + k): the pattern
    p: sparse.csc_matrix  # P, the constant Hessian: upper triangle
    cones: list[Any]  # one nonnegative cone of dimension m
    nb_entries: np.ndarray  # (k, n_free, 3): index into a_data of each neighbour row's w
    b: np.ndarray  # (m,) b's constant part (the position box; the rest is refilled)


class QpProblem:
    """The QP's constant matrices for one configuration, and the refills of q, A's data and
    b that each period makes from the measured state, the target and the half-planes."""

    def __init__(self, config: PlannerConfig, layout: PlanLayout,
                 commit_rows: np.ndarray) -> None:
        """``commit_rows`` (n, n_free): the commitment's rows on the decision variables
        (:attr:`agent.commitment.Commitment.rows_free`)."""
        self.config = cfg = config
        self.n_free = layout.n_free
        self.lb = np.asarray(cfg.bounds_min, dtype=float)
        self.ub = np.asarray(cfg.bounds_max, dtype=float)
        self.commit_rows = commit_rows
        self._cost(layout)
        self._limits(layout)
        # first control point that shapes the trajectory from each sample on
        self.segment_first_point = np.array(
            [layout.basis.segment_of(t) for t in layout.sample_times], dtype=int)
        self.all_points_shape_all = bool(np.all(self.segment_first_point <= layout.n_fixed))

    def _cost(self, layout: PlanLayout) -> None:
        """Cost per axis a: 0.5 y'H_a y + (G_a @ Pfix_a + g_a * target_a)' y."""
        cfg = self.config
        ts = layout.sample_times
        weights = np.ones(cfg.n_samples)
        weights[-1] += cfg.terminal_weight
        bf, bx = layout.split(layout.basis.basis(ts[1:]))  # positions at s = 1..Np
        vf, vx = layout.split(layout.basis.basis(ts[1:], 1))  # velocities at s = 1..Np
        af, ax = layout.split(layout.basis.basis(ts, 2))  # accelerations at s = 0..Np
        cw = cfg.cruise_weight
        self.hess: list[np.ndarray] = []  # (n_free, n_free) per axis, unscaled
        g_fix, g_goal = [], []
        for a in range(3):
            qa, ra = cfg.q[a], cfg.r[a]
            self.hess.append(2.0 * (qa * bf.T @ (weights[:, None] * bf) + ra * af.T @ af
                                    + cw * vf.T @ vf))
            g_fix.append(2.0 * (qa * bf.T @ (weights[:, None] * bx) + ra * af.T @ ax
                                + cw * vf.T @ vx))
            g_goal.append(-2.0 * qa * bf.T @ weights)
        self.g_fix = COST_SCALE * np.stack(g_fix)  # (3, n_free, n_fixed)
        self.g_goal = COST_SCALE * np.stack(g_goal)  # (3, n_free)
        # q's entries on y as one map of (pinned points, row by row; target): q_y = cost_map z
        n_fixed = self.g_fix.shape[2]
        cost_map = np.zeros((3, self.n_free, n_fixed + 1, 3))
        for a in range(3):
            cost_map[a, :, :n_fixed, a] = self.g_fix[a]
            cost_map[a, :, n_fixed, a] = self.g_goal[a]
        # ... and the cruise term's share (:meth:`cruise_share`), added entry by entry
        self.cost_map = np.hstack([cost_map.reshape(3 * self.n_free, 3 * (n_fixed + 1)),
                                   np.eye(3 * self.n_free)])
        self.g_cruise = -2.0 * COST_SCALE * cw * vf.T  # (n_free, Np): times v_cruise (Np, 3)
        self.cruise_t = np.asarray(ts[1:], dtype=float)  # the samples' times [s]
        self._g_cruise_rows = self.g_cruise.tolist()  # the cruise term on Python floats
        self._g_cruise_sums = self.g_cruise.sum(axis=1).tolist()
        self._cruise_ts = self.cruise_t.tolist()
        self._no_cruise = [0.0] * (3 * self.n_free)

    def _cruise(self, start: list[float], target: list[float]
                ) -> tuple[tuple[float, float, float], float, list[float] | None] | None:
        """The cruise of :meth:`cruise_velocity`: the unit direction from ``start`` to
        ``target`` [m] (3 floats each), the cruise speed [m/s] and the speed at each sample
        (None when it is the cruise speed at every sample); None at the target."""
        cfg = self.config
        dx, dy, dz = target[0] - start[0], target[1] - start[1], target[2] - start[2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dist < 1e-9:
            return None
        u = (dx / dist, dy / dist, dz / dist)
        cruise = math.inf  # the fastest speed along u within the per-axis v_max
        for vm, ua in zip(cfg.v_max, u, strict=True):
            if abs(ua) > 1e-9:
                cruise = min(cruise, vm / abs(ua))
        cruise *= cfg.cruise_fraction
        decel = cfg.cruise_decel
        v0 = min(cruise, math.sqrt(2.0 * decel * dist))  # the run's speed until it brakes
        t_brake = (dist - v0 * v0 / (2.0 * decel)) / v0  # when the braking begins [s]
        ts = self._cruise_ts
        if v0 == cruise and ts[-1] <= t_brake:
            return u, cruise, None
        return u, cruise, [min(max(v0 - decel * (t - t_brake), 0.0), v0) for t in ts]

    def cruise_velocity(self, start: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The velocity the cruise term pulls each sample towards (Np, 3) [m/s]: along the
        straight line from ``start`` to ``target`` [m], the speed of one run over that
        distance from the plan's start: at ``cruise_fraction`` of the fastest speed the
        per-axis v_max allows along the line (or, for a distance too short to reach it, the
        braking speed there) until braking at ``cruise_decel`` brings it to rest at the
        target."""
        cruise = self._cruise(np.asarray(start, dtype=float).tolist(),
                              np.asarray(target, dtype=float).tolist())
        if cruise is None:
            return np.zeros((len(self.cruise_t), 3))
        u, speed, speeds = cruise
        along = np.full(len(self.cruise_t), speed) if speeds is None else np.array(speeds)
        return along[:, None] * np.array(u)[None, :]

    def cruise_share(self, start: list[float], target: list[float]) -> list[float]:
        """The cruise term's entries of q on y (3 n_free,), axis by axis, for ``start`` and
        ``target`` [m] (3 floats each): G_cruise times :meth:`cruise_velocity`, on Python
        floats (faster at this size than numpy)."""
        cruise = self._cruise(start, target)
        if cruise is None:
            return self._no_cruise
        u, speed, speeds = cruise
        if speeds is None:
            gs = [speed * g for g in self._g_cruise_sums]
        else:
            gs = [sum(map(operator.mul, row, speeds)) for row in self._g_cruise_rows]
        return [ua * g for ua in u for g in gs]

    def _limits(self, layout: PlanLayout) -> None:
        """Dynamic limits on the control points (convex hull): the rows of the velocity and
        acceleration maps that touch the free points, both blocks together, per axis."""
        cfg = self.config
        vm_y, vm_x = layout.split(layout.basis.vel_map)
        am_y, am_x = layout.split(layout.basis.acc_map)
        vel_rows = [i for i in range(vm_y.shape[0]) if np.any(np.abs(vm_y[i]) > 1e-12)]
        acc_rows = [i for i in range(am_y.shape[0]) if np.any(np.abs(am_y[i]) > 1e-12)]
        self.dyn_f = np.vstack([vm_y[vel_rows], am_y[acc_rows]])  # (rows, n_free)
        self.dyn_x = np.vstack([vm_x[vel_rows], am_x[acc_rows]])  # (rows, n_fixed)
        self.dyn_lim = np.concatenate([
            np.repeat(np.asarray(cfg.v_max, dtype=float)[:, None], len(vel_rows), axis=1),
            np.repeat(np.asarray(cfg.a_max, dtype=float)[:, None], len(acc_rows), axis=1)],
            axis=1)  # (3, rows) [m/s, m/s^2]
        # b's dynamic rows as a map of the pinned points (row by row) and the limits:
        # rows (axis, row, sign), the '+' row's bound lim - M_fix P, the '-' row's lim + M_fix P
        rows, n_fixed = self.dyn_x.shape
        limits_map = np.zeros((3, rows, 2, n_fixed, 3))
        for a in range(3):
            limits_map[a, :, 0, :, a] = -self.dyn_x
            limits_map[a, :, 1, :, a] = self.dyn_x
        self.limits_map = limits_map.reshape(6 * rows, 3 * n_fixed)
        self.limits_const = np.repeat(self.dyn_lim.ravel(), 2)

    @property
    def n_box_rows(self) -> int:
        """Rows of the position box and the dynamic limits; the neighbours' rows follow."""
        return 6 * (self.n_free + self.dyn_f.shape[0])

    def fill_slack_cost(self, st: QpStructure) -> None:
        """q's slack entries, which no period changes: fill once per structure."""
        st.q[3 * self.n_free :] = self.config.eta_linear * COST_SCALE * SLACK_UNIT

    def fill_cost(self, st: QpStructure, fixed: np.ndarray, target: np.ndarray) -> None:
        """q's entries on y for the pinned points ``fixed`` (n_fixed, 3) [m] and ``target``
        (3,) [m] (the slacks' are :meth:`fill_slack_cost`'s)."""
        pins, goal = fixed.ravel().tolist(), target.tolist()
        share = (self.cruise_share(pins[:3], goal) if self.config.cruise_weight
                 else self._no_cruise)
        np.matmul(self.cost_map, np.array(pins + goal + share), out=st.q[: 3 * self.n_free])

    def fill_limits(self, st: QpStructure, fixed: np.ndarray) -> None:
        """b's dynamic rows: ``+-(M_free y) <= limit -+ M_fix P_fixed``."""
        r = 6 * self.n_free
        rows = st.b[r : r + self.limits_const.size]
        np.matmul(self.limits_map, fixed.ravel(), out=rows)
        rows += self.limits_const

    def fill_neighbours(self, st: QpStructure, w: np.ndarray, beta: np.ndarray,
                        first: np.ndarray) -> None:
        """The k half-planes ``w`` (k, 3), ``beta`` (k,) [m] on the free points that shape
        the trajectory from each conflict's first sample ``first`` (k,) on (for 6 control
        points, degree 3 and two pinned points: all free points). The slacks' rows
        ``-eps_j <= 0`` keep the template's b."""
        nf, k, b = self.n_free, len(beta), st.b
        r = self.n_box_rows
        if self.all_points_shape_all:  # the usual layout: every row on every free point
            st.a_data[st.nb_pos] = w[:, None, :]
            b[r : r + k * nf].reshape(k, nf)[...] = beta[:, None]
        else:
            first_pt = self.segment_first_point[first]
            mask = (np.arange(nf)[None, :] + PlanLayout.n_fixed) >= first_pt[:, None]  # (k, nf)
            st.a_data[st.nb_pos] = w[:, None, :] * mask[:, :, None]
            b[r : r + k * nf] = np.where(mask, beta[:, None], OFF).ravel()


class _Entries:
    """A's nonzeros in COO form, appended row by row; ``r`` is the next row."""

    def __init__(self, n_free: int) -> None:
        self.n_free = n_free
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.r = 0

    def add(self, col: int, val: float) -> int:
        """An entry in the current row; its index in the COO lists."""
        self.rows.append(self.r)
        self.cols.append(col)
        self.vals.append(val)
        return len(self.vals) - 1

    def signed_rows(self, mat: np.ndarray) -> None:
        """``+(mat @ y_a)`` then ``-(mat @ y_a)`` for each axis a and row of ``mat``
        (rows, n_free)."""
        nf = self.n_free
        for a in range(3):
            for i in range(mat.shape[0]):
                for sign in (1.0, -1.0):
                    for f in range(nf):
                        if mat[i, f] != 0.0:
                            self.add(a * nf + f, sign * mat[i, f])
                    self.r += 1

    def neighbour_rows(self, k: int) -> list[tuple[int, int, int, int]]:
        """``w . P_f - SLACK_UNIT eps_j <= beta_j`` per neighbour j and free point f, then
        ``-eps_j <= 0``; the w entries as (j, f, axis, entry index), refilled each period."""
        nf = self.n_free
        marks = []
        for j in range(k):
            for f in range(nf):
                for a in range(3):
                    marks.append((j, f, a, self.add(a * nf + f, 1.0)))  # structural
                self.add(3 * nf + j, -SLACK_UNIT)
                self.r += 1
        for j in range(k):
            self.add(3 * nf + j, -1.0)
            self.r += 1
        return marks

    def to_csc(self, n_cols: int) -> tuple[np.ndarray, sparse.csc_matrix, np.ndarray]:
        """A's data in CSC order, A, and each COO entry's index into that data."""
        n = len(self.vals)
        markers = np.arange(1, n + 1, dtype=float)  # find each entry's place in CSC data
        coo = sparse.coo_matrix((markers, (self.rows, self.cols)), shape=(self.r, n_cols))
        a_csc = coo.tocsc()
        a_csc.sort_indices()
        order = np.empty(n, dtype=int)
        order[a_csc.data.astype(int) - 1] = np.arange(n)
        a_data = np.empty(n)
        a_data[order] = np.asarray(self.vals, dtype=float)
        a_csc = sparse.csc_matrix((a_data.copy(), a_csc.indices, a_csc.indptr),
                                  shape=(self.r, n_cols))
        return a_data, a_csc, order


def build_template(problem: QpProblem, k: int) -> QpTemplate:
    """The QP's fixed parts for ``k`` constrained neighbours, built row by row."""
    nf = problem.n_free
    e = _Entries(nf)
    e.signed_rows(np.eye(nf))  # position box: y <= ub, -y <= -lb
    e.signed_rows(problem.dyn_f)  # velocity and acceleration control points
    marks = e.neighbour_rows(k)
    e.signed_rows(problem.commit_rows)  # commitment: +-(positions at the samples)
    a_data, a_csc, order = e.to_csc(3 * nf + k)
    nb_entries = np.zeros((k, nf, 3), dtype=int)
    for j, f, a, i in marks:
        nb_entries[j, f, a] = order[i]
    # Hessian (constant): block diagonal per axis + 2*eta on slacks; upper triangle.
    blocks = [sparse.csc_matrix(COST_SCALE * h) for h in problem.hess]
    blocks.append(sparse.identity(k, format="csc")
                  * (2.0 * problem.config.eta * COST_SCALE * SLACK_UNIT ** 2))
    p = sparse.triu(sparse.block_diag(blocks, format="csc")).tocsc()
    b = np.zeros(e.r)
    b[: 6 * nf] = np.stack([np.repeat(problem.ub, nf), -np.repeat(problem.lb, nf)],
                           axis=-1).ravel()
    return QpTemplate(a_data, a_csc, p, [clarabel.NonnegativeConeT(e.r)], nb_entries, b)


def cut_template(problem: QpProblem, full: QpTemplate, big: int, k: int) -> QpTemplate:
    """The template for ``k`` conflicts out of the one for ``big`` >= k: drop the rows and
    slack columns of neighbours k..big-1 and keep the order of everything else (so the
    result equals :func:`build_template` for ``k``, entry for entry)."""
    a_data0, a_csc, p, _, nb_entries, b0 = full
    nf = problem.n_free
    r_nb = problem.n_box_rows  # neighbour rows start here; big * nf of them
    r_slack = r_nb + big * nf  # then big slack rows, then the commitment's
    m_big = a_csc.shape[0]
    keep = np.r_[0 : r_nb + k * nf, r_slack : r_slack + k, r_slack + big : m_big]
    new_row = np.full(m_big, -1)
    new_row[keep] = np.arange(keep.size)
    n_cols = 3 * nf + k  # the slack columns of neighbours >= k are the last ones
    end = int(a_csc.indptr[n_cols])
    rows = new_row[a_csc.indices[:end]]
    kept = np.flatnonzero(rows >= 0)  # in CSC order, which the monotone new_row keeps
    cols = np.repeat(np.arange(n_cols), np.diff(a_csc.indptr[: n_cols + 1]))
    indptr = np.zeros(n_cols + 1, dtype=a_csc.indptr.dtype)
    np.cumsum(np.bincount(cols[kept], minlength=n_cols), out=indptr[1:])
    a_data = a_data0[kept]
    a_k = sparse.csc_matrix((a_data.copy(), rows[kept].astype(a_csc.indices.dtype), indptr),
                            shape=(keep.size, n_cols))
    new_entry = np.full(end, -1)
    new_entry[kept] = np.arange(kept.size)
    p_end = int(p.indptr[n_cols])  # P is an upper triangle: its first columns suffice
    p_k = sparse.csc_matrix((p.data[:p_end], p.indices[:p_end], p.indptr[: n_cols + 1]),
                            shape=(n_cols, n_cols))
    return QpTemplate(a_data, a_k, p_k, [clarabel.NonnegativeConeT(keep.size)],
                      new_entry[nb_entries[:k]], b0[keep])


class QpTemplates:
    """The :class:`QpTemplate` per (configuration, number of conflicts k), made on first
    use: cut from the template for the next power of two (at least
    :data:`TEMPLATE_MIN_K`), which is built row by row once per configuration. A drone in a
    dense swarm meets a new number of conflicts every few periods, and cutting a template
    costs about a tenth of building one. Planners of the same process may share one
    instance (templates are never modified); each planner still owns its solvers. The
    planner parts that hold no planner's state are kept here too, one per configuration
    (:meth:`part`)."""

    def __init__(self) -> None:
        self._cache: dict[tuple[PlannerConfig, int], QpTemplate] = {}
        self._derived: dict[tuple[PlannerConfig, int, str], Any] = {}

    def get(self, problem: QpProblem, k: int) -> QpTemplate:
        """The template for ``problem``'s configuration and ``k`` conflicts."""
        cfg = problem.config
        tmpl = self._cache.get((cfg, k))
        if tmpl is not None:
            return tmpl
        big = max(TEMPLATE_MIN_K, 1 << max(k - 1, 0).bit_length())
        full = self._cache.get((cfg, big))
        if full is None:
            full = self._cache[(cfg, big)] = build_template(problem, big)
        tmpl = self._cache[(cfg, k)] = full if k == big else cut_template(problem, full, big, k)
        return tmpl

    def derived(self, problem: QpProblem, k: int, name: str,
                make: Callable[[QpProblem, QpTemplate, int], T]) -> T:
        """A solver's own form ``name`` of the template for ``problem``'s configuration and
        ``k`` conflicts: ``make(problem, template, k)``, made on first use and kept."""
        key = (problem.config, k, name)
        form = self._derived.get(key)
        if form is None:
            form = self._derived[key] = make(problem, self.get(problem, k), k)
        return cast(T, form)

    def part(self, config: PlannerConfig, name: str, make: Callable[[], T]) -> T:
        """A planner's part ``name`` for ``config`` that holds no planner's state (its
        :class:`QpProblem`, its braking plan): ``make()`` on first use and kept, so the
        planners of one configuration share it."""
        key = (config, -1, name)
        part = self._derived.get(key)
        if part is None:
            part = self._derived[key] = make()
        return cast(T, part)

    def __contains__(self, key: object) -> bool:
        """Whether the template for ``key`` = (configuration, k) was made."""
        return key in self._cache

    def __len__(self) -> int:
        return len(self._cache)


@dataclass(frozen=True)
class QpSolution:
    """One solve: ``status`` (see :data:`SOLVED`), ``x`` (3 n_free + k,), the objective
    ``obj`` (scaled by COST_SCALE), the solver's own ``solve_ms`` [ms] and its name."""

    status: str
    x: np.ndarray
    obj: float
    solve_ms: float
    n_y: int  # leading entries of x that are the decision variables y
    solver: str = ""  # "daqp" or "clarabel"

    @property
    def solved(self) -> bool:
        return self.status in SOLVED

    @property
    def slack_m(self) -> float:
        """The largest slack [m]; needs at least one constrained neighbour. Computed once
        (kept in the instance's dict: functools.cached_property takes a lock per read)."""
        memo = self.__dict__
        slack = memo.get("_slack_m")
        if slack is None:
            slack = memo["_slack_m"] = SLACK_UNIT * max(self.x[self.n_y :].tolist())
        return slack

    def y(self) -> np.ndarray:
        """The decision variables, shape (n_free, 3) [m]."""
        return self.x[: self.n_y].reshape(3, self.n_y // 3).T


def with_data(pattern: sparse.csc_matrix, data: np.ndarray) -> sparse.csc_matrix:
    """The matrix of ``pattern`` with the nonzeros ``data`` (a copy), in CSC order."""
    return sparse.csc_matrix((data.copy(), pattern.indices, pattern.indptr),
                             shape=pattern.shape)
