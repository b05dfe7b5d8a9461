"""The planner's settings (:class:`PlannerConfig`) and its error type.

Units: m, s, m/s, m/s^2; per-axis tuples are (x, y, z) in the world frame. A scenario's
``[planner]`` table overrides these fields by name (:func:`agent.config.planner_config_for`).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from protocol.messages import (
    MAX_CTRL_PTS,
    MAX_DEGREE,
    MAX_HORIZON_S,
    MAX_RADIUS_M,
    MIN_HORIZON_S,
)

SOLVERS = ("auto", "daqp", "clarabel")  # PlannerConfig.solver


class PlannerError(Exception):
    """Bad planner configuration or input."""


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters. Units: m, s, m/s, m/s^2. Per-axis tuples are (x, y, z)."""

    degree: int = 3  # B-spline degree
    n_ctrl: int = 6  # control points per plan
    h: float = 0.2  # control period and sample spacing [s]
    n_samples: int = 15  # Np: samples over the horizon, horizon T = n_samples * h
    q: tuple[float, float, float] = (100.0, 100.0, 100.0)  # tracking weight Q [1/m^2]
    terminal_weight: float = 5.0  # extra weight on the last sample, as a multiple of Q
    r: tuple[float, float, float] = (50.0, 50.0, 50.0)  # acceleration weight R [s^4/m^2]
    cruise_weight: float = 500.0  # weight on |v - v_cruise|^2 at the samples [s^2/m^2]:
    # v_cruise runs along the straight line to the target and brakes to rest there; it keeps
    # detours and overshoots short (0: off, the paper's cost)
    cruise_fraction: float = 0.6  # v_cruise's speed: this fraction of the fastest speed the
    # per-axis v_max allows along the line ...
    cruise_decel: float = 0.8  # ... braking at this [m/s^2] to rest at the target
    eta: float = 100.0  # quadratic slack weight (paper eq. 19) [1/m^2]
    brake_extra_m: float = 0.35  # a constrained neighbour with more prediction uncertainty
    # than this [m] makes the agent brake to a stop instead of planning around it (with the
    # commitment: a plan about 1.15 s old)
    eta_linear: float = 1.0e6  # linear slack weight [1/m]: an exact penalty, so the soft
    # constraints give way only when no plan satisfies them (docs/architecture.md); it
    # exceeds the tracking cost's pull anywhere in the box
    v_max: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-axis speed limit [m/s]
    a_max: tuple[float, float, float] = (2.0, 2.0, 2.0)  # per-axis acceleration [m/s^2]
    bounds_min: tuple[float, float, float] = (-1.8, -1.8, 0.0)  # flight box, low corner [m]
    bounds_max: tuple[float, float, float] = (1.8, 1.8, 2.0)  # flight box, high corner [m]
    r_min: float = 0.3  # the distance no pair may come closer than [m]
    margin: float = 0.15  # planning radius is r_min + margin (tracking error, delay, noise)
    theta: tuple[float, float, float] = (1.0, 1.0, 1.0)  # ellipsoidal scaling (diagonal)
    detect_factor: float = 1.0  # a conflict is a predicted distance < detect_factor * r_plan
    guard_radius: float = 1.3  # also constrain neighbours predicted to pass within this [m]
    guard_face: str = "closest"  # guarded neighbours' face: at the "closest" predicted
    # approach (fast), or between the "current" positions (slower, never infeasible at rest,
    # which dense swarms need)
    tilt_deg: float = 10.0  # right-hand rule: every agent rotates every Voronoi normal by
    # this [deg] about +z; the same angle everywhere keeps each pair's half-planes parallel
    deadlock_window_s: float = 2.0  # no progress over this long [s] (planning all along),
    # with a neighbour constrained: a deadlock
    deadlock_progress_m: float = 0.05  # "progress" is getting this much closer to the goal
    deadlock_offset_m: float = 1.2  # while resolving, aim this far [m] beside the goal: far
    # enough for a drone in the middle of a dense jam to get out of it
    deadlock_hold_s: float = 2.0  # keep aiming beside the goal this long after detection [s]
    deadlock_escalate: bool = True  # a detection right after one that made no progress
    # tries the next escape of agent.deadlock.DEADLOCK_ESCAPES (right again, left, left and
    # over/under, right and over/under, ...): the right-hand rule alone can push a drone
    # stuck against a wall of hovering drones into that wall or the box's face
    # (docs/architecture.md, "Deadlock"); False: always the right-hand rule
    deadlock_climb_m: float = 0.1  # over/under: aim this far [m] inside the box's top/bottom
    yield_m: float = 0.3  # an agent within yield_m + 0.1 of its goal, with a neighbour
    # escaping a deadlock (plan status "escape") closer than yield_radius_m, aims this far
    # [m] from its goal, away from it: drones at their goals never move aside otherwise, and
    # one pushed outside a ring of them stays caged; 0: off
    yield_radius_m: float = 0.7  # escaping neighbours closer than this [m] are yielded to
    max_conflicts: int = 64  # neighbours constrained at most (nearest conflicts first)
    commit_accel: float = 0.3  # > 0: each new plan stays, per axis, within
    # commit_offset_m + commit_accel * tau^2 / 2 [m] (plus the tracking error it starts with)
    # of the previous plan at the first commit_samples samples (tau = s h): a bound on how far
    # a neighbour's unseen replans can have moved it, far below its speed bound times the
    # plan's age (docs/architecture.md, "Commitment"); [m/s^2]; 0: off
    commit_offset_m: float = 0.01  # the commitment's constant part [m]
    commit_samples: int = 5  # samples s = 1..commit_samples the commitment holds at
    pin_tolerance_m: float = 0.0  # a plan starts from the previous plan's state while the
    # measured state is within this [m] of it (velocity over one period), else from the
    # measured state (Planner.plan_start); 0: always from the measured state
    fast_settings: bool = True  # Clarabel's equilibration and iterative refinement off; a
    # QP that fails so is solved again with them on
    solver: str = "auto"  # the QP solver tried first: "daqp" (a dual active-set solver,
    # warm-started from the previous period's active set), "clarabel" (interior point), or
    # "auto": DAQP when the daqp package is installed, else Clarabel. Clarabel solves any
    # QP the first solver fails (agent.qp_structure)

    @property
    def horizon_s(self) -> float:
        """Plan length T = n_samples * h [s]."""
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
        """Raise :class:`PlannerError` naming every invalid setting."""
        if self.degree != 3 and self.n_ctrl < self.degree + 1:
            raise PlannerError("n_ctrl must be at least degree + 1")
        checks = {
            "h": self.h > 0,
            "n_samples": self.n_samples >= 2,
            # the layout its plans carry must be one the wire takes (protocol.messages)
            "n_ctrl": self.n_ctrl <= MAX_CTRL_PTS,
            "degree": self.degree <= MAX_DEGREE,
            "n_samples * h": MIN_HORIZON_S <= self.horizon_s <= MAX_HORIZON_S,
            "eta": self.eta > 0,
            "r_min": self.r_min > 0,
            "margin": self.margin >= 0,
            # the radius its plans carry must be one the wire takes (protocol.messages)
            "r_min + margin": self.r_min + self.margin <= MAX_RADIUS_M,
            "pin_tolerance_m": self.pin_tolerance_m >= 0,
            "v_max": all(v > 0 for v in self.v_max),
            "a_max": all(a > 0 for a in self.a_max),
            "theta": all(t > 0 for t in self.theta),
            "bounds": all(lo < hi for lo, hi in zip(self.bounds_min, self.bounds_max, strict=True)),
            "max_conflicts": self.max_conflicts >= 0,
            "guard_face": self.guard_face in ("closest", "current"),
            "cruise_weight": self.cruise_weight >= 0,
            "cruise_fraction": 0 < self.cruise_fraction <= 1,
            "cruise_decel": self.cruise_decel > 0,
            "commit_accel": self.commit_accel >= 0,
            "commit_offset_m": self.commit_offset_m >= 0,
            "commit_samples": 1 <= self.commit_samples <= self.n_samples,
            "deadlock_climb_m": (0 <= self.deadlock_climb_m
                                 <= 0.5 * (self.bounds_max[2] - self.bounds_min[2])),
            "yield_m": self.yield_m >= 0,
            "yield_radius_m": self.yield_radius_m > 0,
            "solver": self.solver in SOLVERS,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            solvers = f" (solver: one of {', '.join(SOLVERS)})" if "solver" in bad else ""
            raise PlannerError(f"invalid planner settings: {', '.join(bad)}{solvers}")
        if self.solver == "daqp" and importlib.util.find_spec("daqp") is None:
            raise PlannerError("planner solver 'daqp' needs the daqp package (pip install "
                               "daqp), or solver = 'clarabel' or 'auto'")
        if self.degree < 2 or self.n_ctrl < self.degree + 1:
            raise PlannerError(f"degree {self.degree} with n_ctrl {self.n_ctrl} is not supported")
