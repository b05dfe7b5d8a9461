"""The paper's distributed MPC planner as a pure object (no I/O, no clock, no globals).

Each period the agent calls :meth:`Planner.plan` with its measured state, its goal, the
predictions of its neighbours at the planner's sample times, and the current time. The
planner solves one small QP with Clarabel over the free control points of a clamped cubic
B-spline and returns the new plan (control points and start time) with diagnostics.

Decision variables: the free control points per axis (the first ``n_fixed`` points are
pinned by continuity with the measured position and velocity) and one slack per
neighbour in conflict. The sparsity structure is built once per number of conflicts and
reused; each period only ``q``, ``A``'s data and ``b`` are refilled in place.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import clarabel
import numpy as np
from scipy import sparse

from agent.bspline import SplineBasis
from agent.bvc import select_constraints


class PlannerError(Exception):
    """Bad planner configuration or input."""


class SolverError(PlannerError):
    """Clarabel did not solve the QP; ``status`` is Clarabel's status name."""

    def __init__(self, status: str, message: str = "") -> None:
        super().__init__(message or f"QP not solved: {status}")
        self.status = status


class PlanStatus(enum.StrEnum):
    OK = "ok"  # the QP was solved
    FALLBACK = "fallback"  # the QP failed: brake smoothly to a stop from the measured state
    BRAKE = "brake"  # a nearby neighbour's plan is too old to trust: brake to a stop


# Escapes tried in turn by an agent stalled again right after a detection that made no
# progress (the first detection uses the right-hand rule): (side of the goal direction,
# +1 right / -1 left; also fly over or under the others). The right-hand rule is tried
# twice first: going left at once cost 1-4 s on antipodal:24 to :48 (fast simulator).
DEADLOCK_ESCAPES: tuple[tuple[float, bool], ...] = ((1.0, False), (-1.0, False),
                                                    (-1.0, True), (1.0, True))


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters. Units: m, s, m/s, m/s^2. Per-axis tuples are (x, y, z)."""

    degree: int = 3
    n_ctrl: int = 6
    h: float = 0.2  # control period and sample spacing [s]
    n_samples: int = 15  # Np: samples over the horizon, horizon T = n_samples * h
    q: tuple[float, float, float] = (100.0, 100.0, 100.0)  # tracking weight Q
    terminal_weight: float = 5.0  # extra weight on the last sample, as a multiple of Q
    r: tuple[float, float, float] = (50.0, 50.0, 200.0)  # acceleration weight R
    eta: float = 100.0  # quadratic slack weight (paper eq. 19)
    brake_extra_m: float = 0.35  # a constrained neighbour this uncertain (with the
    # commitment below a plan ~1.15 s old; with the speed rule 0.2 s past the staleness bound
    # at 1.73 m/s) makes the agent brake to a stop instead
    eta_linear: float = 1.0e6  # linear slack weight: an exact penalty, so the soft
    # constraints give way only when no plan satisfies them (see docs/architecture.md); it
    # must exceed the tracking cost's pull (1e4 did not, 3 m from the goal)
    v_max: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-axis speed limit [m/s]
    a_max: tuple[float, float, float] = (2.0, 2.0, 2.0)  # per-axis acceleration [m/s^2]
    bounds_min: tuple[float, float, float] = (-1.8, -1.8, 0.0)
    bounds_max: tuple[float, float, float] = (1.8, 1.8, 2.0)
    r_min: float = 0.3  # the distance no pair may come closer than [m]
    margin: float = 0.15  # planning radius is r_min + margin (tracking error, delay, noise)
    theta: tuple[float, float, float] = (1.0, 1.0, 1.0)  # ellipsoidal scaling (diagonal)
    detect_factor: float = 1.0  # a conflict is a predicted distance < detect_factor * r_plan
    guard_radius: float = 1.3  # also constrain neighbours predicted to pass within this [m]
    guard_face: str = "closest"  # guarded neighbours' face: at the "closest" predicted
    # approach (fast), or between the "current" positions (slower, safe in dense swarms)
    tilt_deg: float = 20.0  # right-hand rule: every agent rotates every Voronoi normal by
    # this about +z; the same angle everywhere keeps each pair's half-planes parallel
    deadlock_window_s: float = 2.0  # no progress over this long (planning all along), with a
    # neighbour constrained: deadlock
    deadlock_progress_m: float = 0.05  # "progress" is getting this much closer to the goal
    deadlock_offset_m: float = 1.2  # while resolving, aim this far to the right of the goal
    # (0.6 m left 33 of 64 drones jammed in the centre: tests/data/jam-64.toml)
    deadlock_hold_s: float = 2.0  # keep aiming to the right this long after detection
    deadlock_escalate: bool = True  # a detection right after one that made no progress
    # tries the next escape of DEADLOCK_ESCAPES (right again, left, left and over/under,
    # right and over/under, ...): the right-hand rule alone pushed a drone stuck against a
    # wall of hovering drones into that wall or the box's face (3 of 90 perturbed jams,
    # docs/architecture.md "Deadlock"); False: always the right-hand rule
    deadlock_climb_m: float = 0.1  # over/under: aim this far inside the box's top/bottom
    yield_m: float = 0.3  # an agent within yield_m + 0.1 of its goal, with a neighbour
    # escaping a deadlock (plan status "escape") closer than yield_radius_m, aims this far
    # from its goal, away from it: drones at their goals never move aside otherwise, and
    # one pushed outside a ring of them stays caged (tests/data/cage-64.toml); 0: off
    yield_radius_m: float = 0.7
    max_conflicts: int = 64  # neighbours constrained at most (nearest conflicts first)
    commit_accel: float = 0.3  # > 0: each new plan stays, per axis, within
    # commit_offset_m + commit_accel * tau^2 / 2 (plus the tracking error it starts with) of
    # the previous plan at the first commit_samples samples (tau = s h): a bound on how far a
    # neighbour's unseen replans can have moved it, far below its speed bound times the
    # plan's age (see docs/architecture.md, "Commitment"); 0: off
    commit_offset_m: float = 0.01
    commit_samples: int = 5
    fast_settings: bool = True  # equilibration and iterative refinement off (re-solve if needed)

    @property
    def horizon_s(self) -> float:
        return self.n_samples * self.h

    @property
    def commitment(self) -> tuple[float, float, float] | None:
        """(h, offset, accel) for :class:`agent.neighbours.NeighbourTable`: what a neighbour
        planning with these settings promises about its replans; None when off."""
        return (self.h, self.commit_offset_m, self.commit_accel) if self.commit_accel > 0 \
            else None

    @property
    def r_plan(self) -> float:
        """Radius [m] the planner keeps between agents: r_min plus the margin."""
        return self.r_min + self.margin

    def validate(self) -> None:
        if self.degree != 3 and self.n_ctrl < self.degree + 1:
            raise PlannerError("n_ctrl must be at least degree + 1")
        checks = {
            "h": self.h > 0,
            "n_samples": self.n_samples >= 2,
            "eta": self.eta > 0,
            "r_min": self.r_min > 0,
            "margin": self.margin >= 0,
            "v_max": all(v > 0 for v in self.v_max),
            "a_max": all(a > 0 for a in self.a_max),
            "theta": all(t > 0 for t in self.theta),
            "bounds": all(lo < hi for lo, hi in zip(self.bounds_min, self.bounds_max, strict=True)),
            "max_conflicts": self.max_conflicts >= 0,
            "guard_face": self.guard_face in ("closest", "current"),
            "commit_accel": self.commit_accel >= 0,
            "commit_offset_m": self.commit_offset_m >= 0,
            "commit_samples": 1 <= self.commit_samples <= self.n_samples,
            "deadlock_climb_m": (0 <= self.deadlock_climb_m
                                 <= 0.5 * (self.bounds_max[2] - self.bounds_min[2])),
            "yield_m": self.yield_m >= 0,
            "yield_radius_m": self.yield_radius_m > 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise PlannerError(f"invalid planner settings: {', '.join(bad)}")
        if self.degree < 2 or self.n_ctrl < self.degree + 1:
            raise PlannerError(f"degree {self.degree} with n_ctrl {self.n_ctrl} is not supported")


class NeighbourPrediction(NamedTuple):
    """What agent i knows of neighbour j, at the planner's sample times.

    positions: predicted positions [m], shape (n_samples + 1, 3), at now + s*h, s = 0..Np.
    extra_m: uncertainty of that prediction (stale plan) [m], taken wholly by i.
    cooperative: False for a neighbour that no longer plans (lost, landed): a fixed obstacle.
    escaping: its plan was made resolving a deadlock (status ``escape``).

    A named tuple (like agent.neighbours.NeighbourPlan); the agent's loop and the fast
    simulator pass the planner a :class:`NeighbourSet` instead, which gives these on demand.
    """

    id: str
    positions: np.ndarray
    extra_m: float = 0.0
    cooperative: bool = True
    escaping: bool = False


class NeighbourSet:
    """Every neighbour's :class:`NeighbourPrediction` in columns, as the planner takes them
    (:meth:`agent.neighbours.NeighbourTable.prediction_set` makes one per period without a
    tuple per neighbour; a 64-drone swarm's agent has 63 of them).

    ids: the neighbours' ids; positions (n, n_samples + 1, 3) [m]; extra (n,) [m];
    cooperative, escaping (n,) bool (as in :class:`NeighbourPrediction`); t0 (n,) [s]: when
    each cooperative neighbour's plan started (NaN for a fixed obstacle). Iterating or
    indexing gives :class:`NeighbourPrediction` tuples.

    A set made for a :class:`Reach` leaves out the neighbours that cannot shape the plan;
    ``known`` still counts every neighbour and ``oldest_t0`` [s] is the earliest start of
    every cooperative one's plan (inf if none)."""

    __slots__ = (
        "cooperative",
        "escaping",
        "extra",
        "ids",
        "known",
        "oldest_t0",
        "positions",
        "t0",
    )

    def __init__(self, ids: list[str], positions: np.ndarray, extra: np.ndarray,
                 cooperative: np.ndarray, escaping: np.ndarray, t0: np.ndarray,
                 known: int | None = None, oldest_t0: float | None = None) -> None:
        self.ids, self.positions, self.extra = ids, positions, extra
        self.cooperative, self.escaping, self.t0 = cooperative, escaping, t0
        self.known = len(ids) if known is None else known
        if oldest_t0 is None:
            coop = t0[cooperative]
            oldest_t0 = float(coop.min()) if len(coop) else math.inf
        self.oldest_t0 = oldest_t0

    @classmethod
    def of(cls, items: Sequence[NeighbourPrediction] | NeighbourSet,
           n_samples: int = 0) -> NeighbourSet:
        """``items`` as a set (itself if it is one); ``n_samples``: the samples per
        prediction, for an empty set."""
        if isinstance(items, NeighbourSet):
            return items
        if not items:
            return cls.empty(n_samples)
        return cls([nb.id for nb in items], np.stack([nb.positions for nb in items]),
                   np.array([nb.extra_m for nb in items], dtype=float),
                   np.array([nb.cooperative for nb in items], dtype=bool),
                   np.array([nb.escaping for nb in items], dtype=bool),
                   np.full(len(items), np.nan))

    @classmethod
    def empty(cls, n_samples: int) -> NeighbourSet:
        return cls([], np.zeros((0, n_samples, 3)), np.zeros(0), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool), np.zeros(0))

    @classmethod
    def concat(cls, parts: Sequence[NeighbourSet]) -> NeighbourSet:
        known = sum(p.known for p in parts)
        oldest = min((p.oldest_t0 for p in parts), default=math.inf)
        full = [p for p in parts if len(p)] or list(parts[:1])
        if len(full) == 1 and full[0].known == known:
            return full[0]
        return cls([i for p in full for i in p.ids],
                   np.concatenate([p.positions for p in full]),
                   np.concatenate([p.extra for p in full]),
                   np.concatenate([p.cooperative for p in full]),
                   np.concatenate([p.escaping for p in full]),
                   np.concatenate([p.t0 for p in full]), known, oldest)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, j: int) -> NeighbourPrediction:
        return NeighbourPrediction(self.ids[j], self.positions[j], float(self.extra[j]),
                                   bool(self.cooperative[j]), bool(self.escaping[j]))

    def __iter__(self) -> Iterator[NeighbourPrediction]:
        return map(self.__getitem__, range(len(self.ids)))


class Reach(NamedTuple):
    """Which neighbours a plan can be shaped by (:meth:`Planner.reach`): the box
    ``lo``..``hi`` [m] around the agent's own predicted positions, and the radii within
    which a neighbour's prediction is looked at (``radius``, in the scaled distance
    ``||d / theta||``: the larger of the conflict and guard radii, plus the neighbour's
    extra radius; ``yield_radius`` [m]: escaping neighbours). A neighbour whose predicted
    positions all lie in a box farther than both is never constrained and never yielded
    to, so the neighbour table skips it (:meth:`keep`)."""

    lo: np.ndarray
    hi: np.ndarray
    theta: np.ndarray
    radius: float
    yield_radius: float

    def keep(self, lo: np.ndarray, hi: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """For neighbours whose predictions lie in the boxes ``lo``..``hi`` (k, 3) [m],
        with extra radii ``extra`` (k,): which may shape the plan (k,) bool."""
        gap = np.maximum(0.0, np.maximum(lo - self.hi, self.lo - hi))  # (k, 3) [m]
        scaled = gap / self.theta
        r = self.radius + extra + 1e-9
        return ((np.einsum("kd,kd->k", scaled, scaled) < r * r)
                | (np.einsum("kd,kd->k", gap, gap) < self.yield_radius ** 2))


@dataclass(frozen=True)
class Plan:
    """A planned trajectory: clamped B-spline control points [m] shape (n_ctrl, 3) starting
    at ``t0`` [s] on the caller's clock."""

    ctrl: np.ndarray
    t0: float
    basis: SplineBasis

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration at absolute time ``t`` [s]."""
        return self.basis.evaluate(self.ctrl, t - self.t0)

    def positions_at(self, times: np.ndarray) -> np.ndarray:
        """Positions [m] at absolute times (k,), shape (k, 3); held at the end point."""
        return self.basis.basis(np.asarray(times) - self.t0) @ self.ctrl


@dataclass(frozen=True)
class PlanResult:
    plan: Plan
    status: PlanStatus
    solver_status: str
    qp_ms: float  # Clarabel data update + solve, wall time [ms]
    solve_ms: float  # Clarabel's own solve time [ms]
    step_ms: float  # assembly + solve + unpacking
    slack_max: float
    conflicts: int
    deadlock: bool
    conflict_ids: tuple[str, ...] = ()

    @property
    def flown_status(self) -> str:
        """The status a flying agent's plan carries on the wire (protocol PlanStatus):
        ``escape`` for a solved plan made resolving a deadlock (neighbours at their goals
        make room), else ``status``. Shared by the agent and the fast simulator."""
        return "escape" if self.deadlock and self.status == PlanStatus.OK else str(self.status)


BRAKE_SPEED_WEIGHT = 12.0  # braking plan: weight of sampled speed against acceleration; the
# largest that keeps its acceleration control points within 2 m/s^2 from 1 m/s per axis
# (stops in 0.35 m from 1 m/s; the earlier 4.0 took 0.57 m)
SLACK_UNIT = 0.01  # the solver's slack variables are in units of 1 cm: with the 1e6 linear
# weight in metres the slack columns dwarf the rest and Clarabel needs ~30 % more iterations
# (at 7 conflicts 0.263 -> 0.138 ms median, same optimum)
COST_SCALE = 1e-3  # objective scaling for the solver (see Planner.__init__)
COMMIT_YIELD_M = 0.05  # a plan that needs more slack than this [m] with the commitment is
# solved again without it (the separation wins over the commitment)

# Structure templates shared by every planner of the same configuration in this process
# (the fast simulator runs many); each planner still owns its Clarabel solver.
_TEMPLATES: dict[tuple[PlannerConfig, int], tuple] = {}  # type: ignore[type-arg]
TEMPLATE_MIN_K = 8  # the smallest template built row by row; fewer conflicts are cut from it


@dataclass
class _QpStructure:
    """One Clarabel solver with a fixed sparsity pattern for ``k`` conflicts."""

    k: int
    solver: clarabel.DefaultSolver
    a_data: np.ndarray  # A's nonzeros in CSC order, refilled each period
    b: np.ndarray  # constraint right-hand side, refilled each period
    q: np.ndarray  # linear cost, refilled each period
    nb_pos: np.ndarray  # (k, n_free, 3): index into a_data of w's coefficients
    a_matrix: sparse.csc_matrix  # pattern holder for re-solves with default settings
    p: sparse.csc_matrix  # constant Hessian, upper triangle
    cones: list
    n_box_pos_end: int  # rows before the velocity/acceleration block


class Planner:
    """Build once with a config, then call :meth:`plan` every period."""

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = cfg = config or PlannerConfig()
        cfg.validate()
        self.basis = SplineBasis(cfg.degree, cfg.n_ctrl, cfg.horizon_s)
        n = cfg.n_ctrl
        self.n_fixed = 2  # position and velocity continuity (C1); see docs/architecture.md
        # Plans end at rest: the last two control points coincide, so the decision variables
        # are the free points but the last, y, with P_free = E @ y.
        nf_full = n - self.n_fixed
        self._E = np.eye(nf_full)[:, : nf_full - 1]
        self._E[-1, -1] = 1.0
        self.n_free = nf = nf_full - 1
        self.sample_times = np.arange(cfg.n_samples + 1) * cfg.h  # s = 0..Np
        self._theta = np.asarray(cfg.theta, dtype=float)
        self._lb = np.asarray(cfg.bounds_min, dtype=float)
        self._ub = np.asarray(cfg.bounds_max, dtype=float)
        self._vmax = np.asarray(cfg.v_max, dtype=float)
        self._amax = np.asarray(cfg.a_max, dtype=float)

        ts = self.sample_times[1:]
        bpos = self.basis.basis(ts)  # (Np, n)
        bacc = self.basis.basis(self.sample_times, 2)  # (Np + 1, n)
        weights = np.ones(cfg.n_samples)
        weights[-1] += cfg.terminal_weight
        E = self._E
        bf, bx = bpos[:, self.n_fixed :] @ E, bpos[:, : self.n_fixed]
        nc = cfg.commit_samples if cfg.commit_accel > 0 else 0
        self._n_commit = nc
        self._commit_f, self._commit_x = bf[:nc], bx[:nc]  # samples s = 1..nc
        tau = self.sample_times[1 : nc + 1]
        self._commit_tau = tau
        self._commit_delta = cfg.commit_offset_m + 0.5 * cfg.commit_accel * tau * tau
        af, ax = bacc[:, self.n_fixed :] @ E, bacc[:, : self.n_fixed]
        # Cost per axis a: 0.5 x'H_a x + (G_a @ Pfix_a + hvec_a * g_a)' x
        self._hess = []
        self._g_fix = []
        self._g_goal = []
        for a in range(3):
            qa, ra = cfg.q[a], cfg.r[a]
            self._hess.append(2.0 * (qa * bf.T @ (weights[:, None] * bf) + ra * af.T @ af))
            self._g_fix.append(2.0 * (qa * bf.T @ (weights[:, None] * bx) + ra * af.T @ ax))
            self._g_goal.append(-2.0 * qa * bf.T @ weights)
        # first control point that shapes the trajectory from each sample on
        self._segment_first_point = np.array(
            [self.basis.segment_of(t) for t in self.sample_times], dtype=int)
        self._all_points_shape_all = bool(np.all(self._segment_first_point <= self.n_fixed))
        # The whole objective is scaled by COST_SCALE before Clarabel sees it: with
        # equilibration off, the raw weights (Q = 100 over 15 samples) cost ~5 extra
        # interior-point iterations; scaling changes no minimizer.
        self._g_fix_all = COST_SCALE * np.stack(self._g_fix)  # (3, nf, n_fixed)
        self._g_goal_all = COST_SCALE * np.stack(self._g_goal)  # (3, nf)
        # Dynamic limits on control points (convex hull): rows on the free points.
        vm, am = self.basis.vel_map, self.basis.acc_map
        vm_y, am_y = vm[:, self.n_fixed :] @ E, am[:, self.n_fixed :] @ E
        self._vel_rows = [i for i in range(vm.shape[0]) if np.any(np.abs(vm_y[i]) > 1e-12)]
        self._acc_rows = [i for i in range(am.shape[0]) if np.any(np.abs(am_y[i]) > 1e-12)]
        self._vf, self._vx = vm_y[self._vel_rows], vm[self._vel_rows, : self.n_fixed]
        self._af, self._ax = am_y[self._acc_rows], am[self._acc_rows, : self.n_fixed]
        # both blocks together: rows of (velocity points, acceleration points), per axis
        self._dyn_f = np.vstack([self._vf, self._af])
        self._dyn_x = np.vstack([self._vx, self._ax])
        self._dyn_lim = np.concatenate([
            np.repeat(self._vmax[:, None], len(self._vel_rows), axis=1),
            np.repeat(self._amax[:, None], len(self._acc_rows), axis=1)], axis=1)  # (3, rows)
        # Braking fallback: the free points minimizing acceleration and sampled speed,
        # with position and velocity pinned; a fixed linear map of the pinned points.
        bvel = self.basis.basis(self.sample_times, 1)
        vf, vx = bvel[:, self.n_fixed :] @ E, bvel[:, : self.n_fixed]
        w = BRAKE_SPEED_WEIGHT
        hb = af.T @ af + w * vf.T @ vf + 1e-9 * np.eye(nf)
        self._brake = -np.linalg.solve(hb, af.T @ ax + w * vf.T @ vx)  # (nf, n_fixed)
        self._dyn_pm = np.empty((*self._dyn_lim.shape, 2))  # b's dynamic rows, per period
        self._commit_pm = np.empty((3, nc, 2))  # b's commitment rows, per period
        self._structs: dict[int, _QpStructure] = {}
        self._settings = self._make_settings(cfg.fast_settings)
        self._robust_settings = self._make_settings(False)
        # deadlock detection state
        self._progress: deque[tuple[float, float]] = deque()
        self._deadlock_until = -math.inf
        self._deadlock_level = 0  # detections in a row without progress in between
        self._escape_from: float | None = None  # distance to the goal the escape began at
        self._progress_goal: tuple[float, ...] = ()  # the goal the progress is measured to
        self.deadlocks = 0  # stalls detected so far (each starts an escape)
        self.yields = 0  # periods spent making room for an escaping neighbour
        self.prev_plan: Plan | None = None
        self._own_offset = math.nan
        self._own_basis = np.zeros((len(self.sample_times), n))
        self._own_memo: tuple[float, Plan, np.ndarray] | None = None
        self._last: tuple[_QpStructure, np.ndarray] | None = None
        self._last_obj = float("nan")
        self.commit_yields = 0  # replans that dropped the commitment to keep the separation

    # ------------------------------------------------------------------ structure
    @staticmethod
    def _make_settings(fast: bool) -> clarabel.DefaultSettings:
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False
        s.input_sparse_dropzeros = False
        s.max_iter = 100
        if fast:
            s.equilibrate_enable = False
            s.iterative_refinement_enable = False
        return s

    def _n_box_rows(self) -> int:
        nf = self.n_free
        return 3 * 2 * (nf + len(self._vel_rows) + len(self._acc_rows))

    def _structure(self, k: int) -> _QpStructure:
        st = self._structs.get(k)
        if st is not None:
            return st
        a_data0, a_csc, p, cones, nb_entries, b0 = self._template(k)
        a_data = a_data0.copy()
        b = b0.copy()
        q = np.zeros(a_csc.shape[1])
        a_mat = sparse.csc_matrix((a_data.copy(), a_csc.indices, a_csc.indptr), shape=a_csc.shape)
        solver = clarabel.DefaultSolver(p, q, a_mat, b, cones, self._settings)
        st = _QpStructure(k, solver, a_data, b, q, nb_entries, a_csc, p, cones,
                          6 * self.n_free)
        self._structs[k] = st
        return st

    def _template(self, k: int) -> tuple:  # type: ignore[type-arg]
        """The QP's fixed parts for ``k`` conflicts (see :meth:`_build_template`), cut from
        the template for the next power of two (at least :data:`TEMPLATE_MIN_K`), which is
        built once per configuration in this process. A drone in a dense swarm meets a new
        number of conflicts every few periods (27 different ones per drone in antipodal:64);
        building A row by row took about 2 ms each time, cutting it takes a tenth of that."""
        key = (self.config, k)
        tmpl = _TEMPLATES.get(key)
        if tmpl is not None:
            return tmpl
        big = max(TEMPLATE_MIN_K, 1 << max(k - 1, 0).bit_length())
        full = _TEMPLATES.get((self.config, big))
        if full is None:
            full = _TEMPLATES[(self.config, big)] = self._build_template(big)
        tmpl = _TEMPLATES[key] = full if k == big else self._cut_template(full, big, k)
        return tmpl

    def _cut_template(self, full: tuple, big: int, k: int) -> tuple:  # type: ignore[type-arg]
        """The template for ``k`` conflicts out of the one for ``big`` >= k: drop the rows and
        slack columns of neighbours k..big-1 and keep the order of everything else (so the
        result equals :meth:`_build_template` for ``k``, entry for entry)."""
        a_data0, a_csc, p, _, nb_entries, b0 = full
        nf = self.n_free
        r_nb = self._n_box_rows()  # neighbour rows start here; big * nf of them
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
        return (a_data, a_k, p_k, [clarabel.NonnegativeConeT(keep.size)],
                new_entry[nb_entries[:k]], b0[keep])

    def _build_template(
        self, k: int
    ) -> tuple[np.ndarray, sparse.csc_matrix, sparse.csc_matrix, list, np.ndarray, np.ndarray]:
        """The QP's fixed parts for ``k`` constrained neighbours: A's pattern and constant
        data, P, the cones, where the neighbour coefficients go, b's constant part."""
        nf = self.n_free
        nx = 3 * nf + k
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        r = 0

        def var(axis: int, f: int) -> int:
            return axis * nf + f


        # position box: x <= ub, -x <= -lb
        for a in range(3):
            for f in range(nf):
                for sign in (1.0, -1.0):
                    rows.append(r)
                    cols.append(var(a, f))
                    vals.append(sign)
                    r += 1
        # velocity and acceleration control points: +-(M_free x) <= limit -+ M_fix p
        mat = self._dyn_f
        for a in range(3):
            for i in range(mat.shape[0]):
                for sign in (1.0, -1.0):
                    for f in range(nf):
                        if mat[i, f] != 0.0:
                            rows.append(r)
                            cols.append(var(a, f))
                            vals.append(sign * mat[i, f])
                    r += 1
        # neighbours: w . P_f - eps_j <= beta_j, then -eps_j <= 0
        nb_entries = np.zeros((k, nf, 3), dtype=int)
        nb_marks = []
        for j in range(k):
            for f in range(nf):
                for a in range(3):
                    rows.append(r)
                    cols.append(var(a, f))
                    vals.append(1.0)  # structural: refilled each period
                    nb_marks.append((j, f, a, len(vals) - 1))
                rows.append(r)
                cols.append(3 * nf + j)
                vals.append(-SLACK_UNIT)
                r += 1
        for j in range(k):
            rows.append(r)
            cols.append(3 * nf + j)
            vals.append(-1.0)
            r += 1
        # commitment: +-(position of the free points at sample s) <= delta_s -+ the rest
        for a in range(3):
            for i in range(self._n_commit):
                for sign in (1.0, -1.0):
                    for f in range(nf):
                        if self._commit_f[i, f] != 0.0:
                            rows.append(r)
                            cols.append(var(a, f))
                            vals.append(sign * self._commit_f[i, f])
                    r += 1
        m = r
        # Map each (row, col) entry to its place in CSC data, using markers.
        markers = np.arange(1, len(vals) + 1, dtype=float)
        coo = sparse.coo_matrix((markers, (rows, cols)), shape=(m, nx))
        a_csc = coo.tocsc()
        a_csc.sort_indices()
        order = np.empty(len(vals), dtype=int)
        order[a_csc.data.astype(int) - 1] = np.arange(len(vals))
        a_data = np.empty(len(vals))
        a_data[order] = np.asarray(vals, dtype=float)
        for j, f, a, e in nb_marks:
            nb_entries[j, f, a] = order[e]
        a_csc = sparse.csc_matrix((a_data.copy(), a_csc.indices, a_csc.indptr), shape=(m, nx))
        # Hessian (constant): block diagonal per axis + 2*eta on slacks; upper triangle.
        blocks = [sparse.csc_matrix(COST_SCALE * h) for h in self._hess]
        blocks.append(sparse.identity(k, format="csc")
                      * (2.0 * self.config.eta * COST_SCALE * SLACK_UNIT ** 2))
        p = sparse.triu(sparse.block_diag(blocks, format="csc")).tocsc()
        b = np.zeros(m)
        b[: 6 * nf] = np.stack([np.repeat(self._ub, nf), -np.repeat(self._lb, nf)],
                                     axis=-1).ravel()
        cones = [clarabel.NonnegativeConeT(m)]
        return a_data, a_csc, p, cones, nb_entries, b

    # ------------------------------------------------------------------ planning
    def fixed_points(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Control points pinned by the measured state, shape (n_fixed, 3)."""
        c = self.basis.vel_map[0, 1]  # start velocity = c * (P1 - P0)
        return np.array([position, position + velocity / c])

    def own_prediction(self, now: float, position: np.ndarray) -> np.ndarray:
        """The agent's own predicted positions at now + s*h (its previous plan), (Np+1, 3)."""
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

    def reach(self, now: float, position: np.ndarray) -> Reach:
        """The :class:`Reach` of :meth:`plan` at ``now`` from ``position``: the box of the
        own prediction it compares the neighbours with."""
        own = self.own_prediction(now, position)
        own[0] = position
        cfg = self.config
        return Reach(own.min(axis=0), own.max(axis=0), self._theta,
                     max(cfg.detect_factor * cfg.r_plan, cfg.guard_radius),
                     cfg.yield_radius_m if cfg.yield_m > 0 else 0.0)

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
        t_start = time.perf_counter()
        cfg = self.config
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        goal = np.asarray(goal, dtype=float)
        if not math.isfinite(float(position.sum() + velocity.sum() + goal.sum())):
            raise PlannerError("non-finite state or goal")
        own = self.own_prediction(now, position)
        track_p = np.abs(position - own[0])  # tracking error against the previous plan
        own[0] = position
        tilt = math.radians(cfg.tilt_deg)
        r_plan = cfg.r_plan
        # Which neighbours to constrain: a predicted conflict (first sample closer than the
        # detection radius), or, not on a collision course but passing within the guard
        # radius: keep the whole new plan on our side of the face at the closest predicted
        # approach, so that no new plan can cut in between two replans.
        k = 0
        conflict_ids: tuple[str, ...] = ()
        if len(nbs):
            sel, first, w, beta = select_constraints(
                own, nbs.positions, nbs.extra, nbs.cooperative,
                detect_radius=cfg.detect_factor * r_plan, guard_radius=cfg.guard_radius,
                r_plan=r_plan, theta=self._theta, tilt_rad=tilt, max_count=cfg.max_conflicts,
                guard_at_current=cfg.guard_face == "current")
            k = len(sel)
            conflict_ids = tuple(nbs.ids[j] for j in sel.tolist())
        # a stall is a deadlock only with a neighbour in the way (one constrained)
        deadlock = self._update_deadlock(now, goal, float(np.linalg.norm(goal - position)),
                                         k > 0)
        if deadlock:
            target = self._deadlock_target(position, goal)
        elif cfg.yield_m > 0 and len(nbs):
            target = self._yield_target(position, goal, nbs)
        else:
            target = goal
        if k and float(nbs.extra[sel].max()) > cfg.brake_extra_m:
            # Too uncertain to plan around (a partition, a stalled link): stop, and let the
            # neighbours, who see this braking plan, keep clear. Both sides of a partition
            # stop; a one-sided stall leaves the other side flying around us.
            return self.brake(position, velocity, now, conflicts=k, deadlock=deadlock,
                              conflict_ids=conflict_ids, t_start=t_start)
        st = self._structure(k)
        fixed = self.fixed_points(position, velocity)
        nf = self.n_free
        # linear cost
        q = st.q
        q[3 * nf :] = cfg.eta_linear * COST_SCALE * SLACK_UNIT
        q[: 3 * nf] = (np.einsum("afx,xa->af", self._g_fix_all, fixed)
                       + self._g_goal_all * target[:, None]).ravel()
        # b: equality rows, position box, then velocity and acceleration control points
        b = st.b
        r = st.n_box_pos_end
        const = (self._dyn_x @ fixed).T  # (3, rows): pinned points' share of V and A points
        pm = self._dyn_pm  # (3, rows, 2): limit - const, limit + const
        np.subtract(self._dyn_lim, const, out=pm[..., 0])
        np.add(self._dyn_lim, const, out=pm[..., 1])
        b[r : r + pm.size] = pm.ravel()
        r += pm.size
        # neighbour rows: the free points that shape the trajectory from the conflict on
        # (for 6 control points, degree 3 and two pinned points: all free points)
        if k:
            if self._all_points_shape_all:  # the usual layout: every row on every free point
                st.a_data[st.nb_pos] = w[:, None, :]
                b[r : r + k * nf] = np.repeat(beta, nf)
            else:
                first_pt = self._segment_first_point[first]
                mask = (np.arange(nf)[None, :] + self.n_fixed) >= first_pt[:, None]  # (k, nf)
                st.a_data[st.nb_pos] = w[:, None, :] * mask[:, :, None]
                b[r : r + k * nf] = np.where(mask, beta[:, None], 1e6).ravel()
            r += k * nf
            b[r : r + k] = 0.0
        if self._n_commit:  # the commitment rows are b's tail
            r = len(b) - 6 * self._n_commit
            if self.prev_plan is None:
                b[r:] = 1e6
            else:
                # own[s] is the previous plan at now + s h; the pinned points' share moves
                rest = own[1 : self._n_commit + 1].T - (self._commit_x @ fixed).T
                # the new plan starts at the measured state: it may keep the tracking error
                # the drone has now (position, and velocity carried over tau) on top
                track_v = np.abs(velocity - self.prev_plan.sample(now)[1])
                dl = (self._commit_delta[None, :] + track_p[:, None]
                      + track_v[:, None] * self._commit_tau[None, :])
                pm = self._commit_pm  # (3, n_commit, 2): dl + rest, dl - rest
                np.add(dl, rest, out=pm[..., 0])
                np.subtract(dl, rest, out=pm[..., 1])
                b[r:] = pm.ravel()
        self._last = (st, q)
        t_qp = time.perf_counter()
        st.solver.update(q=q, A=st.a_data, b=b)
        sol = st.solver.solve()
        status = str(sol.status)
        if status not in ("Solved", "AlmostSolved") and self.config.fast_settings:
            a_csc = sparse.csc_matrix((st.a_data.copy(), st.a_matrix.indices, st.a_matrix.indptr),
                                      shape=st.a_matrix.shape)
            robust = clarabel.DefaultSolver(st.p, q, a_csc, b.copy(), st.cones,
                                            self._robust_settings)
            sol = robust.solve()
            status = str(sol.status)

        def slack_m(solution: Any) -> float:  # the largest slack of a solution [m]
            return SLACK_UNIT * float(np.max(np.asarray(solution.x)[3 * nf :]))

        if (self._n_commit and k and self.prev_plan is not None
                and status in ("Solved", "AlmostSolved") and slack_m(sol) > COMMIT_YIELD_M):
            # The commitment and the separation disagree: the separation wins. Re-solve
            # without the commitment rows and keep that plan if it needs less slack (its
            # neighbours' bound on this replan is then broken, a collision course is not).
            tail = b[-6 * self._n_commit :]
            kept = tail.copy()
            tail[:] = 1e6
            st.solver.update(b=b)
            free_sol = st.solver.solve()
            if (str(free_sol.status) in ("Solved", "AlmostSolved")
                    and slack_m(free_sol) < slack_m(sol)):
                sol = free_sol
                self.commit_yields += 1
            else:
                tail[:] = kept
        qp_ms = (time.perf_counter() - t_qp) * 1e3
        solve_ms = float(sol.solve_time) * 1e3
        self._last_obj = float(sol.obj_val)
        if status in ("Solved", "AlmostSolved"):
            x = np.asarray(sol.x)
            slack_max = max(SLACK_UNIT * float(np.max(x[3 * nf :])), 0.0) if k else 0.0
            free = self._E @ x[: 3 * nf].reshape(3, nf).T
            ctrl = np.concatenate((fixed, free))
            result_status = PlanStatus.OK
        else:
            ctrl = self.braking_ctrl(fixed)
            result_status = PlanStatus.FALLBACK
            slack_max = 0.0
        plan = Plan(ctrl=ctrl, t0=now, basis=self.basis)
        self.prev_plan = plan
        return PlanResult(
            plan=plan,
            status=result_status,
            solver_status=status,
            qp_ms=qp_ms,
            solve_ms=solve_ms,
            step_ms=(time.perf_counter() - t_start) * 1e3,
            slack_max=slack_max,
            conflicts=k,
            deadlock=deadlock,
            conflict_ids=conflict_ids,
        )

    def export_qp(self) -> dict[str, object]:
        """The last QP as solved: P (upper triangle, CSC), q, A (CSC), b and the number of
        leading equality rows (none); ``A x + s = b``, s in R+^m. For
        benchmarks against other solvers."""
        if self._last is None:
            raise PlannerError("no QP solved yet")
        st, q = self._last
        a = sparse.csc_matrix((st.a_data.copy(), st.a_matrix.indices, st.a_matrix.indptr),
                              shape=st.a_matrix.shape)
        return {"P": st.p.copy(), "q": q.copy(), "A": a, "b": st.b.copy(), "n_eq": 0,
                "obj": self._last_obj}

    def brake(self, position: np.ndarray, velocity: np.ndarray, now: float, *,
              conflicts: int = 0, deadlock: bool = False, conflict_ids: tuple[str, ...] = (),
              t_start: float | None = None) -> PlanResult:
        """The braking plan from the measured state, as a result with status ``brake`` (no
        QP solved): for a neighbour too uncertain to plan around, or a lost radio."""
        t_start = time.perf_counter() if t_start is None else t_start
        fixed = self.fixed_points(np.asarray(position, float), np.asarray(velocity, float))
        plan = Plan(ctrl=self.braking_ctrl(fixed), t0=now, basis=self.basis)
        self.prev_plan = plan
        return PlanResult(plan=plan, status=PlanStatus.BRAKE, solver_status="not run",
                          qp_ms=0.0, solve_ms=0.0, step_ms=(time.perf_counter() - t_start) * 1e3,
                          slack_max=0.0, conflicts=conflicts, deadlock=deadlock,
                          conflict_ids=conflict_ids)

    def braking_ctrl(self, fixed: np.ndarray) -> np.ndarray:
        """The fallback: keep the measured position and velocity, brake smoothly to a stop."""
        return np.vstack([fixed, self._E @ (self._brake @ fixed)])

    def hover_plan(self, position: np.ndarray, now: float) -> Plan:
        """A plan that holds ``position`` [m] (before the first period, or when landed)."""
        ctrl = np.repeat(np.asarray(position, float)[None, :], self.config.n_ctrl, 0)
        return Plan(ctrl=ctrl, t0=now, basis=self.basis)

    def _deadlock_target(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Right-hand rule for a stalled agent: aim to the right of the goal direction (seen
        from above). Stalled again right after (``deadlock_escalate``): the next escape of
        :data:`DEADLOCK_ESCAPES`. Only the target moves; the half-planes stay the same, so
        safety does not depend on the neighbours doing the same at the same time."""
        d = goal - position
        horiz = np.array([d[1], -d[0], 0.0])  # d rotated by -90 degrees about +z
        norm = float(np.linalg.norm(horiz))
        if norm < 1e-6:
            return goal
        cfg = self.config
        side, climb = 1.0, False  # the right-hand rule
        if cfg.deadlock_escalate and self._deadlock_level >= 2:
            side, climb = DEADLOCK_ESCAPES[(self._deadlock_level - 2) % len(DEADLOCK_ESCAPES)]
        target = goal + side * cfg.deadlock_offset_m * horiz / norm
        if climb:
            # over the wall from the box's upper half, under it from the lower half
            mid = 0.5 * (self._lb[2] + self._ub[2])
            target[2] = (self._ub[2] - cfg.deadlock_climb_m if position[2] >= mid
                         else self._lb[2] + cfg.deadlock_climb_m)
        return np.clip(target, self._lb, self._ub)

    def _yield_target(self, position: np.ndarray, goal: np.ndarray,
                      neighbours: Sequence[NeighbourPrediction] | NeighbourSet
                      ) -> np.ndarray:
        """At (or near) its goal, with escaping neighbours close by: ``yield_m`` from the
        goal, away from them (the mean of the unit directions), else the goal. Like the
        deadlock target, only the tracking target moves, never a half-plane."""
        cfg = self.config
        if float(np.linalg.norm(position - goal)) > cfg.yield_m + 0.1:
            return goal
        nbs = NeighbourSet.of(neighbours, len(self.sample_times))
        away = np.zeros(3)
        for j in np.flatnonzero(nbs.escaping & nbs.cooperative).tolist():
            d = position - nbs.positions[j, 0]
            n = float(np.linalg.norm(d))
            if 1e-6 < n < cfg.yield_radius_m:
                away += d / n
        n = float(np.linalg.norm(away))
        if n < 1e-6:
            return goal
        self.yields += 1
        return np.clip(goal + cfg.yield_m * away / n, self._lb, self._ub)

    def restart_progress(self) -> None:
        """Forget the progress window (the stall detection starts over; an escape under way
        and the escalation level stay): call it when the drone was not seen to follow its
        plans, e.g. planning from a state too old to be the drone's (a plant or telemetry
        outage). A window over such a gap would read the outage as a stall."""
        self._progress.clear()

    def _update_deadlock(self, now: float, goal: np.ndarray, dist: float,
                         in_conflict: bool) -> bool:
        """Whether this plan resolves a deadlock: one starts when the agent, with a neighbour
        constrained (``in_conflict``), got less than ``deadlock_progress_m`` closer to its
        goal over a whole ``deadlock_window_s`` (planning all along) and lasts
        ``deadlock_hold_s``. The window after an escape starts when the escape ends, and it
        is measured from the distance the escape began at: stalled again means the escape
        did not help (the next one escalates)."""
        cfg = self.config
        key = tuple(goal.tolist())
        if key != self._progress_goal:
            # a new goal (the first, or a mission's; or the hold before the run gives way to
            # the goal): progress toward the old one says nothing, and neither does its stall
            self._progress_goal = key
            self._progress.clear()
            self._deadlock_until = -math.inf
            self._deadlock_level = 0
            self._escape_from = None
        if self._progress and now - self._progress[-1][0] > 0.5 * cfg.deadlock_window_s:
            # no plan for a while (braked for radio loss, a stalled process): the drone did
            # not try to make progress, so the window says nothing about a deadlock
            self._progress.clear()
        if now < self._deadlock_until:
            return True  # escaping
        if self._escape_from is not None:
            # The escape is over. Judge it by a whole window of planning toward the goal
            # from here, against the distance it started from: its own motion (aside, or
            # around the goal: the target turns with the drone) is no stall, and counting
            # it as one chained escape to escape, which circled drones that nothing blocked
            # around their goals (docs/architecture.md, "Deadlock"). The window is empty:
            # emptied at the detection, nothing added while escaping.
            self._progress.append((now, self._escape_from))
            self._escape_from = None
            return False
        self._progress.append((now, dist))
        # Keep the newest entry at least a window old: the planning instants of a live
        # agent (measured state stamps) are never exact multiples of h, so dropping every
        # entry older than the window would leave less than a whole window, always, and the
        # agent would never see itself stalled (the Zenoh swarm's agents never did, before
        # session 12: docs/architecture.md, "Deadlock").
        edge = now - cfg.deadlock_window_s + 1e-9
        while len(self._progress) > 1 and self._progress[1][0] <= edge:
            self._progress.popleft()
        t0, d0 = self._progress[0]
        whole_window = t0 <= edge
        stalled = (whole_window and in_conflict and d0 - dist < cfg.deadlock_progress_m
                   and dist > cfg.r_plan)
        if stalled:
            self._deadlock_until = now + cfg.deadlock_hold_s
            self._deadlock_level += 1
            self.deadlocks += 1
            self._escape_from = dist
            self._progress.clear()
        elif whole_window:
            self._deadlock_level = 0  # a whole window with progress (or at the goal)
        return stalled


@dataclass
class PlannerStats:
    """Per-agent running figures for reports."""

    qp_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    fallbacks: int = 0
    slack_max: float = 0.0
