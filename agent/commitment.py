"""The commitment: each new plan stays close to the previous one at its first samples.

Per axis, at the samples s = 1..n (tau = s h [s] into the new plan), the new plan stays within

    delta(tau) = commit_offset_m + commit_accel * tau^2 / 2   [m]

of the previous plan, plus the tracking error it starts with (the measured position's
distance from the previous plan, and the measured velocity's, carried over tau). That
bounds how far a neighbour's unseen replans can have moved it (docs/architecture.md,
"Commitment"). The rows are the tail of the QP's constraints, ``A x + s = b``: for each axis
and sample, ``+position <= delta + rest`` then ``-position <= delta - rest``, where rest is
the previous plan less the pinned points' share.
"""

from __future__ import annotations

import numpy as np

from agent.plan_layout import PlanLayout
from agent.planner_config import PlannerConfig
from agent.qp import OFF, QpSolution
from agent.qp_structure import QpStructure

COMMIT_YIELD_M = 0.05  # a plan that needs more slack [m] than this with the commitment is
# solved again without it: the separation wins over the commitment


class Commitment:
    """The commitment rows of one configuration: ``n`` samples (0 when off), their rows on
    the decision variables ``rows_free`` (n, n_free) and on the pinned points
    ``rows_fixed`` (n, n_fixed), ``tau`` (n,) [s] and ``delta`` (n,) [m]. ``yields``
    counts the replans that dropped the commitment to keep the separation."""

    def __init__(self, config: PlannerConfig, layout: PlanLayout) -> None:
        n = config.commit_samples if config.commit_accel > 0 else 0
        self.n = n
        bf, bx = layout.split(layout.basis.basis(layout.sample_times[1:]))
        self.rows_free, self.rows_fixed = bf[:n], bx[:n]  # samples s = 1..n
        self.tau = layout.sample_times[1 : n + 1]
        self.delta = config.commit_offset_m + 0.5 * config.commit_accel * self.tau * self.tau
        self._map = self._affine()
        self._one = np.ones(1)  # the constant's input
        self.yields = 0

    def _affine(self) -> np.ndarray:
        """The rows' right-hand side (:meth:`fill`) as a map of (the previous plan at the
        samples, the pinned points, track_p, track_v; each row by row; 1, for the
        constant)."""
        n, n_fixed = self.rows_fixed.shape
        m = np.zeros((3, n, 2, n + n_fixed + 2, 3))  # rows (axis, sample, sign); inputs
        for a in range(3):
            for sign, k in ((1.0, 0), (-1.0, 1)):  # dl + rest, dl - rest
                m[a, :, k, :n, a] = sign * np.eye(n)  # rest: the previous plan ...
                m[a, :, k, n : n + n_fixed, a] = -sign * self.rows_fixed  # ... less the pins'
                m[a, :, k, n + n_fixed, a] = 1.0  # track_p
                m[a, :, k, n + n_fixed + 1, a] = self.tau  # track_v tau
        const = np.repeat(np.tile(self.delta, 3), 2)
        return np.hstack([m.reshape(6 * n, 3 * (n + n_fixed + 2)), const[:, None]])

    @property
    def n_rows(self) -> int:
        """Rows in the QP: two signs per axis and sample."""
        return 6 * self.n

    def bound(self, track_p: np.ndarray, track_v: np.ndarray) -> np.ndarray:
        """The allowed deviation (3, n) [m] per axis and sample from the previous plan, for
        a tracking error ``track_p`` (3,) [m] and ``track_v`` (3,) [m/s]."""
        return (self.delta[None, :] + track_p[:, None]
                + track_v[:, None] * self.tau[None, :])

    def fill(self, tail: np.ndarray, own: np.ndarray, fixed: np.ndarray,
             track_p: np.ndarray, track_v: np.ndarray) -> None:
        """Write the rows' right-hand side into ``tail`` (n_rows,): ``own`` (Np + 1, 3) [m]
        is the previous plan at now + s h, ``fixed`` (n_fixed, 3) [m] the pinned points."""
        # own[s] is the previous plan at now + s h; the pinned points' share moves:
        # + rows dl + rest, - rows dl - rest, dl = bound(), rest = own - rows_fixed @ fixed
        z = np.concatenate((own[1 : self.n + 1].ravel(), fixed.ravel(), track_p, track_v,
                            self._one))
        np.matmul(self._map, z, out=tail)

    def release(self, tail: np.ndarray) -> None:
        """Switch the rows in ``tail`` (n_rows,) off: there is no previous plan to keep."""
        tail[:] = OFF

    def yield_to_separation(self, st: QpStructure, sol: QpSolution) -> QpSolution:
        """The solution to keep of the QP ``st`` with neighbours constrained, ``sol`` its
        solution with the commitment. When ``sol`` needs more than :data:`COMMIT_YIELD_M`
        of slack, the commitment and the separation disagree and the separation wins: solve
        again without the commitment rows and return that solution (rows left off) if it
        needs less slack, else ``sol`` (rows restored). Its neighbours' bound on this replan
        is then broken, a collision course is not."""
        if not (sol.solved and sol.slack_m > COMMIT_YIELD_M):
            return sol
        tail = st.b[-self.n_rows :]
        kept = tail.copy()
        tail[:] = OFF
        free_sol = st.solve_again()
        if free_sol.solved and free_sol.slack_m < sol.slack_m:
            self.yields += 1
            return free_sol
        tail[:] = kept
        return sol
