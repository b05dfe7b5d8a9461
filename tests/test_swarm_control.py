"""`swarm control` against a flying `swarm up` swarm (real router with credentials, sim,
coordinator and four agents as OS processes), sent with the dashboard's credentials:
`stop` holds every drone (the coordinator's repeated start does not undo it), `start`
flies on, `land` lands every drone (the sim's ground truth) and each agent reports
``landed``; credentials of another user are refused before anything is sent."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from coordinator.control import reached, sender_for
from coordinator.swarm import ROOT
from protocol.messages import Command
from protocol.scenario import parse_scenario, resolve_scenario
from protocol.session import CONFIG_ENV, ZenohConfig

HALF = 2.4  # m: the corners of a square four drones swap across (6.8 m, about 10 s at
# cruise), so that the run is still on when ``land`` comes, however slowly a client starts
CORNERS = [(-HALF, -HALF, 1.0), (HALF, -HALF, 1.0), (HALF, HALF, 1.0), (-HALF, HALF, 1.0)]


def write_scenario(path: Path) -> Path:
    """The square swap as a scenario file (each drone to the opposite corner)."""
    square = parse_scenario({
        "version": 1, "name": "square-4", "r_min": 0.3, "duration": 40.0,
        "goal_tolerance": 0.1, "bounds": {"min": [-3.0, -3.0, 0.0], "max": [3.0, 3.0, 2.0]},
        "agents": [{"id": f"a{i}", "start": list(c), "goal": list(CORNERS[(i + 2) % 4])}
                   for i, c in enumerate(CORNERS)]}, "square-4")
    path.write_text(square.to_toml())
    return path


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def control(*args: str, env: dict[str, str], timeout: float = 60.0
            ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "coordinator.cli", "control", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=timeout,
                          env={**os.environ, **env})


def test_control_land_lands_a_flying_swarm(tmp_path: Path) -> None:
    port, logs, report = free_tcp_port(), tmp_path / "logs", tmp_path / "report.json"
    scenario = resolve_scenario(str(write_scenario(tmp_path / "square-4.toml")))
    swarm = f"c{uuid.uuid4().hex[:8]}"
    up = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "up", scenario.source, "--port", str(port),
         "--swarm-id", swarm, "--logs", str(logs), "--json", str(report), "--duration", "25"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        start_new_session=True)
    lines: list[str] = []
    try:
        assert up.stdout is not None
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            line = up.stdout.readline()
            lines.append(line)
            if not line or "run started" in line:
                break
        assert "run started" in lines[-1], "".join(lines)[-3000:]
        t_run = time.monotonic()
        time.sleep(1.0)  # in the air, on the way to the goals
        env = {CONFIG_ENV: str(logs / "auth" / "client-dashboard.json5")}
        where = ("--swarm-id", swarm, "--zenoh-connect", f"tcp/127.0.0.1:{port}")
        held = control("stop", *where, "--wait", "10", env=env)
        assert held.returncode == 0, held.stdout + held.stderr
        assert held.stdout.count(" hold\n") == 4, held.stdout
        time.sleep(6.0)  # held (back at the point of the stop): the coordinator's repeated
        # start does not undo the stop
        flying = control("start", *where, "--wait", "10", env=env)
        t_start = time.monotonic()  # the agents reported flying again by now
        assert flying.returncode == 0 and "not taken" not in flying.stdout, flying.stdout
        time.sleep(1.5)  # on the way to the goals again (about 0.5 m at cruise)
        done = control("land", *where, "--wait", "20", env=env)
        assert done.returncode == 0, done.stdout + done.stderr
        assert f"land sent to swarm {swarm} as dashboard" in done.stdout
        for aid in ("a0", "a1", "a2", "a3"):
            assert f"swarm control: {aid} landed" in done.stdout, done.stdout
        up.communicate(timeout=60)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait(10)
    rep = json.loads(report.read_text())
    traj = np.asarray(rep["trajectory_10hz"])  # (t, agent, xyz), the sim's ground truth
    assert traj[:, :, 2].max() > 0.9  # it flew at 1 m before
    # held: 6 s after the stop no drone had gone on to its goal; after the start each got
    # closer to it than it ever was while held
    goals = np.array([a.goal for a in scenario.agents])
    to_goal = np.linalg.norm(traj - goals, axis=2)  # (t, agent)
    k_start = round((t_start - t_run) * 10)
    print("to goal when started again [m]:", np.round(to_goal[k_start], 2))
    assert to_goal[k_start - 5].min() > 1.0, to_goal[k_start - 5]
    assert (to_goal[k_start:].min(axis=0) < to_goal[k_start - 30:k_start].min(axis=0) - 0.3).all()
    coord_log = (logs / "coordinator.log").read_text()
    assert "the dashboard said stop: start paused" in coord_log
    assert "the dashboard said start: start resumed" in coord_log
    final = traj[-1]
    assert np.abs(final[:, 2]).max() < 0.05, final  # every drone down on the floor (z = 0)
    assert rep["violations"] == 0


def test_control_refuses_credentials_of_another_user(tmp_path: Path) -> None:
    from protocol.auth import Credentials, write_bundle

    creds = Credentials.generate("s1", ["a0"])
    bundle = write_bundle(creds, tmp_path / "auth", ["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:1"])
    agent = ZenohConfig.from_cli("client", connect="tcp/127.0.0.1:1",
                                 config_file=str(bundle.client("agent-a0")))
    with pytest.raises(Exception, match="only coordinator or dashboard may publish control"):
        sender_for(agent, "dashboard")
    dash = ZenohConfig.from_cli("client", connect="tcp/127.0.0.1:1",
                                config_file=str(bundle.client("dashboard")))
    assert sender_for(dash, "coordinator") == "dashboard"
    assert reached(Command.LAND, "landed") and not reached(Command.LAND, "hold")
    assert reached(Command.START, "ok") and not reached(Command.START, "hold")
