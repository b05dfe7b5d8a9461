"""Planner settings for a scenario, shared by the agent process and the fast simulator."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from agent.planner import PlannerConfig
from protocol.scenario import Scenario


def planner_config_for(scenario: Scenario, **overrides: Any) -> PlannerConfig:
    """The planner settings a scenario asks for: its bounds, r_min and [planner] table."""
    base = PlannerConfig(r_min=scenario.r_min, bounds_min=scenario.bounds_min,
                         bounds_max=scenario.bounds_max)
    return replace(base, **{**scenario.planner, **overrides})
