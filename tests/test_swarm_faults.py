"""Faults in the distributed swarm, over real Zenoh on loopback, judged by the sim's ground
truth: a late-joining agent, an agent killed with SIGKILL mid-flight, a hostile publisher
spraying malformed and spoofed messages, and the launcher stopping every child on SIGTERM.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np
from swarm_helpers import Publishers, leftover_pids

from coordinator.swarm import ROOT, Swarm
from protocol import keys
from protocol.codec import encode
from protocol.messages import SCHEMA_VERSION, Plan, PlanStatus, Setpoint, Telemetry

SPEC = "paper-4"
IDS = ["a0", "a1", "a2", "a3"]
R_MIN = 0.3


def new_id() -> str:
    return f"t{uuid.uuid4().hex[:8]}"


def start_base(swarm: Swarm, report: Path, extra: list[str] = ()):
    swarm.start_router()
    swarm.start_sim(SPEC)
    swarm.wait_alive("sim", ["sim"], 60.0)
    coord = swarm.start_coordinator(SPEC, report, ["--wait-timeout", "90", *extra])
    swarm.wait_alive("coordinator", ["coordinator"], 60.0)  # it watches liveliness from now
    return coord


def test_late_joining_agent_is_picked_up(tmp_path: Path) -> None:
    report_path = tmp_path / "r.json"
    with Swarm(new_id(), log_dir=tmp_path / "logs") as swarm:
        coord = start_base(swarm, report_path, ["--start-with", "a0,a1,a2"])
        for aid in IDS[:3]:
            swarm.start_agent(aid, SPEC)
        coord.wait_for_line("run started: 3 agents alive", 90.0)
        assert "a3" not in swarm.alive("agent")
        swarm.start_agent("a3", SPEC)  # joins while the others already fly
        swarm.wait_alive("agent", ["a3"], 30.0)
        rc = coord.wait(timeout=60.0)
    report = json.loads(report_path.read_text())
    assert rc == 0 and report["success"], report["message"]
    assert report["arrived"] == 4 and report["violations"] == 0
    assert report["min_distance_m"] >= R_MIN
    late = next(a for a in report["per_agent"] if a["id"] == "a3")
    others = [a for a in report["per_agent"] if a["id"] != "a3"]
    assert late["arrived"] and late["periods"] >= 10
    assert late["joined_at_s"] > 0.0  # it really joined after the start
    assert all(a["joined_at_s"] == 0.0 for a in others)


def test_sigkill_agent_midflight_leaves_others_safe_and_arriving(tmp_path: Path) -> None:
    report_path = tmp_path / "r.json"
    with Swarm(new_id(), log_dir=tmp_path / "logs") as swarm:
        coord = start_base(swarm, report_path)
        for aid in IDS:
            swarm.start_agent(aid, SPEC)
        swarm.wait_alive("agent", IDS, 90.0)
        coord.wait_for_line(re.compile(r"^\s*t=\s*1\.\d s"), 60.0)  # 1 s into the flight
        swarm.children["agent-a0"].send_signal(signal.SIGKILL)
        gone_s = swarm.wait_gone("agent", "a0", 5.0)
        rc = coord.wait(timeout=60.0)
    report = json.loads(report_path.read_text())
    assert gone_s < 2.0  # the token vanished at once (TCP link closed)
    assert report["lost"] == ["a0"]
    dead = next(a for a in report["per_agent"] if a["id"] == "a0")
    assert dead["lost"] and not dead["arrived"] and dead["failsafe"]  # the sim's hover
    assert report["violations"] == 0 and report["min_distance_m"] >= R_MIN
    # The swarm holds killed a0 where its last plan put it at the loss (the truth then, by
    # the coordinator's view); its drone flew on that plan until the sim's failsafe braked
    # it, farther on. a2, whose goal is a0's start, may stop short behind the held a0: it
    # counts as blocked only by a0, lost, held or truly within the blocking radius of its
    # goal, and the message names it with both distances.
    radius = blocking_radius_of(SPEC)
    for a in report["per_agent"]:
        if a["id"] == "a0" or a["arrived"]:
            continue
        assert (a["blocked"], a["blocked_by"], a["blocker_state"]) == (True, "a0", "lost"), a
        held, truth = a["blocker_held_goal_distance_m"], a["blocker_goal_distance_m"]
        assert held is not None and truth is not None and min(held, truth) <= radius, a
        said = re.search(rf"{a['id']} blocked by a0 \(lost, ([\d.]+) m from its goal, "
                         r"held ([\d.]+) m from it\)", report["message"])
        assert said, report["message"]
        assert abs(float(said[1]) - truth) <= 0.006 and abs(float(said[2]) - held) <= 0.006
    assert report["arrived"] + len(report["blocked"]) == 3
    assert rc == 0 and report["success"], report["message"]


def blocking_radius_of(spec: str) -> float:
    """The coordinator's blocking radius [m] for ``spec`` (coordinator.report)."""
    from agent.config import planner_config_for
    from coordinator.report import blocking_radius
    from protocol.scenario import resolve_scenario

    scenario = resolve_scenario(spec)
    cfg = planner_config_for(scenario)
    return blocking_radius(cfg.r_plan, cfg.margin, cfg.tilt_deg, scenario.goal_tolerance)


def test_dead_drone_on_a_goal_is_reported_as_blocking_not_as_a_failure(tmp_path: Path) -> None:
    """a0 dies hovering at its start, which is a2's goal: a2 reports blocked_by a0, the
    others arrive, and the run counts as a success with a2 blocked."""
    report_path = tmp_path / "r.json"
    with Swarm(new_id(), log_dir=tmp_path / "logs") as swarm:
        coord = start_base(swarm, report_path, ["--start-with", "a1,a2,a3"])
        for aid in IDS:
            swarm.start_agent(aid, SPEC)
        swarm.wait_alive("agent", IDS, 90.0)
        swarm.children["agent-a0"].send_signal(signal.SIGKILL)
        swarm.wait_gone("agent", "a0", 5.0)
        rc = coord.wait(timeout=60.0)
    report = json.loads(report_path.read_text())
    assert report["lost"] == ["a0"] and report["blocked"] == ["a2"]
    blocked = next(a for a in report["per_agent"] if a["id"] == "a2")
    assert blocked["blocked_by"] == "a0" and not blocked["arrived"]
    # (its deadlock count is not asserted: the run ends once a2 is reported blocked, which
    # can come before it has stood still for a whole 2 s stall window; 0 in one of 4 runs)
    assert report["deadlocks_resolved"] == sum(a["deadlocks"] for a in report["per_agent"])
    assert report["arrived"] == 2  # a1 and a3
    assert report["violations"] == 0 and report["min_distance_m"] >= R_MIN
    assert rc == 0 and report["success"], report["message"]


def _raw(obj: dict) -> bytes:
    return msgpack.packb(obj)


def test_hostile_publisher_changes_nothing_but_drop_counters(tmp_path: Path) -> None:
    swarm_id = new_id()
    report_path = tmp_path / "r.json"
    sent = {"plan": 0, "other": 0}
    stop = threading.Event()
    rng = np.random.default_rng(1)
    good = Plan(sender="a2", seq=2**40, stamp_ns=time.time_ns(),
                ctrl_pts_m=np.zeros((6, 3)), t0_ns=time.time_ns(), horizon_s=3.0, degree=3,
                r_safe_m=0.4, v_max_mps=1.7, status=PlanStatus.OK)
    spoofed_plan = encode(good)  # sender a2, sent on a1's key
    spoofed_sp = encode(Setpoint(sender="a1", seq=1, stamp_ns=1, position_m=(1.7, 1.7, 1.9),
                                 velocity_m_s=(0, 0, 0), accel_m_s2=(0, 0, 0)))
    nan_plan = _raw({"v": SCHEMA_VERSION, "type": "Plan", "sender": "a1", "seq": 1, "stamp_ns": 1,
                     "ctrl_pts_m": {"shape": [6, 3], "data": [float("nan")] * 18},
                     "t0_ns": 1, "horizon_s": 3.0, "degree": 3, "r_safe_m": 0.4,
                     "v_max_mps": 1.7, "status": "ok"})
    wrong_type = encode(Telemetry(sender="a1", seq=1, stamp_ns=1, qp_ms=0, step_ms=0,
                                  status="ok", slack_max=0, conflicts=0, neighbours=0,
                                  oldest_plan_age_s=0, missed_periods=0, invalid_dropped=0,
                                  arrived=True, goal_m=(0, 0, 0), blocked_by=""))

    def spray(swarm: Swarm) -> None:
        # each key from a session of the user the router lets publish there: an insider
        # with stolen credentials (anyone else cannot even join the router)
        with Publishers(swarm) as s:
            k = keys
            while not stop.is_set():
                for key, payload, kind in (
                    (k.plan_key(swarm_id, "a1"), rng.bytes(40), "plan"),
                    (k.plan_key(swarm_id, "a1"), spoofed_plan, "plan"),
                    (k.plan_key(swarm_id, "a3"), nan_plan, "plan"),  # sender a1 on a3's key
                    (k.plan_key(swarm_id, "a0"), wrong_type, "plan"),
                    (k.setpoint_key(swarm_id, "a0"), spoofed_sp, "other"),
                    (k.setpoint_key(swarm_id, "a2"), rng.bytes(30), "other"),
                    (k.state_key(swarm_id, "a1"), rng.bytes(30), "other"),
                    (k.mission_key(swarm_id, "a0"), rng.bytes(50), "other"),
                    (k.control_key(swarm_id), b"\x81\xa1v\x07", "other"),
                    (k.truth_key(swarm_id), rng.bytes(64), "other"),
                    (k.telemetry_key(swarm_id, "a1"), spoofed_plan, "other"),
                ):
                    s.put(key, payload)
                    sent[kind] += 1
                stop.wait(0.02)

    with Swarm(swarm_id, log_dir=tmp_path / "logs") as swarm:
        coord = start_base(swarm, report_path)
        for aid in IDS:
            swarm.start_agent(aid, SPEC)
        coord.wait_for_line("run started", 90.0)
        sprayer = threading.Thread(target=spray, args=(swarm,), daemon=True)
        sprayer.start()
        try:
            rc = coord.wait(timeout=60.0)
        finally:
            stop.set()
            sprayer.join(10.0)
        sim_rc = swarm.stop("sim", timeout=20.0)
        sim_log = (swarm.log_dir / "sim.log").read_text()
    report = json.loads(report_path.read_text())
    assert rc == 0 and report["success"], report["message"]
    assert report["arrived"] == 4 and report["violations"] == 0
    assert report["min_distance_m"] >= R_MIN
    assert 4.0 < report["termination_time_s"] < 12.0  # as without the attack
    assert sent["plan"] > 100
    for a in report["per_agent"]:
        # every agent subscribes to agent/*/plan: it saw and dropped the sprayed plans
        assert a["invalid_dropped"] >= 0.3 * sent["plan"], (a, sent)
    assert sum(report["coordinator_dropped"].values()) > 0  # truth + telemetry garbage
    m = re.search(r"sim stopped: .*?(\d+) dropped", sim_log)
    assert sim_rc == 0 and m, f"sim exit code {sim_rc}; its log ends: {sim_log[-1500:]}"
    assert int(m.group(1)) > 0.3 * sent["other"] / 11 * 2  # the setpoints (no missions)




def test_swarm_up_stops_every_child_on_sigterm(tmp_path: Path) -> None:
    swarm_id = new_id()
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "up", "paper-4", "--swarm-id", swarm_id,
         "--logs", str(tmp_path / "logs")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        start_new_session=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 90
        for line in proc.stdout:
            if "agents alive" in line or time.monotonic() > deadline:
                break
        assert len(leftover_pids(swarm_id)) >= 6  # launcher + sim + coordinator + 4 agents
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
        assert proc.returncode != 0  # interrupted: no successful run
        deadline = time.monotonic() + 10
        while leftover_pids(swarm_id) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert leftover_pids(swarm_id) == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for pid in leftover_pids(swarm_id):
            os.kill(pid, signal.SIGKILL)
