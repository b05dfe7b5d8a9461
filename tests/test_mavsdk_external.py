"""The ground flies autopilots it does not simulate: ``swarm emulate paper-4`` (each EKF
origin 30 m from its drone) runs as its own process, and ``swarm up paper-4 --vehicle mavsdk
--external`` starts router, coordinator and four MAVSDK agents against it, no sim. The
report's figures come from the vehicles' telemetry (``truth_source: "vehicles"``) and agree
with the emulator's own truth log within the telemetry's sampling error. Real processes,
loopback UDP and TCP on free ports, every wait bounded, both stopped in finally blocks.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
from emulate_helpers import free_udp_ports, start_emulate, stop
from swarm_helpers import finish, swarm_command

from protocol.scenario import resolve_scenario

SCENARIO = resolve_scenario("paper-4")
SAMPLING_M = 0.1  # 50 Hz states of drones closing at < 2 m/s, each up to 20 ms old


def test_external_vehicles_fly_paper4_and_report_from_telemetry(tmp_path: Path) -> None:
    base, gcs = free_udp_ports(4), free_udp_ports(1)
    truth_path = tmp_path / "truth.jsonl"
    report_path = tmp_path / "report.json"
    emulate = start_emulate(tmp_path, base, gcs, "--truth-log", str(truth_path))
    try:
        up = swarm_command(["up", "paper-4", "--vehicle", "mavsdk", "--external",
                            "--mavlink-base-port", str(base), "--json", str(report_path),
                            "--swarm-id", f"x{uuid.uuid4().hex[:8]}", "--logs",
                            str(tmp_path / "logs")])
        out = finish(up, 150)
        assert up.returncode == 0, out[-3000:]
    finally:
        emulate_out = stop(emulate)
    assert not (tmp_path / "logs" / "sim.log").exists()  # no sim was started
    report = json.loads(report_path.read_text())
    print({k: report.get(k) for k in ("truth_source", "success", "arrived", "min_distance_m",
                                      "violations")})
    assert report["truth_source"] == "vehicles"
    assert report["success"] and report["arrived"] == 4, report["message"]
    summary = json.loads(truth_path.read_text().splitlines()[-1])
    assert summary["summary"], emulate_out[-2000:]
    print("emulator truth:", summary)
    assert summary["violations"] == 0 == report["violations"]
    assert summary["min_distance_m"] >= SCENARIO.r_min
    assert abs(report["min_distance_m"] - summary["min_distance_m"]) <= SAMPLING_M
    # and the drones ended where the report says, at their goals (the emulator's truth)
    ticks = [json.loads(line) for line in truth_path.read_text().splitlines()[1:-1]]
    final = np.asarray(report["trajectory_10hz"][-1])
    t_end = min(ticks, key=lambda r: np.abs(np.asarray(r["positions_m"]) - final).max())
    assert np.abs(np.asarray(t_end["positions_m"]) - final).max() < SAMPLING_M
    d = np.linalg.norm(final - SCENARIO.goals(), axis=1)
    assert (d <= 0.15).all(), d
