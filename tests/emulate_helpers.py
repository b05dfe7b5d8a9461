"""Helpers of the tests that run ``swarm emulate``: free loopback UDP ports, the process
started and stopped (bounded), and where paper-4's drones sit landed."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from swarm_helpers import free_port_range

from coordinator.swarm import ROOT
from protocol.scenario import resolve_scenario

SCENARIO = resolve_scenario("paper-4")


def free_udp_ports(n: int) -> int:
    """A port p in 30000..33999 with p..p+n-1 free for UDP right now."""
    return free_port_range(n, socket.SOCK_DGRAM, lo=30000, span=4000)


def ground() -> np.ndarray:
    p = np.array([a.start for a in SCENARIO.agents], dtype=float)
    p[:, 2] = SCENARIO.bounds_min[2]
    return p


def start_emulate(tmp_path: Path, base: int, gcs: int, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "emulate", "paper-4", "--base-port",
         str(base), "--gcs-port", str(gcs), *extra], stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, cwd=ROOT, start_new_session=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 30.0
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("emulate ready"):
            return proc
    stop(proc)
    raise AssertionError("no 'emulate ready' within 30 s:\n" + "".join(lines))


def stop(proc: subprocess.Popen[str]) -> str:
    """SIGTERM, then SIGKILL after 10 s; the rest of its output."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=10)
    return out or ""


