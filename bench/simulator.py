"""The bench's sim part: the fast simulator's real-time factor (simulated seconds per wall
second) on paper-8 and on a 256-drone swarm, each against its target."""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.tables import Table

SCENARIO = "paper-8"
#: the fast simulator flies paper-8 at least this many times faster than real time
REALTIME_FACTOR_TARGET = 40.0
#: and the large swarm at least this fast (1: real time)
LARGE = "random:256:1"
LARGE_TARGET = 1.0


def _row(spec: str, target: float, repeats: int) -> dict[str, Any]:
    from protocol.scenario import resolve_scenario
    from sim.fast import simulate

    sc = resolve_scenario(spec)
    speeds = []
    res = None
    for _ in range(repeats):
        res = simulate(sc)
        speeds.append(res.sim_time_s / res.wall_time_s)
    assert res is not None
    return {"scenario": spec, "agents": sc.n, "sim_time_s": res.sim_time_s,
            "realtime_factor_median": float(np.median(speeds)),
            "realtime_factor_min": float(np.min(speeds)), "target": target,
            "success": res.success}


def bench_sim(repeats: int = 3, large_repeats: int = 1) -> dict[str, Any]:
    """paper-8 ``repeats`` times and the large swarm ``large_repeats`` times (none: 0): the
    paper-8 row's figures, and every row under ``rows``."""
    rows = [_row(SCENARIO, REALTIME_FACTOR_TARGET, repeats)]
    if large_repeats:
        rows.append(_row(LARGE, LARGE_TARGET, large_repeats))
    return {**rows[0], "rows": rows}


def sim_table(s: dict[str, Any]) -> Table:
    """One row per scenario of :func:`bench_sim` (``s`` itself if it has no ``rows``)."""
    rows = []
    for r in s.get("rows", [s]):
        target = float(r.get("target", REALTIME_FACTOR_TARGET))
        rows.append((r["scenario"], str(r.get("agents", "")), f"{r['sim_time_s']:.1f}",
                     f"{r['realtime_factor_median']:.1f}x", f"{r['realtime_factor_min']:.1f}x",
                     f">= {target:g}x",
                     "met" if r["realtime_factor_median"] >= target else "missed"))
    return Table(("scenario", "agents", "simulated [s]", "real-time factor (median)", "min",
                  "target", "verdict"), rows, align="l")
