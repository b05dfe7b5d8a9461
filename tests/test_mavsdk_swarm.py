"""Real drones' code path, end to end: agents with ``--vehicle mavsdk`` (MAVSDK 4 in each
agent process) fly the sim's PX4-like MAVLink endpoints (``swarm sim --mavlink``), judged by
the sim's ground truth. Every process is a real OS process; Zenoh on explicit
tcp/127.0.0.1 ports, MAVLink on UDP 127.0.0.1 ports picked free per test; every wait bounded,
every child stopped in a finally block (``Swarm``'s context manager).

Covered: 4 MAVSDK agents fly paper-4 (``swarm up --vehicle mavsdk``) with zero violations and
setpoints >= 20 Hz counted at the emulator; arming refused (exit code 3, PX4's reason in the
message, the drone stays on the ground, the others fly safely); the MAVLink link dropped in
flight (the drone hovers in its failsafe, its agent reports ``lost``, the others stay safe);
a mixed swarm (2 MAVSDK, 2 Zenoh-sim agents) flies paper-4 in one world frame; one frame
from GPS: with every vehicle's EKF origin 30 m from where it sits (``--ekf-origin-offset``)
the agents place their vehicles from GPS and fly paper-4 safely, while the same flight with
each origin set by hand where the vehicle sits (the GPS mapping off) fails.
"""

from __future__ import annotations

import json
import re
import socket
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from swarm_helpers import finish, free_port_range, swarm_command

from coordinator.swarm import Swarm, mavsdk_agent_args
from protocol.scenario import resolve_scenario
from sim.mavlink_emulator import ekf_origins

SPEC = "paper-4"
IDS = ["a0", "a1", "a2", "a3"]
R_MIN = 0.3
SCENARIO = resolve_scenario(SPEC)
RATE_LINE = re.compile(r"sim mavlink (\w+): (\d+) setpoints in offboard, ([\d.]+) Hz")
ORIGIN_LINE = re.compile(r"EKF origin [-\d., ]+ m: world ENU \(([-\d.]+), ([-\d.]+), ([-\d.]+)\) m")
OFFSET_M = 30.0  # each vehicle's EKF origin this far from where it sits


def new_id() -> str:
    return f"m{uuid.uuid4().hex[:8]}"


def free_udp_base(n: int = 4) -> int:
    """A port p in 26000..29999 with p..p+n-1 all free for UDP right now."""
    return free_port_range(n, socket.SOCK_DGRAM, host="0.0.0.0", lo=26000, span=4000)


def swarm_up(tmp_path: Path, *extra: str, timeout: float = 120.0) -> tuple[dict[str, Any], str]:
    """``swarm up paper-4 --vehicle mavsdk ...``; returns (report, sim log)."""
    report_path = tmp_path / "report.json"
    logs = tmp_path / "logs"
    base = free_udp_base()
    proc = swarm_command(["up", SPEC, "--vehicle", "mavsdk", "--mavlink-base-port", str(base),
                          "--json", str(report_path), "--swarm-id", new_id(), "--logs",
                          str(logs), *extra])
    out = finish(proc, timeout)
    assert proc.returncode == 0, out[-3000:]
    assert "SUCCESS" in out, out[-3000:]
    return json.loads(report_path.read_text()), (logs / "sim.log").read_text()


def check_safe(report: dict[str, Any]) -> None:
    print("report:", {k: report.get(k) for k in ("success", "arrived", "lost", "blocked",
                                                 "termination_time_s", "min_distance_m",
                                                 "violations")})
    assert report["violations"] == 0, report["message"]
    assert report["min_distance_m"] >= R_MIN, report["min_distance_m"]


def final_positions(report: dict[str, Any]) -> np.ndarray:
    return np.asarray(report["trajectory_10hz"][-1])


def ground_positions() -> np.ndarray:
    """Where the sim's MAVLink drones sit landed: under their starts, on the floor."""
    p = np.array([a.start for a in SCENARIO.agents], dtype=float)
    p[:, 2] = SCENARIO.bounds_min[2]
    return p


def run_manual(tmp_path: Path, sim_extra: list[str], coord_extra: list[str],
               timeout: float = 90.0, origin_by_hand: bool = False,
               ) -> tuple[dict[str, Any], Swarm, dict[str, int | None]]:
    """Router, sim with MAVLink for all four, coordinator, four MAVSDK agents; waits for the
    coordinator to finish. Returns (report, swarm (closed), agents' exit codes)."""
    report_path = tmp_path / "report.json"
    base = free_udp_base()
    codes: dict[str, int | None] = {}
    with Swarm(new_id(), log_dir=tmp_path / "logs") as swarm:
        swarm.start_router(vehicle_state=IDS)  # each agent relays its vehicle's state
        swarm.start_sim(SPEC, ["--mavlink", "--mavlink-base-port", str(base), *sim_extra])
        swarm.wait_alive("sim", ["sim"], 60.0)
        coord = swarm.start_coordinator(SPEC, report_path,
                                        ["--quiet", "--wait-timeout", "90", *coord_extra])
        swarm.wait_alive("coordinator", ["coordinator"], 60.0)
        for aid in IDS:
            swarm.start_agent(aid, SPEC, mavsdk_agent_args(SCENARIO, aid, base, "hold",
                                                           origin_by_hand))
        coord.wait_for_line("run started", 90.0)
        coord.wait(timeout=timeout)
        for aid in IDS:
            codes[aid] = swarm.children[f"agent-{aid}"].poll()
    return json.loads(report_path.read_text()), swarm, codes


# --------------------------------------------------------------------------- all MAVSDK


@pytest.fixture(scope="module")
def mavsdk_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str]:
    return swarm_up(tmp_path_factory.mktemp("mavsdk4"))


def test_four_mavsdk_agents_fly_paper4(mavsdk_run: tuple[dict[str, Any], str]) -> None:
    report, _ = mavsdk_run
    assert report["success"], report["message"]
    assert report["arrived"] == 4 == report["agents"]
    assert report["truth_source"] == "sim"
    check_safe(report)
    assert report["lost"] == [] and report["blocked"] == []
    # ground truth: every drone ended within tolerance of its goal
    d = np.linalg.norm(final_positions(report) - SCENARIO.goals(), axis=1)
    assert (d <= 0.15).all(), d
    for a in report["per_agent"]:
        assert a["arrived"] and a["periods"] >= 20 and not a["failsafe"]


def test_setpoint_stream_is_at_least_20_hz_at_the_emulator(
        mavsdk_run: tuple[dict[str, Any], str]) -> None:
    _, sim_log = mavsdk_run
    rates = {m.group(1): (int(m.group(2)), float(m.group(3)))
             for m in RATE_LINE.finditer(sim_log)}
    assert set(rates) == set(IDS), sim_log[-2000:]
    for aid, (n, hz) in rates.items():
        assert n >= 100, (aid, n)  # several seconds in offboard
        assert hz >= 20.0, (aid, hz)


# --------------------------------------------------------------------------- faults


def test_arming_refused_exits_with_the_reason_and_others_fly(tmp_path: Path) -> None:
    report, swarm, codes = run_manual(tmp_path, ["--refuse-arming", "a2"],
                                      ["--start-with", "a0,a1,a3"])
    log = (swarm.log_dir / "agent-a2.log").read_text()
    assert codes["a2"] == 3, (codes, log[-2000:])
    assert "swarm agent a2: vehicle error:" in log
    assert "arming refused: COMMAND_DENIED (Arming denied: preflight check failed" in log
    check_safe(report)
    # a2's drone never left the ground (ground truth), the others arrived
    final = final_positions(report)
    start2 = np.asarray(SCENARIO.agents[2].start)
    assert final[2][2] == pytest.approx(SCENARIO.bounds_min[2], abs=0.05)
    assert np.linalg.norm(final[2][:2] - start2[:2]) < 0.05
    arrived = {a["id"] for a in report["per_agent"] if a["arrived"]}
    assert {"a1", "a3"} <= arrived, report["per_agent"]
    assert "a2" not in arrived and "a2" in report["lost"]
    # a0's goal is a2's start: a0 holds a2 as an obstacle there (a2 never planned), while
    # the truth has a2 on the ground 1 m below. By the coordinator's view a2 is grounded
    # (its drone on the floor at rest, never flown, its agent gone), and the swarm holds it
    # at its start, on a0's goal: a0, unless it arrived, is blocked by a grounded drone,
    # which settles it; the report and the message name a2 with both distances.
    a2 = next(a for a in report["per_agent"] if a["id"] == "a2")
    assert a2["grounded"] and a2["lost"], a2
    a0 = next(a for a in report["per_agent"] if a["id"] == "a0")
    if not a0["arrived"]:
        assert (a0["blocked"], a0["blocked_by"], a0["blocker_state"]) == (
            True, "a2", "grounded"), a0
        assert a0["blocker_held_goal_distance_m"] == pytest.approx(0.0, abs=1e-6)
        assert a0["blocker_goal_distance_m"] == pytest.approx(1.0, abs=0.05)
        assert report["blocked_by"] == {"a0": "a2"}
        assert re.search(r"a0 blocked by a2 \(grounded, (0\.9[5-9]|1\.0[0-5]) m from its "
                         r"goal, held 0\.00 m from it\)", report["message"]), report["message"]
    assert report["success"], report["message"]


def test_link_drop_midflight_drone_hovers_others_stay_safe(tmp_path: Path) -> None:
    report, swarm, codes = run_manual(tmp_path, ["--drop-link", "a1@2.5"], [])
    sim_log = (swarm.log_dir / "sim.log").read_text()
    log = (swarm.log_dir / "agent-a1.log").read_text()
    assert "MAVLink link of a1 dropped" in sim_log
    assert codes["a1"] is None  # its agent keeps running, publishing status lost
    assert "a1: vehicle link lost" in log and "publishing plan status lost" in log, log[-2000:]
    check_safe(report)
    assert report["lost"] == ["a1"], report["lost"]
    a1 = next(a for a in report["per_agent"] if a["id"] == "a1")
    assert a1["failsafe"] and not a1["arrived"]
    # ground truth: a1 hovers where its failsafe stopped it (last 2 s of the run)
    traj = np.asarray(report["trajectory_10hz"])
    tail = traj[-20:, 1]
    assert np.linalg.norm(tail - tail[-1], axis=1).max() < 0.05, tail
    goal1 = SCENARIO.goals()[1]
    assert np.linalg.norm(tail[-1] - goal1) > 0.3  # stopped well short of its goal
    # the others arrived (or are blocked by the lost drone on their goal)
    for a in report["per_agent"]:
        if a["id"] != "a1":
            assert a["arrived"] or a["blocked"], a
    assert report["arrived"] >= 2 and report["success"], report["message"]


# --------------------------------------------------------------------------- mixed


def test_mixed_swarm_two_mavsdk_two_zenoh_fly_paper4(tmp_path: Path) -> None:
    report, sim_log = swarm_up(tmp_path, "--mavsdk-ids", "a0,a1")
    assert report["success"] and report["arrived"] == 4, report["message"]
    check_safe(report)
    d = np.linalg.norm(final_positions(report) - SCENARIO.goals(), axis=1)
    assert (d <= 0.15).all(), d  # one world frame: every drone where its goal is
    rates = {m.group(1) for m in RATE_LINE.finditer(sim_log)}
    assert rates == {"a0", "a1"}, sim_log[-2000:]  # only these flew over MAVLink


# --------------------------------------------------------------------------- one frame from GPS


def test_gps_frame_flies_paper4_with_ekf_origins_30_m_apart(tmp_path: Path) -> None:
    report, _ = swarm_up(tmp_path, "--ekf-origin-offset", f"{OFFSET_M:g}")
    assert report["success"] and report["arrived"] == 4, report["message"]
    check_safe(report)
    d = np.linalg.norm(final_positions(report) - SCENARIO.goals(), axis=1)
    assert (d <= 0.15).all(), d
    # each agent placed its vehicle's origin from GPS where the emulator put it (30 m off)
    expected = ekf_origins(ground_positions(), OFFSET_M)
    assert np.linalg.norm(expected - ground_positions(), axis=1).min() == pytest.approx(30.0)
    for i, aid in enumerate(IDS):
        log = (tmp_path / "logs" / f"agent-{aid}.log").read_text()
        m = ORIGIN_LINE.search(log)
        assert m, log[-2000:]
        found = np.array([float(x) for x in m.groups()])
        assert np.linalg.norm(found - expected[i]) < 0.05, (aid, found, expected[i])


def test_same_flight_without_the_gps_mapping_fails(tmp_path: Path) -> None:
    """Each origin set by hand where the vehicle sits, as without the mapping: every agent
    sees its drone 30 m from where it is, and the swarm does not fly paper-4."""
    report, swarm, codes = run_manual(
        tmp_path, ["--ekf-origin-offset", f"{OFFSET_M:g}"], ["--duration", "15"],
        origin_by_hand=True)
    print("report:", {k: report.get(k) for k in ("success", "arrived", "violations", "lost",
                                                 "message")}, codes)
    refused = [a for a, c in codes.items() if c not in (None, 0)]
    assert (not report["success"] or report["arrived"] < 4 or report["violations"] > 0
            or refused), report
    for aid in IDS:  # and each agent said why: GPS puts its vehicle 30 m away
        log = (swarm.log_dir / f"agent-{aid}.log").read_text()
        m = re.search(r"global and local position disagree by ([\d.]+) m", log)
        assert m and float(m.group(1)) == pytest.approx(OFFSET_M, abs=0.5), log[-2000:]
