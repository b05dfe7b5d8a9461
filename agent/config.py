"""Planner settings for a scenario, shared by the agent process, the fast simulator and the
launcher (which checks them before it starts anything)."""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import Any

import numpy as np

from agent.error_budget import ErrorBudget, MarginChoice, authority_needed, derive_margin
from agent.planner_config import PlannerConfig
from protocol.scenario import Scenario, ScenarioError, typed_settings

MAX_FILL = 0.15  # the densest swarm flown: n balls of diameter r_plan in this share of the
# box. The fast simulator's crowded cases stay below 0.06 (antipodal:32), and paper-8 in
# 4 m/s gusts (0.2 with the margin they need) lost separation under slack

# a scenario's [planner] table overrides these, by name and of the same types
_DEFAULTS = {f.name: getattr(PlannerConfig(), f.name) for f in fields(PlannerConfig)}


def _check(overrides: dict[str, Any]) -> None:
    PlannerConfig(**overrides).validate()


def planner_overrides(scenario: Scenario) -> dict[str, Any]:
    """The scenario's [planner] table, typed as :class:`PlannerConfig`'s fields and valid
    over its defaults. An unknown key, a value of the wrong type or an invalid setting
    raises :class:`protocol.scenario.ScenarioError` naming the scenario's file, the field
    and the value."""
    return typed_settings(scenario.source, "planner", scenario.planner, _DEFAULTS, _check)


def margin_choice_for(scenario: Scenario, **overrides: Any) -> MarginChoice:
    """The margin and plan-start tolerance for ``scenario``'s vehicles
    (:func:`agent.error_budget.derive_margin` over the errors its ``[plant]`` table
    configures), at least the margin its [planner] table (or ``overrides``) sets."""
    cfg = {**_DEFAULTS, **planner_overrides(scenario), **overrides}
    # a clamped cubic's jerk: its acceleration control points within +-a_max, one knot apart
    knot_s = cfg["n_samples"] * cfg["h"] / (cfg["n_ctrl"] - cfg["degree"])
    budget = ErrorBudget.from_plant_table(scenario.plant, 2.0 * max(cfg["a_max"]) / knot_s)
    return derive_margin(budget, float(cfg["margin"]), cfg["h"])


def planner_config_for(scenario: Scenario, **overrides: Any) -> PlannerConfig:
    """The planner settings a scenario asks for: its bounds, r_min and [planner] table
    (checked: :func:`planner_overrides`), then ``overrides``; the margin and the plan-start
    tolerance from its vehicles' errors (:func:`margin_choice_for`) unless set there.

    :raises ScenarioError: the [planner] table is bad; the airframe's authority cannot
    hold the plans in the scenario's wind; or two goals are closer than the planning radius
    r_min + margin along the planner's faces (:func:`held_separation`), or the drones at
    that radius crowd the box: the margin the errors need does not fit the scenario (the
    message names the agents, their goals and the figures)."""
    base = PlannerConfig(r_min=scenario.r_min, bounds_min=scenario.bounds_min,
                         bounds_max=scenario.bounds_max)
    settings = {**planner_overrides(scenario), **overrides}
    choice = margin_choice_for(scenario, **overrides)
    derived = {"margin": choice.margin_m, "pin_tolerance_m": choice.pin_tolerance_m}
    cfg = replace(base, **{**derived, **settings, "margin": choice.margin_m})
    _check_authority(scenario, cfg)
    _check_fits(scenario, cfg, choice)
    return cfg


def _check_authority(scenario: Scenario, cfg: PlannerConfig) -> None:
    """Refuse a scenario whose airframe cannot fly its plans in its wind
    (:func:`agent.error_budget.authority_needed`)."""
    needed, authority, why = authority_needed(scenario.plant, max(cfg.a_max))
    if needed > authority:
        raise ScenarioError(
            f"{scenario.source}: the airframe's acceleration authority plant.accel_max_mps2 = "
            f"{authority:g} m/s^2 cannot hold its plans in this wind: it needs {why}")


def _xyz(p: Any) -> str:
    return "(" + ", ".join(f"{float(x):g}" for x in np.round(np.asarray(p, dtype=float), 3)) + ")"


def held_separation(points: np.ndarray, theta: Any, tilt_deg: float) -> np.ndarray:
    """Per pair of ``points`` (n, 3) [m], the separation the planner's buffered Voronoi
    faces see between two drones at rest there: the offset (scaled by ``theta``) along
    its normal turned by ``tilt_deg`` about +z, (|d_xy|^2 cos(tilt) + d_z^2) / |d|. The
    planner can hold both only when it is at least the planning radius; the diagonal is
    inf."""
    d = (points[:, None, :] - points[None, :, :]) / np.asarray(theta, dtype=float)
    norm = np.linalg.norm(d, axis=2)
    np.fill_diagonal(norm, np.inf)
    along = ((d[..., :2] ** 2).sum(axis=-1) * math.cos(math.radians(tilt_deg))
             + d[..., 2] ** 2)
    sep = along / norm
    np.fill_diagonal(sep, np.inf)
    return np.asarray(sep)


def _check_fits(scenario: Scenario, cfg: PlannerConfig, choice: MarginChoice) -> None:
    """Refuse a scenario two of whose goals the planner could not hold at once: their
    separation along its tilted faces (:func:`held_separation`) below ``cfg.r_plan``
    (starts need only r_min, which the scenario's own check asks: the planner moves drones
    that start closer apart); or whose drones, as balls of diameter r_plan, fill more than
    :data:`MAX_FILL` of the box."""
    pts = np.asarray(scenario.goals(), dtype=float)
    if len(pts) >= 2:
        sep = held_separation(pts, cfg.theta, cfg.tilt_deg)
        i, j = divmod(int(np.argmin(sep)), len(pts))
        if sep[i, j] < cfg.r_plan:
            a, b = scenario.agents[min(i, j)], scenario.agents[max(i, j)]
            gap = float(np.linalg.norm((pts[i] - pts[j]) / np.asarray(cfg.theta)))
            raise ScenarioError(
                f"{scenario.source}: the goals of {a.id} {_xyz(a.goal)} and {b.id} "
                f"{_xyz(b.goal)} are {gap:.3f} m apart, {sep[i, j]:.3f} m along the planner's "
                f"faces (tilted {cfg.tilt_deg:g} deg about z): closer than the planning "
                f"radius r_min + margin = {cfg.r_min:g} + {cfg.margin:.3f} = "
                f"{cfg.r_plan:.3f} m, so the two cannot both hover at their goals "
                f"({choice.why})")
    volume = float(np.prod(np.subtract(cfg.bounds_max, cfg.bounds_min)))
    fill = scenario.n * math.pi / 6.0 * cfg.r_plan ** 3 / volume
    if fill > MAX_FILL:
        raise ScenarioError(
            f"{scenario.source}: {scenario.n} drones with the planning radius r_min + margin "
            f"= {cfg.r_min:g} + {cfg.margin:.3f} = {cfg.r_plan:.3f} m fill {fill:.1%} of the "
            f"{volume:.1f} m^3 box, more than the {MAX_FILL:.0%} the planner keeps apart "
            f"({choice.why})")
