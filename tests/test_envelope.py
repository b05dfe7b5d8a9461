"""bench.envelope: its cells, its Markdown and a refused cell (no long flights here)."""

from __future__ import annotations

import pytest

from bench.envelope import cell_text, run_cell, spot_table, tables


def _run(**kw: object) -> dict[str, object]:
    base = {"spec": "paper-8", "gust": 2.0, "noise": 0.05, "lag": 0.1, "seed": 0, "n": 8,
            "margin": 0.509, "refused": "", "arrived": 8, "violations": 0, "min_d": 0.61}
    return {**base, **kw}


def test_cells_say_violations_arrivals_and_misses() -> None:
    assert cell_text([_run(), _run(seed=1, min_d=0.55)]) == "0 / 8/8 / 0.550 m"
    assert cell_text([_run(), _run(seed=1, violations=7, arrived=6)]) == \
        "7 / 6/8 / 0.610 m **miss**"
    assert cell_text([_run(refused="goals")]) == "refused: goals"


def test_markdown_has_a_table_per_scenario() -> None:
    runs = [_run(gust=g, lag=lag) for g in (0.0, 2.0) for lag in (0.0, 0.2)]
    runs += [_run(spec="random:16:1", n=16, arrived=15, gust=g) for g in (0.0, 2.0)]
    text = "\n\n".join(tables(runs))
    assert "**paper-8**" in text and "**random:16:1**" in text
    assert "| 0.2 | 5 | 0.51/0.51 | 0 / 8/8 / 0.610 m | 0 / 8/8 / 0.610 m |" in text
    assert text.count("**miss**") == 2  # random:16:1: 15 of 16 in both cells


def test_a_margin_that_does_not_fit_is_refused() -> None:
    r = run_cell(("antipodal:16", 2.0, 0.05, 0.0, 0))
    assert r["refused"] == "goals" and "0.585 m apart" in r["why"]
    assert r["margin"] > 0.585 - 0.3  # any margin over 0.285 m cannot hold its goals


def test_the_default_airframe_is_refused_in_4_m_s_gusts_and_the_envelope_s_flies() -> None:
    """The [plant] defaults (PD, 6 m/s^2) lack the authority for 4 m/s gusts; the
    envelope's airframe (an integrator, 10 m/s^2) flies the target's corner on paper-8
    with 0 violations and everyone arriving."""
    from agent.config import planner_config_for
    from protocol.scenario import ScenarioError, resolve_scenario

    with pytest.raises(ScenarioError, match="authority"):
        planner_config_for(resolve_scenario("paper-8").with_plant(gust_sigma_mps=4.0))
    r = run_cell(("paper-8", 4.0, 0.05, 0.2, 0))
    assert not r["refused"] and r["violations"] == 0 and r["arrived"] == 8
    assert r["min_d"] > 0.3 and 0.45 < r["margin"] < 0.6


def test_spot_checks_table_shows_figures_and_errors() -> None:
    ok = {"spec": "paper-8", "gust": 4.0, "noise": 0.05, "lag": 0.2, "error": "", "n": 8,
          "arrived": 8, "violations": 0, "min_d": 0.52, "margin": 0.51, "failsafe": 0,
          "track_p99": 0.31}
    text = spot_table([ok, {**ok, "error": "exit 2: refused"}])
    assert "| paper-8 | 4 | 5 | 0.2 | 0.51 | 0 | 8/8 | 0.520 | 0.310 | 0 |" in text
    assert "| paper-8 | 4 | 5 | 0.2 | exit 2: refused |" in text
