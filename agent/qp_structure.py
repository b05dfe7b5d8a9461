"""One planner's QP for k conflicts: the buffers the planner refills each period and the
solvers that solve it. The first solver is the configured one (DAQP by default, when it is
installed); Clarabel is the fallback whenever another solver fails (a status other than
solved, an exception, a non-finite solution), and each fallback is counted."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from agent import qp_daqp
from agent.planner_config import PlannerConfig
from agent.qp import QpProblem, QpSolution, QpTemplate, QpTemplates, with_data
from agent.qp_clarabel import ClarabelQp


class QpSolver(Protocol):
    """A solver of one QP's buffers (one file per solver: agent.qp_daqp, agent.qp_clarabel)."""

    name: str

    def solve(self) -> QpSolution: ...

    def solve_again(self) -> QpSolution: ...

    def start_from(self, other: QpSolver | None, other_ids: Sequence[str],
                   ids: Sequence[str]) -> None:
        """Start the next solve from ``other``'s last working set (None: a cold start)."""


def solver_name(config: PlannerConfig) -> str:
    """The solver a planner with the validated ``config`` solves with first: ``"daqp"``
    or ``"clarabel"`` (``"auto"``: DAQP when the daqp package is installed)."""
    if config.solver == "auto":
        return "daqp" if qp_daqp.available() else "clarabel"
    return config.solver


class QpStructure:
    """The QP for ``k`` conflicts with its buffers, refilled each period: ``q``
    (3 n_free + k,), ``a_data`` (A's nonzeros in the template's CSC order), ``b`` (m,);
    ``nb_pos`` (k, n_free, 3) says where in a_data the half-planes' w go. ``solver``:
    "daqp" or "clarabel" (:func:`solver_name`); ``fast``: Clarabel's fast settings (see
    :class:`agent.qp_clarabel.ClarabelQp`). ``form``: DAQP's dense form of the template
    (:func:`agent.qp_daqp.daqp_form`), for the solver "daqp"."""

    def __init__(self, template: QpTemplate, k: int, n_free: int, solver: str = "clarabel",
                 fast: bool = True, form: qp_daqp.DaqpForm | None = None) -> None:
        self.k = k
        self.n_y = 3 * n_free
        self.a_data = template.a_data.copy()
        self.b = template.b.copy()
        self.q = np.zeros(template.a.shape[1])
        self.nb_pos = template.nb_entries
        self.a_matrix = template.a  # the pattern, for re-solves and exports
        self.p = template.p
        self.cones = template.cones
        self._fast = fast
        self._clarabel: ClarabelQp | None = None
        self.ids: tuple[str, ...] = ()  # the neighbours of the last solve, in row order
        self.fallbacks = 0  # solves of the first solver that failed, solved by Clarabel
        self.failure = ""  # the last such failure: its status, or the exception
        self.first: QpSolver = self._first(solver, form)

    def _first(self, solver: str, form: qp_daqp.DaqpForm | None) -> QpSolver:
        """The solver tried first: DAQP on ``form``, or Clarabel (also when DAQP cannot
        set the QP up: the reason in :attr:`failure`)."""
        if solver == "daqp":
            if form is None:
                raise ValueError("the solver 'daqp' needs the template's DAQP form")
            try:
                return qp_daqp.DaqpQp(form, self.q, self.a_data, self.b, self.nb_pos,
                                      self.n_y)
            except Exception as exc:  # any failure of DAQP's setup leaves Clarabel
                self.failure = f"daqp: {type(exc).__name__}: {exc}"
        return self.clarabel()

    def clarabel(self) -> ClarabelQp:
        """The Clarabel solver of these buffers (made on first use)."""
        if self._clarabel is None:
            self._clarabel = ClarabelQp(self.p, self.a_matrix, self.cones, self.q,
                                        self.a_data, self.b, self.n_y, self._fast)
        return self._clarabel

    def solve(self, ids: tuple[str, ...] = (),
              previous: QpStructure | None = None) -> QpSolution:
        """Solve with the buffers as filled, for the constrained neighbours ``ids`` (in
        the order of their rows), from the working set of the ``previous`` structure's
        last solve (an active-set solver's warm start)."""
        if previous is not None:
            self.first.start_from(previous.first, previous.ids, ids)
        self.ids = ids
        return self._run(self.first.solve)

    def solve_again(self) -> QpSolution:
        """Solve again after a change of ``b`` only."""
        return self._run(self.first.solve_again)

    def _run(self, solve: Callable[[], QpSolution]) -> QpSolution:
        """``solve``'s solution; Clarabel's (all buffers) when it fails."""
        if self.first is self._clarabel:
            return solve()
        try:
            sol = solve()
            # a sum is finite only when every term is (or when it overflows: no plan does)
            finite = math.isfinite(sol.obj + sum(sol.x.tolist()))
            if sol.solved and finite:
                return sol
            self.failure = f"{self.first.name}: " + (sol.status if not sol.solved
                                                     else "non-finite solution")
        except Exception as exc:  # any failure of the first solver falls back
            self.failure = f"{self.first.name}: {type(exc).__name__}: {exc}"
        self.fallbacks += 1
        return self.clarabel().solve()

    def export(self) -> dict[str, Any]:
        """P (upper triangle, CSC), q, A (CSC), b and the number of leading equality rows
        (none): ``A x + s = b``, s in R+^m."""
        return {"P": self.p.copy(), "q": self.q.copy(), "A": with_data(self.a_matrix, self.a_data), "b": self.b.copy(),
                "n_eq": 0}


def make_structure(templates: QpTemplates, problem: QpProblem, k: int, solver: str,
                   fast: bool) -> QpStructure:
    """A :class:`QpStructure` for ``k`` conflicts from the shared ``templates``."""
    template = templates.get(problem, k)
    form = (templates.derived(problem, k, "daqp", qp_daqp.daqp_form) if solver == "daqp"
            else None)
    return QpStructure(template, k, problem.n_free, solver, fast, form)
