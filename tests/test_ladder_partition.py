"""The failsafe ladder on a real swarm: `swarm emulate paper-4` (four PX4-like autopilots),
a router, and `swarm up --vehicle mavsdk --external` against them. Mid-flight the router is
killed: every agent is cut off from the ground and its peers while its MAVLink link stays
up. By the emulator's own truth log, every drone hovers from about 1 s after the cut and
lands (descends to the floor, PX4 disarms it) after the agents' --land-after, 10 s.

The agents run at the test's CPU priority (``--agent-nice 0``): niced below everything on a
loaded host, an agent's loop can stall past its --link-timeout (0.6 s) of MAVSDK telemetry,
and it then takes its vehicle for lost and stops planning (agent.runtime, "Own vehicle
lost"), which is a different failsafe from the one tested here.
"""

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
from emulate_helpers import free_udp_ports, start_emulate, stop

from coordinator.swarm import ROOT

LAND_AFTER_S = 10.0  # the agents' default --land-after
DESCENT_MIN_MPS = 0.3  # slowest descent accepted from the hover to the floor [m/s] ...
DESCENT_SLACK_S = 3.0  # ... plus this long to begin after land-after and to settle [s]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ticks(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    return [r for r in rows if "t_s" in r]


def wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float) -> str:
    assert proc.stdout is not None
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if text in line:
            return line
    raise AssertionError(f"no {text!r} within {timeout_s:g} s:\n" + "".join(seen)[-3000:])


@pytest.mark.slow
def test_cut_off_from_the_ground_hover_then_land(tmp_path: Path) -> None:
    base, gcs, port = free_udp_ports(4), free_udp_ports(1), free_tcp_port()
    truth = tmp_path / "truth.jsonl"
    emulate = start_emulate(tmp_path, base, gcs, "--truth-log", str(truth))
    router = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "router", "--listen",
         f"tcp/127.0.0.1:{port}", "--insecure"], stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, cwd=ROOT, start_new_session=True)
    up = None
    try:
        wait_line(router, "router listening", 30.0)
        up = subprocess.Popen(
            [sys.executable, "-m", "coordinator.cli", "up", "paper-4", "--vehicle", "mavsdk",
             "--external", "--mavlink-base-port", str(base), "--router",
             f"tcp/127.0.0.1:{port}", "--swarm-id", f"l{uuid.uuid4().hex[:8]}",
             "--logs", str(tmp_path / "logs"), "--duration", "120", "--agent-nice", "0"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
            start_new_session=True)
        wait_line(up, "run started", 120.0)
        time.sleep(1.5)  # on the way to the goals
        os.killpg(router.pid, signal.SIGKILL)
        t_cut = ticks(truth)[-1]["t_s"]
        time.sleep(LAND_AFTER_S + 10.0)
        rows = ticks(truth)
    finally:
        if up is not None:
            os.killpg(up.pid, signal.SIGTERM)
            try:
                up.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.communicate(timeout=10)
        stop(router)
        stop(emulate)
    t = np.array([r["t_s"] for r in rows]) - t_cut
    p = np.array([r["positions_m"] for r in rows])  # (tick, drone, xyz)
    v = np.linalg.norm(np.array([r["velocities_m_s"] for r in rows]), axis=2)
    armed = np.array([r["armed"] for r in rows])
    assert v[(t > -0.5) & (t < 0.0)].max() > 0.2  # moving when cut off
    hover = (t > 3.5) & (t < LAND_AFTER_S - 0.5)  # braked by 3.5 s: 1 s of silence, then ~1 m/s
    print("speed while cut off, 3.5..9.5 s: max", v[hover].max(), "height min",
          p[hover, :, 2].min())
    z = p[hover, :, 2]
    assert v[hover].max() < 0.1 and np.abs(z - z[0]).max() < 0.05  # hovering ...
    assert z.min() > 0.2  # ... in the air
    after = t > 0.0
    down = [float(t[after][np.argmax(p[after, k, 2] < 0.1)]) for k in range(4)]
    # the planned descent: DESCENT_MIN_MPS at the least, after DESCENT_SLACK_S to begin and
    # to settle on the floor
    latest = [LAND_AFTER_S + DESCENT_SLACK_S + float(h) / DESCENT_MIN_MPS for h in z[-1]]
    print("seconds after the cut each drone was down (below 0.1 m):", down, "latest", latest)
    assert all(LAND_AFTER_S < s < late for s, late in zip(down, latest, strict=True)), (down, latest)
    end = t > t[-1] - 1.0
    print("at the end: heights", p[-1, :, 2], "armed", armed[-1])
    assert np.abs(p[end, :, 2]).max() < 0.1 and not armed[end].any()  # down and disarmed
