"""The planner's QP solved by DAQP, a dual active-set solver for small dense QPs.

DAQP takes ``min 0.5 x'H x + f'x`` subject to ``lower <= x <= upper`` (simple bounds, one
per variable) and ``blower <= A_g x <= bupper`` (general rows), with H and A_g dense. The
QP of :mod:`agent.qp` maps onto that form entry for entry, with the same variables and
objective (the slacks stay variables of their own, so the optimum is the same):

- the position box ``+-y`` rows and the slacks' ``-eps <= 0`` rows are the simple bounds
  (``lb <= y <= ub``, ``0 <= eps``);
- each signed pair of rows ``+(m x) <= b+``, ``-(m x) <= b-`` (the dynamic limits and the
  commitment) is one two-sided row ``-b- <= m x <= b+``;
- the neighbours' half-planes are one-sided rows.

The dense form of a template (:class:`DaqpForm`) is made once per configuration and k and
shared; each :class:`DaqpQp` owns two DAQP workspaces (``daqp.Model``), each set up once,
whose H is factorized once: one for each period's first solve and one for the commitment's
re-solve without its rows. Each period only the neighbours' entries of A and the bounds that
the planner refilled are gathered into the workspaces' own arrays, in place. Each period's
first solve starts from the working set of the previous period's (a warm start): the
workspace's own when the conflicts are the same neighbours in the same order, else carried
over row by row and neighbour by neighbour (:func:`carried`) from the workspace that made it;
after a failed solve the next one starts cold. The re-solve starts from the last re-solve's
working set (the commitment yields in runs of periods), carried over in the same way, else
from its period's first solve's less the commitment rows it switched off.
"""

from __future__ import annotations

import functools
import importlib.util
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from agent.qp import OFF, QpProblem, QpSolution, QpTemplate

if TYPE_CHECKING:
    from agent.qp_structure import QpSolver

INF = 1e30  # DAQP's infinity: a bound no row reaches
_SENSE = np.array([0, 1, 3], dtype=np.intc)  # DAQP's sense flag per sign of a multiplier:
# inactive (0), an upper bound (+1), a lower bound (-1, the last entry)
ITER_LIMIT = 1000  # active-set iterations before a solve counts as failed (the planner's
# QPs take 10-60)
STATUS = {1: "Solved", -1: "PrimalInfeasible", -2: "Cycling",
          -3: "DualInfeasible", -4: "MaxIterations", -5: "NonConvex",
          -6: "OverdeterminedInitial", -7: "MaxTime", -8: "Unsupported"}
# DAQP's exit flags under the status names of Clarabel (agent.qp.SOLVED) that mean the same


@functools.cache
def available() -> bool:
    """Whether the ``daqp`` package is installed (looked up once per process)."""
    return importlib.util.find_spec("daqp") is not None


class DaqpForm(NamedTuple):
    """A template's QP in DAQP's dense form, for k conflicts (n = 3 n_free + k variables,
    mA general rows: first the two-sided pairs, then the neighbours' rows)."""

    h: np.ndarray  # (n, n) the Hessian, both triangles
    a: np.ndarray  # (mA, n) the general rows, neighbour coefficients structural (1.0)
    upper_rows: np.ndarray  # (mA,) the row of the template's b that is each row's upper bound
    lower_rows: np.ndarray  # (pairs,) the row of b whose negation is the lower bound of
    # the first ``pairs`` general rows
    nb_flat: np.ndarray  # (k, n_free, 3) index into a.ravel() of each neighbour row's w
    x_lower: np.ndarray  # (n,) simple bounds: lb per axis on y, 0 on the slacks
    x_upper: np.ndarray  # (n,) ub per axis on y, INF on the slacks


def _rows(problem: QpProblem, k: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The template's rows, in the order of the form's general rows: the '+' rows of the
    signed pairs (dynamic limits, commitment), their '-' rows, and the neighbours' rows."""
    nf = problem.n_free
    r_nb = problem.n_box_rows
    r_commit = r_nb + k * nf + k  # after the neighbours' rows and the slacks' rows
    plus = np.r_[6 * nf : r_nb : 2, r_commit : m : 2]
    return plus, plus + 1, np.arange(r_nb, r_nb + k * nf)


def daqp_form(problem: QpProblem, template: QpTemplate, k: int) -> DaqpForm:
    """The dense form of ``template`` (:func:`agent.qp.build_template`) for ``k``
    conflicts, with the row layout of ``problem``."""
    nf, a_csc = problem.n_free, template.a
    m, n = a_csc.shape
    dense = a_csc.toarray()
    plus, minus, nb = _rows(problem, k, m)
    if not np.array_equal(dense[minus], -dense[plus]):
        raise ValueError("the QP's signed rows are not pairs")
    a = np.ascontiguousarray(np.vstack([dense[plus], dense[nb]]))
    where = np.full(m, -1)  # template row -> general row of the form
    where[plus] = np.arange(plus.size)
    where[nb] = plus.size + np.arange(nb.size)
    cols = np.repeat(np.arange(n), np.diff(a_csc.indptr))  # each CSC entry's column
    e = template.nb_entries
    nb_flat = where[a_csc.indices[e]] * n + cols[e]
    p = template.p.toarray()
    h = p + p.T - np.diag(np.diag(p))
    b0 = template.b
    x_lower = np.zeros(n)
    x_upper = np.full(n, INF)
    x_upper[: 3 * nf] = b0[0 : 6 * nf : 2]  # +y <= ub
    x_lower[: 3 * nf] = -b0[1 : 6 * nf : 2]  # -y <= -lb
    return DaqpForm(h, a, np.r_[plus, nb], minus, nb_flat, x_lower, x_upper)


def carried(active: np.ndarray, old_ids: Sequence[str], ids: Sequence[str], n_y: int,
            pairs: int, out: np.ndarray | None = None) -> np.ndarray:
    """The working set ``active`` (DAQP's sense flags) of a form for the neighbours
    ``old_ids``, carried over to the form for ``ids`` (n_y decision variables, ``pairs``
    two-sided rows in both): the flags of y's bounds and of the two-sided rows, and of each
    neighbour's slack bound and rows where it is in both; the rest inactive. Into ``out``
    (intc, of the new form's size) when given."""
    n_free = n_y // 3
    n_old, n_new = n_y + len(old_ids), n_y + len(ids)
    if out is None:
        out = np.zeros(n_new + pairs + len(ids) * n_free, dtype=np.intc)
    else:
        out[:] = 0
    out[:n_y] = active[:n_y]
    out[n_new : n_new + pairs] = active[n_old : n_old + pairs]
    where = {nid: i for i, nid in enumerate(old_ids)}
    for j, nid in enumerate(ids):
        i = where.get(nid)
        if i is None:
            continue
        out[n_y + j] = active[n_y + i]
        new_r, old_r = n_new + pairs + j * n_free, n_old + pairs + i * n_free
        out[new_r : new_r + n_free] = active[old_r : old_r + n_free]
    return out


class _Workspace:
    """One DAQP workspace (``daqp.Model``) set up once on a form's H and the dense A ``a``
    (shared, refilled in place by its owner), with general rows' bounds of its own, which
    :meth:`gather_bounds` refills from the template's b; and the multipliers of its last
    successful solve."""

    def __init__(self, form: DaqpForm, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
        import daqp

        self.form = form
        self.n = n = form.h.shape[0]
        n_rows = form.a.shape[0]
        self.upper = np.concatenate([form.x_upper, np.full(n_rows, INF)])
        self.lower = np.concatenate([form.x_lower, np.full(n_rows, -INF)])
        self._pairs = self.lower[n : n + form.lower_rows.size]  # views into the bounds
        self.rows_upper = self.upper[n:]
        self.gather_bounds(b)
        self.cold = np.zeros(n + n_rows, dtype=np.intc)  # sense: all inactive inequalities
        self.model: Any = daqp.Model()
        self.model.settings = {"iter_limit": ITER_LIMIT}
        flag, _ = self.model.setup(form.h, q, a, self.upper, self.lower, self.cold)
        if flag < 0:
            raise ValueError(f"DAQP could not set the QP up (exit flag {flag})")
        self.warm = False  # the last solve succeeded: its working set is the workspace's
        self.lam = np.zeros(n + n_rows)  # the multipliers of that solution
        self._active: np.ndarray | None = None  # their sense flags, made on first use
        self.iterations = 0  # the last solve's active-set iterations

    @property
    def active(self) -> np.ndarray:
        """The active constraints of the last successful solve as DAQP's sense flags (see
        :attr:`DaqpQp.active`)."""
        if self._active is None:
            self._active = _SENSE.take(np.sign(self.lam).astype(np.intp))
        return self._active

    def gather_bounds(self, b: np.ndarray) -> None:
        """The general rows' bounds from the template's ``b``, in place."""
        f = self.form
        b.take(f.upper_rows, out=self.rows_upper)
        b.take(f.lower_rows, out=self._pairs)
        np.negative(self._pairs, out=self._pairs)

    def solve(self, update_flag: int, n_y: int) -> QpSolution:
        """The solve after an update of the model that returned ``update_flag``."""
        t0 = time.perf_counter()
        self.warm = False  # until this solve succeeds
        if update_flag < 0:
            x, fval, flag = np.full(self.n, np.nan), np.nan, update_flag
            self.iterations = 0
        else:
            x, fval, flag, info = self.model.solve()
            self.iterations = int(info["iterations"])
            if flag > 0:
                self.warm = True
                self.lam, self._active = info["lam"], None
        solve_ms = (time.perf_counter() - t0) * 1e3
        status = STATUS.get(flag) or f"ExitFlag{int(flag)}"
        return QpSolution(status, x, float(fval), solve_ms, n_y, DaqpQp.name)


class DaqpQp:
    """DAQP on the QP whose buffers ``q`` (n,), ``a_data`` (A's nonzeros in the template's
    CSC order, of which the neighbours' entries ``nb_pos`` are read) and ``b`` (m,) the
    planner refills each period (:class:`agent.qp_structure.QpStructure`): one workspace
    for each period's first solve, and one for the commitment's re-solve without its rows
    (:meth:`solve_again`, made on first use), so that each keeps its own working set from
    one period to the next."""

    name = "daqp"

    def __init__(self, form: DaqpForm, q: np.ndarray, a_data: np.ndarray, b: np.ndarray,
                 nb_pos: np.ndarray, n_y: int) -> None:
        self.form = form
        self.q, self.a_data, self.b, self.nb_pos, self.n_y = q, a_data, b, nb_pos, n_y
        self.a = form.a.copy()  # both workspaces read it; it is refilled here
        self._nb = np.zeros(form.nb_flat.shape)  # the neighbours' entries of A
        self._gather_a()
        self._main = _Workspace(form, q, self.a, b)
        self._free: _Workspace | None = None
        self._carried = self._main.cold.copy()  # sense: a working set carried over
        self._again = self._main.cold.copy()  # sense: a re-solve's from the first solve's
        self._start: np.ndarray | None = None  # the next solve's working set, when chosen
        # by start_from (None: the workspace's own)
        self._ids: tuple[str, ...] = ()  # the neighbours of the next or last first solve
        self._free_ids: tuple[str, ...] = ()  # ... and of the last re-solve
        self.iterations = 0  # the last solve's active-set iterations

    @property
    def model(self) -> Any:
        """The first solves' DAQP workspace (``daqp.Model``)."""
        return self._main.model

    @property
    def active(self) -> np.ndarray:
        """The active constraints of the last successful :meth:`solve` as DAQP's sense
        flags: an upper bound 1, a lower bound 1 + 2, inactive 0 (made once per solve and
        shared: read it, do not change it)."""
        return self._main.active

    @property
    def warm(self) -> bool:
        """Whether the last :meth:`solve` succeeded (its working set can start the next)."""
        return self._main.warm

    def start_from(self, other: QpSolver | None, other_ids: Sequence[str],
                   ids: Sequence[str]) -> None:
        """Start the next solve, with the neighbours ``ids``, from the working set of
        ``other``'s last :meth:`solve` (neighbours ``other_ids``): the workspace's own when
        ``other`` is this one with the same neighbours, else the same rows of the box,
        dynamic limits and commitment, and each neighbour's rows where it is in both. A
        cold start when ``other`` is None or no warm DAQP workspace."""
        self._ids = tuple(ids)
        if other is self and tuple(other_ids) == self._ids:
            self._start = None
        elif isinstance(other, DaqpQp) and other.warm:
            self._start = carried(other.active, other_ids, ids, self.n_y,
                                  self.form.lower_rows.size, self._carried)
        else:
            self._start = self._main.cold

    def _gather_a(self) -> None:
        """The neighbours' entries of A from ``a_data`` into the dense A, in place."""
        self.a_data.take(self.nb_pos, out=self._nb)
        self.a.put(self.form.nb_flat, self._nb)

    def solve(self) -> QpSolution:
        """Solve with ``q``, the neighbours' entries of ``a_data`` and ``b`` as filled, from
        the working set :meth:`start_from` chose (else from this workspace's last solve;
        cold after a failed one)."""
        ws = self._main
        start = self._start
        self._start = None
        if start is None and not ws.warm:
            start = ws.cold
        self._gather_a()
        ws.gather_bounds(self.b)
        flag = ws.model.update(A=self.a, f=self.q, bupper=ws.upper, blower=ws.lower,
                               sense=start)
        sol = ws.solve(flag, self.n_y)
        self.iterations = ws.iterations
        return sol

    def solve_again(self) -> QpSolution:
        """Solve again after a change of ``b`` only (the commitment's rows switched off:
        both bounds at :data:`agent.qp.OFF`), in the re-solves' own workspace: from its
        last solve's working set (carried over to this period's neighbours, as
        :meth:`start_from` does, when they differ), else from the last :meth:`solve`'s less
        the rows that ``b`` switched off, else cold."""
        ws = self._free
        start: np.ndarray | None = None  # the workspace's own working set
        if ws is None:
            ws = self._free = _Workspace(self.form, self.q, self.a, self.b)
        else:
            ws.gather_bounds(self.b)
        if ws.warm:
            if self._free_ids != self._ids:
                start = carried(ws.active, self._free_ids, self._ids, self.n_y,
                                self.form.lower_rows.size, self._again)
        elif self._main.warm:
            start = self._again
            start[:] = self._main.active
            n = self.q.size
            start[n:][(ws.rows_upper >= OFF) & (ws.lower[n:] <= -OFF)] = 0
        else:
            start = ws.cold
        self._free_ids = self._ids
        flag = ws.model.update(A=self.a, f=self.q, bupper=ws.upper, blower=ws.lower,
                               sense=start)
        sol = ws.solve(flag, self.n_y)
        self.iterations = ws.iterations
        return sol
