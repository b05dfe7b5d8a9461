"""The distributed swarm over real Zenoh on loopback: paper-4 and paper-8 fly with every
agent arriving and zero ground-truth violations, and `swarm up` on paper-8 matches the fast
simulator's outcome. Every process is a real OS process, every endpoint an explicit
tcp/127.0.0.1 port, every wait bounded, every child killed in a finally block."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import uuid
from pathlib import Path

from swarm_helpers import leftover_pids

from coordinator.swarm import ROOT, Swarm
from protocol.scenario import resolve_scenario
from sim.fast import simulate

R_MIN = 0.3


def fly(tmp_path: Path, spec: str, swarm_id: str) -> dict:
    scenario = resolve_scenario(spec)
    ids = [a.id for a in scenario.agents]
    report_path = tmp_path / "report.json"
    with Swarm(swarm_id, log_dir=tmp_path / "logs") as swarm:
        swarm.start_router()
        swarm.start_sim(spec)
        swarm.wait_alive("sim", ["sim"], 60.0)
        coord = swarm.start_coordinator(spec, report_path, ["--quiet", "--wait-timeout", "90"])
        swarm.wait_alive("coordinator", ["coordinator"], 60.0)
        for aid in ids:
            swarm.start_agent(aid, spec)
        swarm.wait_alive("agent", ids, 90.0)
        coord.wait_for_line("run started", 30.0)
        rc = coord.wait(timeout=scenario.duration + 30.0)
    report = json.loads(report_path.read_text())
    assert rc == (0 if report["success"] else 1)
    return report


def check_clean_run(report: dict, n: int) -> None:
    assert report["success"], report["message"]
    assert report["arrived"] == n == report["agents"]
    assert report["violations"] == 0
    assert report["min_distance_m"] >= R_MIN
    assert report["lost"] == [] and report["blocked"] == []
    assert report["invalid_dropped"] == 0
    assert report["missed_periods_pct"] < 5.0
    assert report["failsafe_brakes"] == 0  # every drone's commands kept coming
    for a in report["per_agent"]:
        assert a["arrived"] and a["periods"] >= 20
        assert a["qp_ms_mean"] is not None and a["max_neighbour_plan_age_s"] < 1.0
    # trajectory samples from the ground truth at ~10 Hz
    traj = report["trajectory_10hz"]
    assert len(traj) >= 8 * report["termination_time_s"] * 0.8
    assert all(len(frame) == n for frame in traj)


def test_paper4_over_zenoh(tmp_path: Path) -> None:
    report = fly(tmp_path, "paper-4", f"t{uuid.uuid4().hex[:8]}")
    check_clean_run(report, 4)
    assert 4.0 < report["termination_time_s"] < 12.0




def test_swarm_up_paper8_matches_the_fast_simulator(tmp_path: Path) -> None:
    swarm_id = f"t{uuid.uuid4().hex[:8]}"
    report_path = tmp_path / "p8.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "up", "--json", str(report_path),
         "--swarm-id", swarm_id, "--logs", str(tmp_path / "logs")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 0, out[-3000:]
    assert re.search(r"agents arrived +8/8", out) and "SUCCESS" in out  # summary table
    assert "alive 8/8" in out  # progress lines
    assert leftover_pids(swarm_id) == []  # every child stopped
    report = json.loads(report_path.read_text())
    check_clean_run(report, 8)
    rss = report["launcher"]["agent_rss_mb"]
    assert len(rss) == 8 and all(20 < m < 400 for m in rss.values())
    # what the flight cost, from /proc between the run's start and the coordinator's end
    cpu = report["launcher"]["cpu_in_flight"]
    assert cpu["window_s"] > 0.5 * report["termination_time_s"]
    assert 0.1 < cpu["agent_ms_per_period"] < 200.0  # some CPU, less than a period's 200 ms
    assert cpu["agents_cores"] <= cpu["total_cores"] <= 2.0 * (os.cpu_count() or 1)
    assert "agent CPU per period [ms]" in out
    fast = simulate(resolve_scenario("paper-8"))
    assert fast.success and report["success"]
    # real processes add plan latency and, on a loaded machine, late periods: slower by up
    # to about 3 s on 2 cores, never faster by more than the fast sim's own noise
    t_up, t_fast = report["termination_time_s"], fast.termination_time_s
    assert t_fast - 1.5 < t_up < t_fast + 3.5, (t_up, t_fast)
