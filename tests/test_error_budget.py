"""The margin derived from the vehicles' errors (agent.error_budget), its use by the config
builder (agent.config), the plan start (Planner.plan_start), and a windy, noisy paper-8."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

from agent.config import margin_choice_for, planner_config_for
from agent.error_budget import (
    PLANT_DEFAULTS,
    ErrorBudget,
    derive_margin,
)
from agent.planner import Planner, PlannerConfig
from protocol.scenario import ScenarioError, resolve_scenario
from sim.fast import simulate
from sim.plant import PlantConfig


def test_margin_formula_numbers() -> None:
    b = ErrorBudget(track_sigma_m=0.05, est_noise_m=0.02, est_bias_m=0.01, lag_m=0.03)
    c = derive_margin(b, base_m=0.15)
    # 0.05 + 3 sqrt(2) sqrt(0.05^2 + 0.02^2 + 0.01^2) + 0.03
    assert c.margin_m == pytest.approx(0.05 + 3 * math.sqrt(2) * math.sqrt(0.003) + 0.03)
    assert c.margin_m == pytest.approx(0.3124, abs=1e-4)
    # 3 sqrt(3) sqrt(0.05^2 + 0.02^2) + 0.03
    assert c.pin_tolerance_m == pytest.approx(0.3098, abs=1e-4)
    assert "0.312 m" in c.why and "99.87 %" in c.why


def test_margin_no_error_and_small_error_keep_the_base() -> None:
    none = derive_margin(ErrorBudget(), base_m=0.15)
    assert (none.margin_m, none.pin_tolerance_m) == (0.15, 0.0)
    small = derive_margin(ErrorBudget(track_sigma_m=0.005), base_m=0.15)
    assert small.margin_m == 0.15  # 0.05 + 3 sqrt(2) 0.005 = 0.071 < 0.15
    assert small.pin_tolerance_m == pytest.approx(0.05)  # PIN_MIN_M over 3 sqrt(3) 0.005
    assert derive_margin(ErrorBudget(track_sigma_m=0.01), base_m=0.05).margin_m == \
        pytest.approx(0.05 + 3 * math.sqrt(2) * 0.01)


def test_budget_from_plant_table() -> None:
    # the defaults the budget assumes are the simulated plant's
    plant = asdict(PlantConfig())
    assert {k: plant[k] for k in PLANT_DEFAULTS} == PLANT_DEFAULTS
    b = ErrorBudget.from_plant_table({"gust_sigma_mps": 2.0, "wind_mps": (3.0, 4.0, 0.0),
                                      "lag_s": 0.2, "est_noise_m": 0.05}, jerk_max=4.0)
    assert b.track_sigma_m == pytest.approx(0.5 * 2.0 / 12.0)  # drag sigma / kp
    assert b.track_offset_m == pytest.approx(0.5 * 5.0 / 12.0)  # drag |wind| / kp
    assert b.lag_m == pytest.approx(0.2 * 4.0 / 12.0)  # lag jerk / kp
    assert b.est_noise_m == 0.05
    pid = ErrorBudget.from_plant_table({"gust_sigma_mps": 2.0, "wind_mps": (3.0, 4.0, 0.0),
                                        "ki": 3.0}, jerk_max=4.0)
    assert pid.track_sigma_m == pytest.approx(1.0 / math.hypot(12.0, 6.0))  # at 1 / gust_tau
    assert pid.track_offset_m == 0.0  # the integral removes a steady wind's offset


def test_config_builder_derives_and_refuses() -> None:
    sc = resolve_scenario("paper-8")
    assert planner_config_for(sc).margin == 0.15  # no [plant]: as set
    assert planner_config_for(sc).pin_tolerance_m == 0.0
    windy = sc.with_plant(gust_sigma_mps=2.0, est_noise_m=0.05, est_bias_m=0.025)
    cfg = planner_config_for(windy)
    sigma = math.sqrt((1.0 / 12.0) ** 2 + 0.05 ** 2 + 0.025 ** 2)
    assert cfg.margin == pytest.approx(0.05 + 3 * math.sqrt(2) * sigma)
    assert cfg.margin == pytest.approx(0.4757, abs=1e-4)
    assert cfg.pin_tolerance_m > 0.3
    assert margin_choice_for(windy).margin_m == cfg.margin
    assert planner_config_for(windy, margin=0.6).margin == 0.6  # a larger margin set wins
    with pytest.raises(ScenarioError, match=r"0\.585 m apart.*0\.3 \+ 0\.476 = 0\.776 m"):
        planner_config_for(resolve_scenario("antipodal:16").with_plant(
            gust_sigma_mps=2.0, est_noise_m=0.05, est_bias_m=0.025))


def test_plan_start_keeps_the_plan_within_the_tolerance() -> None:
    planner = Planner(PlannerConfig(pin_tolerance_m=0.1))
    p0, v0 = np.zeros(3) + [0.0, 0.0, 1.0], np.array([0.5, 0.0, 0.0])
    res = planner.plan(p0, v0, np.array([1.5, 0.0, 1.0]), [], 0.0)
    p_ref, v_ref, _ = res.plan.sample(0.2)
    near = p_ref + [0.04, -0.03, 0.0]
    p, v = planner.plan_start(near, v_ref, 0.2)
    assert np.allclose(p, p_ref) and np.allclose(v, v_ref)  # the plan goes on
    far = p_ref + [0.12, 0.0, 0.0]
    p, _ = planner.plan_start(far, v_ref, 0.2)
    assert np.allclose(p, far)  # off its plan: start from the estimate
    p, _ = planner.plan_start(near, v_ref + [0.6, 0.0, 0.0], 0.2)  # 0.6 m/s * 0.2 s > 0.1
    assert np.allclose(p, near)
    off = Planner(PlannerConfig())
    off.plan(p0, v0, np.array([1.5, 0.0, 1.0]), [], 0.0)
    assert np.allclose(off.plan_start(near, v_ref, 0.2)[0], near)  # 0: always the estimate


def test_windy_noisy_paper8_flies_safely() -> None:
    sc = resolve_scenario("paper-8").with_plant(gust_sigma_mps=2.0, est_noise_m=0.05,
                                                est_bias_m=0.025, lag_s=0.1, seed=1)
    r = simulate(sc)
    assert r.violations == 0
    assert r.arrived == 8
    assert r.min_distance_m > 0.45
    assert r.margin_m == pytest.approx(0.509, abs=1e-3)
    assert float(r.tracking_error_m[:, 1].max()) > 0.1  # the wind did push them around
    assert "3 sigma" in r.report()["margin_why"]


def test_a_margin_that_crowds_the_box_is_refused() -> None:
    # paper-8 in 4 m/s gusts: 0.05 + 3 sqrt(2) (0.5 * 4 / 12) = 0.757 m, r_plan 1.057 m:
    # 8 balls of 1.057 m fill 8 pi/6 1.057^3 / 25.92 = 19 % of the box
    with pytest.raises(ScenarioError, match=r"fill 19\.1% of the 25\.9 m\^3 box, more than the 15%"):
        planner_config_for(resolve_scenario("paper-8").with_plant(gust_sigma_mps=4.0,
                                                                  accel_max_mps2=10.0))
    assert planner_config_for(resolve_scenario("paper-8").with_plant(
        gust_sigma_mps=3.0, accel_max_mps2=10.0)).margin == pytest.approx(
            0.05 + 3 * math.sqrt(2) * 0.125)


def test_an_airframe_without_the_authority_for_its_wind_is_refused() -> None:
    # plans of 2 m/s^2 plus 0.5 1/s x (1 m/s of wind + 3 x 2.5 m/s of gusts) = 6.25 m/s^2
    windy = resolve_scenario("paper-8").with_plant(gust_sigma_mps=2.5, wind_mps=(0.6, 0.8, 0))
    with pytest.raises(ScenarioError, match=r"accel_max_mps2 = 6 m/s\^2 cannot hold its plans "
                       r"in this wind: it needs plans' 2 \+ drag 0.5 1/s x \(wind 1 \+ 3 x "
                       r"gusts 2.5 m/s\) = 6.25 m/s\^2"):
        planner_config_for(windy)
    assert planner_config_for(windy.with_plant(accel_max_mps2=6.25)).r_plan > 0.3
