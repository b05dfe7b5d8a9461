"""How a plan is parametrized and sampled: the spline, the pinned and the free control points,
the sample times. Shared by the planner's parts (QP, commitment, braking)."""

from __future__ import annotations

import numpy as np

from agent.bspline import SplineBasis
from agent.planner_config import PlannerConfig


class PlanLayout:
    """A plan is a clamped B-spline (:attr:`basis`, on [0, T] s) with control points P
    (n_ctrl, 3) [m], world frame. The first ``n_fixed`` = 2 are pinned by the measured
    position and velocity (C1 continuity, docs/architecture.md); plans end at rest, so the
    last two coincide and the decision variables are the free points but the last,
    y (n_free, 3), with ``P[n_fixed:] = E @ y``. The planner samples its plan and the
    neighbours' at :attr:`sample_times` = s h [s], s = 0..Np, from the plan's start."""

    n_fixed = 2

    def __init__(self, config: PlannerConfig) -> None:
        self.basis = SplineBasis(config.degree, config.n_ctrl, config.horizon_s)
        nf_full = config.n_ctrl - self.n_fixed
        self.E = np.eye(nf_full)[:, : nf_full - 1]  # (n_ctrl - n_fixed, n_free)
        self.E[-1, -1] = 1.0
        self.n_free = nf_full - 1
        e_rows = self.E.argmax(axis=1)  # E selects these rows of y: P = y[e_rows]
        # ... which are these entries of y axis by axis (agent.qp's x): P = x[_x_entries]
        self._x_entries = e_rows[:, None] + self.n_free * np.arange(3)[None, :]
        self.sample_times = np.arange(config.n_samples + 1) * config.h  # (Np + 1,) [s]
        self._c = float(self.basis.vel_map[0, 1])  # start velocity = c * (P1 - P0)

    def split(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A linear map of the control points, ``rows`` (k, n_ctrl), as its parts on the
        decision variables y (k, n_free) and on the pinned points (k, n_fixed)."""
        return rows[:, self.n_fixed :] @ self.E, rows[:, : self.n_fixed]

    def fixed_points(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Control points pinned by the measured state, shape (n_fixed, 3) [m]: the plan
        starts at ``position`` [m] with ``velocity`` [m/s]."""
        fixed = np.empty((2, 3))
        fixed[0] = position
        np.divide(velocity, self._c, out=fixed[1])  # start velocity = c * (P1 - P0)
        fixed[1] += position
        return fixed

    def ctrl(self, fixed: np.ndarray, y: np.ndarray) -> np.ndarray:
        """All control points (n_ctrl, 3) [m] from the pinned ones (n_fixed, 3) and the
        decision variables (n_free, 3)."""
        return self.ctrl_of(fixed, y.T.ravel())

    def ctrl_of(self, fixed: np.ndarray, x: np.ndarray) -> np.ndarray:
        """All control points (n_ctrl, 3) [m] from the pinned ones (n_fixed, 3) and the
        decision variables axis by axis, x's first 3 n_free entries (as in agent.qp)."""
        return np.concatenate((fixed, x.take(self._x_entries)))
