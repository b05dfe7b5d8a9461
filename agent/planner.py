"""The paper's distributed MPC planner as a pure object: no I/O and no globals. The only
clock it reads is the injected ``timer`` (wall time, for the diagnostics ``qp_ms`` and
``step_ms``); planning itself runs on the ``now`` [s] its caller passes.

Each period the agent calls :meth:`Planner.plan` with its measured state, its goal, the
predictions of its neighbours at the planner's sample times, and the current time. The
planner solves one small QP over the free control points of a clamped cubic B-spline (with
DAQP, warm-started from the previous period, or Clarabel: :attr:`PlannerConfig.solver`;
Clarabel whenever DAQP fails) and returns the new plan (control points and start time) with
diagnostics.

The planner composes its parts, each in a module of its own: the plan's parametrization
(:mod:`agent.plan_layout`), the buffered Voronoi half-planes (:mod:`agent.bvc`), the QP
(:mod:`agent.qp`) and its solves (:mod:`agent.qp_structure`), the commitment to the
previous plan (:mod:`agent.commitment`), the braking plan (:mod:`agent.braking`), and
deadlocks and yielding (:mod:`agent.deadlock`). The names other modules import from here
are re-exported.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.braking import BrakingPlan
from agent.bspline import SplineBasis
from agent.bvc import select_constraints
from agent.commitment import Commitment
from agent.deadlock import DeadlockResolver, GoalYield
from agent.neighbour_set import NeighbourPrediction, NeighbourSet, Reach
from agent.plan_layout import PlanLayout
from agent.planner_config import PlannerConfig, PlannerError
from agent.qp import QpProblem, QpSolution, QpTemplates, SolverError
from agent.qp_structure import QpStructure, make_structure, solver_name
from protocol.messages import PlanStatus

__all__ = [
    "NeighbourPrediction",
    "NeighbourSet",
    "PlanResult",
    "PlanStatus",
    "Planner",
    "PlannerConfig",
    "PlannerError",
    "QpTemplates",
    "Reach",
    "SolverError",
    "Trajectory",
]


@dataclass(frozen=True)
class Trajectory:
    """A planned trajectory: clamped B-spline control points [m] shape (n_ctrl, 3), world
    frame, starting at ``t0`` [s] on the caller's clock."""

    ctrl: np.ndarray
    t0: float
    basis: SplineBasis

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [m], velocity [m/s], acceleration [m/s^2] at absolute time ``t`` [s],
        each shape (3,)."""
        return self.basis.evaluate(self.ctrl, t - self.t0)

    def positions_at(self, times: np.ndarray) -> np.ndarray:
        """Positions [m] at absolute times (k,), shape (k, 3); held at the end point."""
        return self.basis.basis(np.asarray(times) - self.t0) @ self.ctrl


@dataclass(frozen=True)
class PlanResult:
    """One period's plan with its diagnostics."""

    plan: Trajectory
    status: PlanStatus  # OK (the QP was solved), FALLBACK (it was not: braking) or BRAKE
    solver_status: str  # the status of the solve the plan is made from (agent.qp.SOLVED's
    # names); "not run" for a braking plan
    qp_ms: float  # the solvers' data update + solve (and re-solves), wall time [ms]
    solve_ms: float  # the solver's own solve time [ms]
    step_ms: float  # the whole plan(): assembly + solve + unpacking, wall time [ms]
    slack_max: float  # the largest slack of the plan's half-planes [m]
    conflicts: int  # neighbours constrained
    deadlock: bool  # the plan resolves a deadlock (aims beside the goal)
    conflict_ids: tuple[str, ...] = ()  # the constrained neighbours' ids
    solver: str = ""  # the solver whose solution the plan is: "daqp" or "clarabel" (the
    # fallback when DAQP failed); "" for a braking plan

    @property
    def flown_status(self) -> PlanStatus:
        """The status a flying agent's plan carries on the wire: ``ESCAPE`` for a solved
        plan made resolving a deadlock (neighbours at their goals make room), else
        ``status``. Shared by the agent and the fast simulator."""
        return PlanStatus.ESCAPE if self.deadlock and self.status is PlanStatus.OK \
            else self.status


class _Constraints:
    """The half-planes of one period: neighbour indices ``sel`` (k,), their first samples
    in conflict ``first`` (k,), ``w`` (k, 3) and ``beta`` (k,) [m], their ids, and the
    largest extra radius [m] among them (0 when none)."""

    __slots__ = ("beta", "extra_max", "first", "ids", "k", "sel", "w")

    def __init__(self, sel: np.ndarray, first: np.ndarray, w: np.ndarray, beta: np.ndarray,
                 ids: tuple[str, ...], extra_max: float = 0.0) -> None:
        self.sel, self.first, self.w, self.beta, self.ids = sel, first, w, beta, ids
        self.k = len(ids)
        self.extra_max = extra_max


_NO_CONSTRAINTS = _Constraints(np.zeros(0, dtype=int), np.zeros(0, dtype=int),
                               np.zeros((0, 3)), np.zeros(0), ())


class Planner:
    """Build once with a config, then call :meth:`plan` every period.

    ``templates``: the QP structures' cache; planners of the same process may share one
    (each makes its own when none is given). ``timer``: the wall clock [s] behind the
    diagnostics ``qp_ms`` and ``step_ms``."""

    def __init__(self, config: PlannerConfig | None = None,
                 templates: QpTemplates | None = None,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.config = cfg = config or PlannerConfig()
        cfg.validate()
        self.layout = layout = PlanLayout(cfg)
        self.basis = layout.basis
        self.n_fixed, self.n_free = layout.n_fixed, layout.n_free
        self.sample_times = layout.sample_times  # s h [s], s = 0..Np
        self._theta = np.asarray(cfg.theta, dtype=float)
        self._select: dict[str, Any] = {  # select_constraints' settings
            "detect_radius": cfg.detect_factor * cfg.r_plan, "guard_radius": cfg.guard_radius,
            "r_plan": cfg.r_plan, "theta": self._theta, "tilt_rad": math.radians(cfg.tilt_deg),
            "max_count": cfg.max_conflicts, "guard_at_current": cfg.guard_face == "current"}
        self.commitment = Commitment(cfg, layout)
        self.templates = templates if templates is not None else QpTemplates()
        # the parts without a planner's state: one per configuration in the templates
        self.braking = self.templates.part(cfg, "braking", lambda: BrakingPlan(layout))
        self.qp = self.templates.part(cfg, "problem", lambda: QpProblem(
            cfg, layout, self.commitment.rows_free))
        self._structs: dict[int, QpStructure] = {}
        self.solver = solver_name(cfg)  # the solver tried first
        self.deadlock_resolver = DeadlockResolver(cfg)
        self.yielding = GoalYield(cfg)
        self._timer = timer
        self.prev_plan: Trajectory | None = None
        self._own_offset = math.nan
        self._own_basis = np.zeros((len(self.sample_times), cfg.n_ctrl))
        self._own_memo: tuple[float, Trajectory, np.ndarray] | None = None
        self._vel_offset = math.nan
        self._vel_row = np.zeros(cfg.n_ctrl)  # the velocity basis row at _vel_offset
        self._last: tuple[QpStructure, QpSolution] | None = None  # the last QP and solution
        self._solver_failure = ""
        self._solver_fallbacks = 0

    @property
    def deadlocks(self) -> int:
        """Stalls detected so far (each starts an escape)."""
        return self.deadlock_resolver.detections

    @property
    def yields(self) -> int:
        """Periods spent making room for an escaping neighbour."""
        return self.yielding.count

    @property
    def commit_yields(self) -> int:
        """Replans that dropped the commitment to keep the separation."""
        return self.commitment.yields

    def restart_progress(self) -> None:
        """See :meth:`agent.deadlock.DeadlockResolver.restart_progress`: call it when the
        drone was not seen to follow its plans (a state too old to be the drone's)."""
        self.deadlock_resolver.restart_progress()

    @property
    def solver_fallbacks(self) -> int:
        """QPs the first solver (DAQP) failed and Clarabel solved instead, so far."""
        return self._solver_fallbacks

    @property
    def solver_failure(self) -> str:
        """How the first solver failed in the last period it did ("solver: status" or
        "solver: exception"); "" when it never did."""
        return self._solver_failure

    def _structure(self, k: int) -> QpStructure:
        """This planner's QP (its own solvers) for ``k`` conflicts."""
        st = self._structs.get(k)
        if st is None:
            st = self._structs[k] = make_structure(self.templates, self.qp, k, self.solver,
                                                   self.config.fast_settings)
            self.qp.fill_slack_cost(st)
        return st

    # ------------------------------------------------------------------ planning
    def fixed_points(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Control points pinned by the measured state, shape (n_fixed, 3) [m]."""
        return self.layout.fixed_points(position, velocity)

    def own_prediction(self, now: float, position: np.ndarray) -> np.ndarray:
        """The agent's own predicted positions [m] at now + s*h (its previous plan),
        shape (Np+1, 3); ``position`` held when there is no previous plan."""
        if self.prev_plan is None:
            return np.repeat(np.asarray(position, float)[None, :], len(self.sample_times), 0)
        offset = now - self.prev_plan.t0
        if offset != self._own_offset:  # periods usually repeat the same offset
            self._own_offset = offset
            self._own_basis = self.basis.basis(offset + self.sample_times)
        memo = self._own_memo  # reach() and plan() ask for the same one each period
        if memo is None or memo[0] != offset or memo[1] is not self.prev_plan:
            memo = self._own_memo = (offset, self.prev_plan, self._own_basis @ self.prev_plan.ctrl)
        return memo[2].copy()

    def _velocity_of(self, plan: Trajectory, now: float) -> np.ndarray:
        """The velocity [m/s] of ``plan`` (the previous plan) at ``now`` [s], shape (3,)
        (zero past its end); the basis row is kept while periods repeat the same offset."""
        offset = now - plan.t0
        if offset != self._vel_offset:
            self._vel_offset = offset
            self._vel_row = (np.zeros(self.config.n_ctrl) if offset > self.basis.horizon_s
                             else self.basis.basis(np.array([offset]), 1)[0])
        return self._vel_row @ plan.ctrl

    def plan_start(self, position: np.ndarray, velocity: np.ndarray,
                   now: float) -> tuple[np.ndarray, np.ndarray]:
        """The state [m], [m/s] the plan at ``now`` [s] starts from: the previous plan's at
        ``now`` while the measured ``position`` and ``velocity`` are within
        ``pin_tolerance_m`` of it (``velocity`` over one period h), so the drone's tracking
        error stays the position controller's to correct and a noisy estimate does not move
        the plan; else the measured state (no previous plan, or a drone off its plan)."""
        tol = self.config.pin_tolerance_m
        if tol <= 0 or self.prev_plan is None:
            return position, velocity
        p_ref, v_ref, _ = self.prev_plan.sample(now)
        off_p = float(np.linalg.norm(position - p_ref))
        off_v = float(np.linalg.norm(velocity - v_ref)) * self.config.h
        if max(off_p, off_v) > tol:
            return position, velocity
        return p_ref, v_ref

    def reach(self, now: float, position: np.ndarray) -> Reach:
        """The :class:`Reach` of :meth:`plan` at ``now`` [s] from ``position`` [m]: the box
        of the own prediction it compares the neighbours with."""
        own = self.own_prediction(now, position)
        own[0] = position
        cfg = self.config
        return Reach(own.min(axis=0), own.max(axis=0), self._theta,
                     max(cfg.detect_factor * cfg.r_plan, cfg.guard_radius),
                     cfg.yield_radius_m if cfg.yield_m > 0 else 0.0)

    def _constraints(self, own: np.ndarray, nbs: NeighbourSet) -> _Constraints:
        """Which neighbours to constrain: a predicted conflict (first sample closer than the
        detection radius), or, not on a collision course but passing within the guard
        radius: keep the whole new plan on our side of the face at the closest predicted
        approach, so that no new plan can cut in between two replans."""
        if not len(nbs):
            return _NO_CONSTRAINTS
        sel, first, w, beta = select_constraints(own, nbs.positions, nbs.extra,
                                                 nbs.cooperative, **self._select)
        if not len(sel):
            return _NO_CONSTRAINTS
        ids, extra = nbs.ids, nbs.extra.tolist()
        sel_l = sel.tolist()
        return _Constraints(sel, first, w, beta, tuple([ids[j] for j in sel_l]),
                            max([extra[j] for j in sel_l]))

    def _target(self, position: np.ndarray, goal: np.ndarray, nbs: NeighbourSet,
                deadlock: bool) -> np.ndarray:
        """What this plan tracks [m]: beside the goal while resolving a deadlock, aside for
        an escaping neighbour, else the goal."""
        if deadlock:
            return self.deadlock_resolver.target(position, goal)
        # only escaping neighbours are yielded to
        if self.config.yield_m > 0 and np.count_nonzero(nbs.escaping):
            return self.yielding.target(position, goal, nbs)
        return goal

    def plan(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        goal: np.ndarray,
        neighbours: Sequence[NeighbourPrediction] | NeighbourSet,
        now: float,
    ) -> PlanResult:
        """Plan from the measured state at time ``now`` [s].

        position [m], velocity [m/s], goal [m]: shape (3,), world frame; ``neighbours``:
        their predictions at ``now`` + :attr:`sample_times`, as tuples or in columns.
        """
        nbs = NeighbourSet.of(neighbours, len(self.sample_times))
        t_start = self._timer()
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        goal = np.asarray(goal, dtype=float)
        if not math.isfinite(sum(position.tolist()) + sum(velocity.tolist())
                             + sum(goal.tolist())):
            raise PlannerError("non-finite state or goal")
        own = self.own_prediction(now, position)
        position, velocity = self.plan_start(position, velocity, now)
        track_p = np.abs(position - own[0])  # tracking error against the previous plan
        own[0] = position
        c = self._constraints(own, nbs)
        # a stall is a deadlock only with a neighbour in the way (one constrained)
        px, py, pz = position.tolist()
        gx, gy, gz = goal.tolist()
        deadlock = self.deadlock_resolver.update(
            now, goal, math.sqrt((gx - px) ** 2 + (gy - py) ** 2 + (gz - pz) ** 2), c.k > 0)
        target = self._target(position, goal, nbs, deadlock)
        if c.k and c.extra_max > self.config.brake_extra_m:
            # Too uncertain to plan around (a partition, a stalled link): stop, and let the
            # neighbours, who see this braking plan, keep clear. Both sides of a partition
            # stop; a one-sided stall leaves the other side flying around us.
            return self.brake(position, velocity, now, conflicts=c.k, deadlock=deadlock,
                              conflict_ids=c.ids, t_start=t_start)
        st = self._structure(c.k)
        fixed = self.fixed_points(position, velocity)
        self._fill(st, fixed, target, c, own, track_p, velocity, now)
        t_qp = self._timer()
        fallbacks = st.fallbacks
        sol = st.solve(c.ids, self._last[0] if self._last is not None else None)
        if self.commitment.n and c.k and self.prev_plan is not None:
            sol = self.commitment.yield_to_separation(st, sol)
        qp_ms = (self._timer() - t_qp) * 1e3
        if st.fallbacks != fallbacks:
            self._solver_fallbacks += st.fallbacks - fallbacks
            self._solver_failure = st.failure
        self._last = (st, sol)
        return self._result(sol, fixed, now, c, deadlock, qp_ms, t_start)

    def _fill(self, st: QpStructure, fixed: np.ndarray, target: np.ndarray, c: _Constraints,
              own: np.ndarray, track_p: np.ndarray, velocity: np.ndarray, now: float) -> None:
        """Refill the QP's q, A's data and b for this period (see :mod:`agent.qp`)."""
        self.qp.fill_cost(st, fixed, target)
        self.qp.fill_limits(st, fixed)
        if c.k:
            self.qp.fill_neighbours(st, c.w, c.beta, c.first)
        commitment = self.commitment
        if commitment.n:  # the commitment rows are b's tail
            tail = st.b[len(st.b) - commitment.n_rows :]
            if self.prev_plan is None:
                commitment.release(tail)
            else:
                # the new plan starts at the measured state: it may keep the tracking error
                # the drone has now (position, and velocity carried over tau) on top
                track_v = np.abs(velocity - self._velocity_of(self.prev_plan, now))
                commitment.fill(tail, own, fixed, track_p, track_v)

    def _result(self, sol: QpSolution, fixed: np.ndarray, now: float, c: _Constraints,
                deadlock: bool, qp_ms: float, t_start: float) -> PlanResult:
        """The plan from the QP's solution, or the braking fallback if it was not solved."""
        if sol.solved:
            slack_max = max(sol.slack_m, 0.0) if c.k else 0.0
            ctrl = self.layout.ctrl_of(fixed, sol.x)
            status = PlanStatus.OK
        else:
            ctrl = self.braking_ctrl(fixed)
            status = PlanStatus.FALLBACK
            slack_max = 0.0
        plan = Trajectory(ctrl=ctrl, t0=now, basis=self.basis)
        self.prev_plan = plan
        return PlanResult(plan=plan, status=status, solver_status=sol.status, qp_ms=qp_ms,
                          solve_ms=sol.solve_ms, step_ms=(self._timer() - t_start) * 1e3,
                          slack_max=slack_max, conflicts=c.k, deadlock=deadlock,
                          conflict_ids=c.ids, solver=sol.solver if sol.solved else "")

    def export_qp(self) -> dict[str, Any]:
        """The last QP as solved: P (upper triangle, CSC), q, A (CSC), b, the number of
        leading equality rows (none), the objective and the ids of the constrained
        neighbours in the order of their rows; ``A x + s = b``, s in R+^m. For benchmarks
        against other solvers."""
        if self._last is None:
            raise PlannerError("no QP solved yet")
        st, sol = self._last
        return {**st.export(), "obj": sol.obj, "ids": st.ids}

    def brake(self, position: np.ndarray, velocity: np.ndarray, now: float, *,
              conflicts: int = 0, deadlock: bool = False, conflict_ids: tuple[str, ...] = (),
              t_start: float | None = None) -> PlanResult:
        """The braking plan from the measured state (position [m], velocity [m/s]) at
        ``now`` [s], as a result with status ``BRAKE`` (no QP solved): for a neighbour too
        uncertain to plan around, or a lost radio."""
        t_start = self._timer() if t_start is None else t_start
        fixed = self.fixed_points(np.asarray(position, float), np.asarray(velocity, float))
        plan = Trajectory(ctrl=self.braking_ctrl(fixed), t0=now, basis=self.basis)
        self.prev_plan = plan
        return PlanResult(plan=plan, status=PlanStatus.BRAKE, solver_status="not run",
                          qp_ms=0.0, solve_ms=0.0, step_ms=(self._timer() - t_start) * 1e3,
                          slack_max=0.0, conflicts=conflicts, deadlock=deadlock,
                          conflict_ids=conflict_ids)

    def braking_ctrl(self, fixed: np.ndarray) -> np.ndarray:
        """The fallback (n_ctrl, 3) [m]: keep the measured position and velocity (the pinned
        points ``fixed``, (n_fixed, 3)), brake smoothly to a stop."""
        return self.braking.ctrl(fixed)

    def hover_plan(self, position: np.ndarray, now: float) -> Trajectory:
        """A plan that holds ``position`` [m] (before the first period, or when landed)."""
        ctrl = np.repeat(np.asarray(position, float)[None, :], self.config.n_ctrl, 0)
        return Trajectory(ctrl=ctrl, t0=now, basis=self.basis)
