"""A real swarm with personal plan batches: `swarm up --plan-batches near`, one process per
agent, judged by the sim's ground truth and the agents' own counts of what they received."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.swarm import ROOT
from protocol.scenario import _build

GROUPS, PER = 3, 8  # three paper-8 circles, 12 m apart: each drone's plans matter to its own


def _clusters(path: Path) -> int:
    import math

    starts, goals = [], []
    for g in range(GROUPS):
        cx = 12.0 * (g - 1)
        ring = [(cx + 1.5 * math.cos(2 * math.pi * k / PER),
                 1.5 * math.sin(2 * math.pi * k / PER), 1.0) for k in range(PER)]
        starts += ring
        goals += [ring[(k + PER // 2) % PER] for k in range(PER)]
    sc = _build("clusters-24", starts, goals, (-14.0, -2.5, 0.0), (14.0, 2.5, 2.0), 60.0)
    path.write_text(sc.to_toml())
    return len(starts)


@pytest.mark.slow
def test_a_swarm_with_personal_batches_flies_safely_on_the_plans_near_each_drone(
        tmp_path: Path) -> None:
    n = _clusters(tmp_path / "clusters.toml")
    report = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "up", str(tmp_path / "clusters.toml"),
         "--plan-batches", "near", "--json", str(report), "--quiet", "--swarm-id", "near24",
         "--logs", str(tmp_path / "logs")],
        capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert report.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(report.read_text())
    assert r["violations"] == 0 and r["min_distance_m"] >= 0.3
    assert r["arrived"] == n and r["success"], proc.stdout[-2000:]
    for a in r["per_agent"]:
        every = (n - 1) * a["periods"]  # what it would receive without the filter
        # its own circle's 7 plans a period, hardly any of the 16 drones 12 m away
        assert 0.2 * every < a["plans_received"] < 0.45 * every, a
        assert a["plans_used_per_period"] <= PER - 1 + 0.5, a
        # the far senders were set aside, never aged: no plan in use grew old
        assert a["max_neighbour_plan_age_s"] < 1.0, a
        # the personal batches (10 a second), the missions until every drone is accounted
        # for (24 drones': 4.8 a second), then its own only
        assert a["messages_per_s"] < 13.5, a
