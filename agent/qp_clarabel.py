"""The planner's QP solved by Clarabel, an interior-point solver, in the form of
:mod:`agent.qp` (``A x + s = b``, s in the nonnegative cone): the planner's fallback when
another solver fails, and a solver of its own (``PlannerConfig.solver = "clarabel"``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import clarabel
import numpy as np
from scipy import sparse

from agent.qp import SOLVED, QpSolution, with_data


def solver_settings(fast: bool) -> clarabel.DefaultSettings:
    """Clarabel's settings; ``fast``: equilibration and iterative refinement off."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.presolve_enable = False
    s.input_sparse_dropzeros = False
    s.max_iter = 100
    if fast:
        s.equilibrate_enable = False
        s.iterative_refinement_enable = False
    return s


def solution(sol: Any, n_y: int) -> QpSolution:
    """A Clarabel result as a :class:`agent.qp.QpSolution`."""
    return QpSolution(str(sol.status), np.asarray(sol.x), float(sol.obj_val),
                      float(sol.solve_time) * 1e3, n_y, ClarabelQp.name)


class ClarabelQp:
    """One Clarabel solver for the QP with Hessian ``p`` (upper triangle, CSC), the pattern
    ``a_matrix`` (CSC) and the buffers ``q``, ``a_data`` (its nonzeros) and ``b`` that the
    planner refills each period. ``fast``: solve with :func:`solver_settings` (True), and
    a QP that fails so once more with a new solver on the robust settings."""

    name = "clarabel"

    def __init__(self, p: sparse.csc_matrix, a_matrix: sparse.csc_matrix, cones: list[Any],
                 q: np.ndarray, a_data: np.ndarray, b: np.ndarray, n_y: int,
                 fast: bool) -> None:
        self.p, self.a_matrix, self.cones = p, a_matrix, cones
        self.q, self.a_data, self.b, self.n_y = q, a_data, b, n_y
        self.solver = clarabel.DefaultSolver(p, q, with_data(self.a_matrix, self.a_data), b, cones, solver_settings(fast))
        self._robust = solver_settings(False) if fast else None

    def solve(self) -> QpSolution:
        """Solve with the buffers as filled; if that fails and the settings are the fast
        ones, solve once more with a new solver on the robust settings."""
        self.solver.update(q=self.q, A=self.a_data, b=self.b)
        sol = self.solver.solve()
        if str(sol.status) not in SOLVED and self._robust is not None:
            sol = clarabel.DefaultSolver(self.p, self.q, with_data(self.a_matrix, self.a_data), self.b.copy(), self.cones,
                                         self._robust).solve()
        return solution(sol, self.n_y)

    def start_from(self, other: object, other_ids: Sequence[str],
                   ids: Sequence[str]) -> None:
        """Nothing: an interior-point solve starts from its own initial point."""

    def solve_again(self) -> QpSolution:
        """Solve again after a change of ``b`` only."""
        self.solver.update(b=self.b)
        return solution(self.solver.solve(), self.n_y)
