"""The bench's planner part on a few instances: every solver's row, the ratios and the
tables (the times themselves are the bench's to judge, not a test's)."""

import importlib.util

import pytest

from bench.planner import CONFLICT_COUNTS, bench_planner, planner_table, ratio_table


@pytest.mark.skipif(importlib.util.find_spec("casadi") is None,
                    reason="the bench extra (casadi) is not installed")
def test_the_planner_part_gives_daqp_clarabel_and_qpoases_on_the_same_qps() -> None:
    rows = bench_planner(instances=8, rounds=2)
    assert [r["neighbours_in_conflict"] for r in rows] == list(CONFLICT_COUNTS)
    for r in rows:
        assert r["solver"] == "daqp" and r["solved"] == r["instances"] == 8
        assert r["constrained_min"] == r["neighbours_in_conflict"]
        assert r["solver_fallbacks"] == 0 and r["daqp_fallbacks"] == 0
        assert r["daqp_clarabel_obj_rel_diff_max"] < 1e-6
        assert r["objective_rel_diff_median"] < 1e-6  # qpOASES found the same optimum
        for key in ("step", "planner_qp", "daqp", "daqp_warm", "clarabel", "casadi_qpoases"):
            assert 0 < r[f"{key}_ms_median"] <= r[f"{key}_ms_p99"]
        assert r["casadi_qpoases_with_conversion_ms_median"] > r["casadi_qpoases_ms_median"]
        assert r["qpoases_over_daqp"] == pytest.approx(
            r["casadi_qpoases_ms_median"] / r["daqp_ms_median"])
        assert r["qpoases_over_step"] == pytest.approx(
            r["casadi_qpoases_ms_median"] / r["step_ms_median"])
    times, ratios = planner_table(rows).text(), ratio_table(rows).text()
    assert "DAQP cold med [ms]" in times and "CasADi/qpOASES med [ms]" in times
    assert all("  daqp  " in line for line in times.splitlines()[-4:])
    assert "qpOASES / DAQP cold" in ratios and len(ratios.splitlines()) == 3 + 4
