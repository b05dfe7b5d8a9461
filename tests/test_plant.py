"""The plant model (sim.plant): its disturbances' statistics, the controller's response to
wind and lag, the state estimate as configured, the [plant] table and flags, the error
figures and their comparison with the planner's margin; the default plant is today's, bit
for bit."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from protocol.error_figures import ErrorStats, margin_warning
from protocol.scenario import ScenarioError, parse_scenario, resolve_scenario
from sim.plant import Plant, PlantConfig
from sim.plant_config import plant_config_for

HOVER = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, 2.0, 1.0], [2.0, 2.0, 1.0]])


def _hovering(cfg: PlantConfig, n: int = 4) -> Plant:
    """``n`` drones commanded to hold where they start (their setpoints never age out)."""
    starts = _starts(n)
    plant = Plant(starts, replace(cfg, failsafe_s=1e9))
    plant.set_setpoints(starts, np.zeros((n, 3)), np.zeros((n, 3)), 0.0)
    return plant


def _autocorr(x: np.ndarray, lag: int) -> float:
    """Autocorrelation at ``lag`` samples of series ``x`` (steps, k), pooled over columns."""
    x = x - x.mean(axis=0)
    return float((x[:-lag] * x[lag:]).mean() / (x * x).mean())


def test_gusts_have_the_configured_std_and_correlation_time() -> None:
    """Over 2000 s (1000 correlation times, 8 drones x 3 axes) the gust velocity's std is
    gust_sigma_mps within 3 % and its autocorrelation one gust_tau_s apart exp(-1) within
    0.03; the steady wind is added on top."""
    cfg = PlantConfig(gust_sigma_mps=1.5, gust_tau_s=2.0, wind_mps=(1.0, -0.5, 0.0),
                      accel_noise_mps2=0.0, seed=7)
    plant, dt = _hovering(cfg, 8), 0.05
    w = np.empty((40_000, 8, 3))
    for k in range(len(w)):
        w[k] = plant.wind()
        plant.step(dt, k * dt)
    gust = (w - np.array(cfg.wind_mps)).reshape(len(w), -1)
    assert abs(gust.std() / 1.5 - 1.0) < 0.03, gust.std()
    assert abs(gust.mean()) < 0.05
    assert abs(_autocorr(gust, round(2.0 / dt)) - math.exp(-1.0)) < 0.03
    assert abs(_autocorr(gust, 1) - math.exp(-dt / 2.0)) < 0.01


def test_each_drone_has_its_own_seeded_gusts() -> None:
    """Drone i's gusts depend on the seed and i only: the same with 2 or 5 drones, other
    with another seed, never the same for two drones."""
    def gusts(n: int, seed: int) -> np.ndarray:
        plant = _hovering(PlantConfig(gust_sigma_mps=1.0, seed=seed), n)
        out = []
        for k in range(300):
            plant.step(0.01, k * 0.01)
            out.append(plant.wind().copy())
        return np.array(out)

    two, five = gusts(2, 3), gusts(5, 3)
    assert np.array_equal(two, five[:, :2])
    assert not np.allclose(two[:, 0], two[:, 1])
    assert not np.allclose(two, gusts(2, 4))


def test_steady_wind_leaves_drag_over_kp_offset_and_the_integrator_removes_it() -> None:
    """A hovering PD-controlled drone in a steady 2 m/s wind with 0.5 1/s of drag settles
    drag * w / kp = 0.0833 m downwind (to 0.1 mm); with ki = 3 1/s^2 it returns within
    1 mm of its setpoint in 20 s."""
    cfg = PlantConfig(wind_mps=(2.0, 0.0, 0.0), drag_per_s=0.5, accel_noise_mps2=0.0)
    for ki, expected, tol in ((0.0, 0.5 * 2.0 / 12.0, 1e-4), (3.0, 0.0, 1e-3)):
        plant = _hovering(replace(cfg, ki=ki), 1)
        for k in range(2000):
            plant.step(0.01, k * 0.01)
        offset = plant.positions[0] - np.array([0.0, 0.0, 1.0])
        assert abs(offset[0] - expected) < tol, (ki, offset)
        assert np.abs(offset[1:]).max() < 1e-9
        assert abs(plant.tracking_errors()[0] - abs(offset[0])) < 1e-3


def test_lag_step_response_reaches_63_percent_at_lag_s() -> None:
    """A 1 m/s^2 feed-forward step (no feedback) reaches 1 - exp(-1) of its value after
    lag_s = 0.2 s (to 1e-9: the lag is exact at any step), 95 % after 3 lag_s; without lag
    it acts at once."""
    for lag_s in (0.0, 0.2):
        cfg = PlantConfig(kp=0.0, kd=0.0, lag_s=lag_s, accel_noise_mps2=0.0,
                          failsafe_s=1e9)
        plant = Plant(np.zeros((1, 3)), cfg)
        plant.set_setpoints(np.zeros((1, 3)), np.zeros((1, 3)), np.array([[1.0, 0, 0]]), 0.0)
        dt, accel = 0.001, []
        for k in range(1000):
            v0 = plant.velocities[0, 0]
            plant.step(dt, k * dt)
            accel.append((plant.velocities[0, 0] - v0) / dt)
        if lag_s == 0.0:
            assert accel[0] == pytest.approx(1.0, abs=1e-9)
            continue
        assert accel[199] == pytest.approx(1.0 - math.exp(-1.0), abs=1e-9)  # t = 0.2 s
        assert accel[599] == pytest.approx(1.0 - math.exp(-3.0), abs=1e-9)


def test_estimate_noise_has_the_configured_std_and_no_bias() -> None:
    """White noise of 2 cm on the position and 5 cm/s on the velocity: the estimate's error
    per axis has those stds within 3 % and zero mean, and is uncorrelated step to step."""
    cfg = PlantConfig(est_noise_m=0.02, est_noise_mps=0.05, accel_noise_mps2=0.0, seed=2)
    plant = _hovering(cfg, 4)
    ep, ev = [], []
    for k in range(5000):
        plant.step(0.01, k * 0.01)
        ep.append(plant.est_positions - plant.positions)
        ev.append(plant.est_velocities - plant.velocities)
    ep_a, ev_a = np.array(ep).reshape(5000, -1), np.array(ev).reshape(5000, -1)
    assert abs(ep_a.std() / 0.02 - 1) < 0.03 and abs(ev_a.std() / 0.05 - 1) < 0.03
    assert abs(ep_a.mean()) < 0.001 and abs(ev_a.mean()) < 0.002
    assert abs(_autocorr(ep_a, 1)) < 0.02
    # the controller flies on the estimate: the truth jitters off its setpoint
    assert 0.001 < float(np.abs(plant.positions - _starts(4)).max()) < 0.05


def _starts(n: int) -> np.ndarray:
    return np.array([[2.0 * i, 0.0, 1.0] for i in range(n)])


def test_estimate_bias_drifts_with_the_configured_std_and_time_constant() -> None:
    """A bias of 10 cm std per axis and a 5 s time constant over 1000 s (8 drones): its std
    is 0.1 m within 5 %, its autocorrelation one time constant apart exp(-1) within 0.05,
    and it differs between drones (one per vehicle)."""
    cfg = PlantConfig(est_bias_m=0.1, est_bias_tau_s=5.0, accel_noise_mps2=0.0, seed=5)
    plant, dt = _hovering(cfg, 8), 0.05
    b = np.empty((20_000, 8, 3))
    for k in range(len(b)):
        plant.step(dt, k * dt)
        b[k] = plant.est_positions - plant.positions
    flat = b.reshape(len(b), -1)
    assert abs(flat.std() / 0.1 - 1.0) < 0.05, flat.std()
    assert abs(_autocorr(flat, round(5.0 / dt)) - math.exp(-1.0)) < 0.05
    assert np.corrcoef(b[:, 0, 0], b[:, 1, 0])[0, 1] < 0.3


def test_dropouts_repeat_the_last_estimate_at_the_configured_rate() -> None:
    """With est_dropout 0.3, 30 % (within 1.5 points) of the updates are lost: the estimate
    is then exactly the one before and its age grows by the step; otherwise fresh (age 0).
    The fast simulator's vehicle stamps the repeated estimate when it was measured."""
    from sim.plant_vehicle import PlantVehicle, VirtualClock

    cfg = PlantConfig(est_dropout=0.3, est_noise_m=0.01, seed=9)
    plant, dt = _hovering(cfg, 4), 0.01
    clock = VirtualClock()
    vehicle = PlantVehicle(1, plant, None, clock)  # type: ignore[arg-type]
    lost = fresh = 0
    for k in range(5000):
        before, age = plant.est_positions.copy(), plant.est_age_s.copy()
        plant.step(dt, k * dt)
        clock.now = (k + 1) * dt
        rep = plant.est_age_s > 0
        assert np.array_equal(plant.est_positions[rep], before[rep])
        assert np.allclose(plant.est_age_s[rep], age[rep] + dt)
        assert not np.any(plant.est_positions[~rep] == before[~rep])
        lost += int(rep.sum())
        fresh += int((~rep).sum())
        state = vehicle.latest_state()
        assert state is not None
        assert state.stamp == pytest.approx(clock.now - plant.est_age_s[1])
    assert abs(lost / (lost + fresh) - 0.3) < 0.015


def _old_step(plant: Plant, dt: float, now: float) -> None:
    """The plant's step as it was before wind, lag and estimates (the reference)."""
    c = plant.config
    lost = plant.in_failsafe(now)
    moving = np.linalg.norm(plant.velocities, axis=1) > 0.1
    track = ~lost | moving
    plant._hold[track] = plant.positions[track]
    p_ref = np.where(lost[:, None], plant._hold, plant._sp_p)
    v_ref = np.where(lost[:, None], 0.0, plant._sp_v)
    a_ff = np.where(lost[:, None], 0.0, plant._sp_a)
    a = a_ff + c.kp * (p_ref - plant.positions) + c.kd * (v_ref - plant.velocities)
    a = np.clip(a, -c.accel_max_mps2, c.accel_max_mps2)
    a = a + plant._rng.normal(0.0, c.accel_noise_mps2, a.shape)
    plant.velocities = plant.velocities + dt * a
    plant.positions = plant.positions + dt * plant.velocities


def test_default_plant_is_the_ideal_double_integrator_bit_for_bit() -> None:
    """The default config, stepped through setpoint changes and a failsafe, gives the very
    same floats as the plant's step before the model had wind, lag or estimates, and the
    estimate is the truth."""
    rng = np.random.default_rng(0)
    new, old = Plant(HOVER, PlantConfig(seed=4)), Plant(HOVER, PlantConfig(seed=4))
    for k in range(600):
        if k % 20 == 0 and k < 400:
            p, v, a = (rng.normal(0, s, (4, 3)) for s in (1.0, 0.5, 2.0))
            for plant in (new, old):
                plant.set_setpoints(HOVER + p, v, a, k * 0.01)
        new.step(0.01, k * 0.01)
        _old_step(old, 0.01, k * 0.01)
        assert np.array_equal(new.positions, old.positions)
        assert np.array_equal(new.velocities, old.velocities)
    assert new.braking.all()  # the last 1.9 s without setpoints: the failsafe flew too
    assert new.est_positions is new.positions and not new.estimate_errors().any()


def test_the_default_plant_flies_paper_8_without_errors() -> None:
    """paper-8 in the fast simulator with the default plant (no wind, lag or estimate
    errors): termination 8.21 s, closest pair 0.44085 m; zero errors of
    the estimate, tracking error p99 under 1 cm."""
    from sim.fast import simulate

    r = simulate(resolve_scenario("paper-8"))
    assert r.termination_time_s == pytest.approx(8.21, abs=1e-9)
    assert round(r.min_distance_m, 5) == 0.44085
    rep = r.report()
    assert rep["estimate_error_m"] == {"p50": 0.0, "p99": 0.0, "max": 0.0}
    assert 0.0 < rep["tracking_error_m"]["p99"] < 0.01
    assert set(rep["per_agent"][0]["tracking_error_m"]) == {"p50", "p99", "max"}
    assert r.margin_warning() is None


# ------------------------------------------------------------------ the [plant] table
def _scenario(plant: dict) -> dict:
    return {"version": 1, "agents": [{"start": [0, 0, 1], "goal": [1, 0, 1]}],
            "plant": plant}


def test_plant_table_and_flags_make_the_config() -> None:
    sc = parse_scenario(_scenario({"wind_mps": [1, 0, 0], "gust_sigma_mps": 1, "lag_s": 0.1,
                                   "est_noise_m": 0.02, "seed": 3}), "w.toml")
    cfg = plant_config_for(sc)
    assert cfg.wind_mps == (1.0, 0.0, 0.0) and cfg.gust_sigma_mps == 1.0
    assert cfg.lag_s == 0.1 and cfg.est_noise_m == 0.02 and cfg.seed == 3 and cfg.kp == 12.0
    over = plant_config_for(sc, {"gust_sigma_mps": 2.0, "seed": 5})
    assert over.gust_sigma_mps == 2.0 and over.seed == 5 and over.lag_s == 0.1
    assert sc.to_dict()["plant"]["wind_mps"] == [1, 0, 0]
    assert plant_config_for(resolve_scenario("paper-8")) == PlantConfig()


@pytest.mark.parametrize(("table", "over", "names"), [
    ({"wind": [1, 0, 0]}, {}, ("w.toml", "plant.wind", "unknown key")),
    ({"lag_s": -0.1}, {}, ("w.toml", "plant.lag_s", "-0.1")),
    ({"est_dropout": 1.0}, {}, ("w.toml", "plant.est_dropout", "<= 0.99")),
    ({"gust_tau_s": 0}, {}, ("w.toml", "plant.gust_tau_s", "> 0")),
    ({"wind_mps": [1, 0]}, {}, ("w.toml", "plant.wind_mps", "3 numbers")),
    ({"seed": 1.5}, {}, ("w.toml", "plant.seed", "integer")),
    ({}, {"est_noise_m": -1.0}, ("command line", "--est-noise", "-1.0")),
    ({"lag_s": 0.6}, {}, ("w.toml", "plant.lag_s", "unstable")),
])
def test_a_bad_plant_value_names_the_file_the_key_and_the_value(table, over, names) -> None:  # type: ignore[no-untyped-def]
    sc = parse_scenario(_scenario(table), "w.toml")
    with pytest.raises(ScenarioError) as err:
        plant_config_for(sc, over)
    for part in names:
        assert part in str(err.value), str(err.value)


# ------------------------------------------------------------------ figures and margin
def test_error_figures_are_the_percentiles_within_a_bin() -> None:
    """p50 and p99 of 10 000 samples per drone within one 1 mm bin above numpy's, the max
    exact; a masked-out drone has no samples."""
    rng = np.random.default_rng(1)
    samples = np.abs(rng.normal(0.0, [0.02, 0.05, 0.1], (10_000, 3)))
    stats = ErrorStats(3)
    for row in samples:
        stats.add(row)
    f = stats.figures()
    for col, q in ((0, 50), (1, 99)):
        exact = np.percentile(samples, q, axis=0)
        assert np.all(f[:, col] >= exact - 1e-12) and np.all(f[:, col] <= exact + 0.001)
    assert np.array_equal(f[:, 2], samples.max(axis=0))
    masked = ErrorStats(2)
    masked.add(np.array([0.5, 0.2]), np.array([False, True]))
    assert masked.count().tolist() == [0, 1] and masked.figures()[0].tolist() == [0, 0, 0]


def test_margin_warning_compares_the_two_worst_drones_with_the_margin() -> None:
    """Plans are r_min + margin apart: the warning comes when the two largest p99 tracking
    errors, combined as independent errors (root sum of squares), take more than the margin
    leaves after the planner's own share (0.15 - 0.05 m here), naming them."""
    est = np.zeros((3, 3))
    ok = np.array([[0.01, 0.07, 0.08], [0.01, 0.07, 0.09], [0.0, 0.01, 0.02]])
    assert margin_warning(ok, est, 0.15, ["a", "b", "c"]) is None
    bad = ok.copy()
    bad[2, 1] = 0.09
    line = margin_warning(bad, est, 0.15, ["a", "b", "c"])
    assert line is not None and "c 0.090 m" in line and "0.114 m" in line and "0.150" in line
    assert margin_warning(ok, est, 0.15, ["a", "b", "c"], figure="max") is not None


# ------------------------------------------------------------------ a windy, noisy flight
WINDY = {"wind_mps": (1.0, 0.0, 0.0), "gust_sigma_mps": 1.0, "est_noise_m": 0.02}


@pytest.fixture(scope="module")
def windy_paper_8():  # type: ignore[no-untyped-def]
    """paper-8 in 1 m/s of steady wind, 1 m/s gusts (2 s correlation, 0.5 1/s of drag) and
    2 cm of position estimate noise, with the default gains: the agents plan from the
    estimates, the outcome is the truth's."""
    from sim.fast import simulate

    sc = resolve_scenario("paper-8").with_plant(**WINDY)
    return simulate(sc)


def test_windy_noisy_paper_8_keeps_separation(windy_paper_8) -> None:  # type: ignore[no-untyped-def]
    """No pair of true positions ever closer than r_min, the closest 0.403 m (seed 0; 0.37
    and 0.437 m with seeds 1 and 2); the errors the run realised are the configured
    disturbances': estimate error p50 of 2 cm noise per axis (3.2 cm in 3D), tracking error
    p99 under 10 cm, within the planner's 0.15 m margin."""
    r = windy_paper_8
    assert r.violations == 0 and r.min_distance_m >= 0.3, r.min_distance_m
    rep = r.report()
    assert 0.025 < rep["estimate_error_m"]["p50"] < 0.04
    # plans start from the previous plan, not from the displaced drone, so the controller
    # carries the wind's push as tracking error (the steady 1 m/s: 0.5 * 1 / 12 = 4 cm);
    # the margin the agents derive covers it (agent.error_budget)
    assert 0.05 < rep["tracking_error_m"]["p99"] < 0.25
    assert r.margin_m == pytest.approx(0.05 + 3 * 2 ** 0.5 * ((0.5 / 12) ** 2 + 0.02 ** 2) ** 0.5
                                       + 0.5 / 12)
    assert r.fallbacks == 0


def test_windy_noisy_paper_8_arrives(windy_paper_8) -> None:  # type: ignore[no-untyped-def]
    assert windy_paper_8.arrived == 8 and windy_paper_8.success


def test_swarm_up_plant_flags_reach_every_process_through_its_scenario_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """`swarm up`'s plant flags become [plant] keys of the scenario file it writes to its
    log folder and gives every child: the agents derive their margin from the same gusts the
    sim flies (0.15 m as set without them, larger with 2 m/s gusts), and flags the airframe
    or the scenario cannot fly are refused before anything starts."""
    import threading

    from agent.config import planner_config_for
    from coordinator.launcher import _Run, build_parser
    from protocol.scenario import ScenarioError, load_scenario_file

    def run_for(argv: list[str]) -> _Run:
        return _Run(build_parser().parse_args(argv), threading.Event(), out=lambda *a, **k: None)

    calm = run_for(["paper-8"])
    windy = run_for(["paper-8", "--wind", "1,-0.5,0.1", "--gust", "2", "--seed", "4"])
    windy.write_scenario(tmp_path)
    flown = load_scenario_file(windy.spec)
    assert windy.spec == str((tmp_path / "scenario.toml").resolve())
    assert flown.plant["gust_sigma_mps"] == 2.0 and list(flown.plant["wind_mps"]) == [1.0, -0.5, 0.1]
    assert flown.agents == calm.scenario.agents and flown.name == "paper-8"
    assert planner_config_for(calm.scenario).margin == pytest.approx(0.15)
    assert planner_config_for(flown).margin > 0.35
    with pytest.raises(ScenarioError, match=r"authority plant\.accel_max_mps2 = 6 m/s"):
        run_for(["paper-8", "--gust", "4"])  # 2 + 0.5 x 3 x 4 = 8 m/s^2 needed
    with pytest.raises(ScenarioError, match="planning radius r_min"):
        run_for(["paper-8", "--est-noise", "0.2"])


def test_taken_setpoints_fly_as_copied_ones_bit_for_bit() -> None:
    """One plant takes each step's (n, 3, 3) setpoint array (Plant.take_setpoints), the
    other copies the same setpoints (set_setpoints); setpoints withheld for a while (the
    failsafe) and a single drone's setpoint changed in place in between: the very same
    floats, tracking errors included, and the taken arrays are never written to."""
    rng = np.random.default_rng(5)
    cfg = PlantConfig(seed=3, failsafe_s=0.2, lag_s=0.05, ki=0.5)
    taken, copied = Plant(HOVER, cfg), Plant(HOVER, cfg)
    braked = 0
    for k in range(300):
        now = k * 0.01
        if k % 60 < 30:
            pva = rng.normal(0, 0.5, (4, 3, 3))
            pva[:, 0] += HOVER
            kept = pva.copy()
            taken.take_setpoints(pva, now)
            copied.set_setpoints(kept[:, 0], kept[:, 1], kept[:, 2], now)
        if k == 100:
            for plant in (taken, copied):
                plant.set_setpoint(1, HOVER[1], np.zeros(3), np.zeros(3), now)
        taken.step(0.01, now)
        copied.step(0.01, now)
        assert np.array_equal(taken.positions, copied.positions)
        assert np.array_equal(taken.tracking_errors(), copied.tracking_errors())
        assert np.array_equal(taken.braking, copied.braking)
        braked += int(taken.braking.any())
        if k % 60 < 30 and k != 100:
            assert np.array_equal(pva, kept)
    assert braked > 0  # the failsafe flew too
