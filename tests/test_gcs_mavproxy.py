"""A real ground station on the emulated swarm: MAVProxy (the ``test`` extra) listens on the
ground station port of ``swarm emulate paper-4``, as a user would run it
(``mavproxy.py --master=udpin:127.0.0.1:14550``), and is driven through its own command line.

From MAVProxy's own output: it detects all four vehicles, fetches each one's parameters,
shows each one's PX4 mode, arming state, global position (in the swarm frame, where each
drone sits) and battery; it arms one, takes it off, lands it and names each arming state and
mode on the way (the battery drawing hover current in the air); and it prints no fence
breach, no FTP timeout and no health alarm. A real breach does show: with a 2 m ceiling set
from MAVProxy (GF_MAX_VER_DIST), a 3 m takeoff ends in "fence breach" and a hold at 2 m. Loopback only, free ports; every wait bounded; both
processes stopped in a finally block.
"""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from emulate_helpers import free_udp_ports as free_ports
from emulate_helpers import ground, start_emulate, stop

from protocol.geodetic import DEFAULT_SWARM_ORIGIN, enu_to_geodetic

pytestmark = pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None,
                                reason="MAVProxy (the test extra) is not installed")

POSCTL = 3 << 16  # PX4 custom mode: main mode POSCTL
ALARMS = re.compile(r"fence breach|timed? ?out|ftp|failsafe|battery warning|cell warning|"
                    r"link \d+ down|no link|unhealthy|error", re.IGNORECASE)
DUMP = re.compile(r"\d+: [A-Z_0-9]+ \{")
FIELD = re.compile(r"(\w+) : (-?[\d.]+)")


class MavProxy:
    """MAVProxy on ``udpin:127.0.0.1:<port>``, its stdout collected line by line."""

    def __init__(self, port: int, home: Path) -> None:
        env = {**os.environ, "HOME": str(home)}  # no user's ~/.mavinit.scr
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}",
             "--no-state", "--source-system=255"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=home, env=env,
            start_new_session=True)
        self.lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.lines.append(line.rstrip("\n"))

    def send(self, command: str) -> int:
        """Type ``command``; returns the output line index from which its answer comes."""
        with self._lock:
            mark = len(self.lines)
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def wait(self, pattern: str, since: int = 0, timeout: float = 10.0) -> re.Match[str]:
        """The first output line from ``since`` on matching ``pattern``, within ``timeout``."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                lines = self.lines[since:]
            for line in lines:
                m = rx.search(line)
                if m:
                    return m
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy printed no {pattern!r} within {timeout:g} s:\n"
                             + "\n".join(self.lines[-40:]))

    def status(self, msg_type: str) -> dict[str, float]:
        """``status MSG``: the current vehicle's latest message of that type, as numbers."""
        m = self.wait(rf"\d+: {msg_type} \{{.*\}}", self.send(f"status {msg_type}"))
        return {k: float(v) for k, v in FIELD.findall(m.group(0))}

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self._reader.join(5)


def test_mavproxy_sees_the_four_emulated_vehicles(tmp_path: Path) -> None:
    base, gcs = free_ports(4), free_ports(1)
    emulate = start_emulate(tmp_path, base, gcs)
    gs = MavProxy(gcs, tmp_path)
    try:
        for sysid in range(1, 5):
            gs.wait(rf"Detected vehicle {sysid}:1 on link 0", timeout=20.0)
        gs.wait(r"Received 22 parameters", timeout=15.0)  # the parameter protocol, no FTP

        for i, (x, y, z) in enumerate(ground()):
            sysid = 1 + i
            gs.wait(rf"Set vehicle {sysid}\b", gs.send(f"vehicle {sysid}"))
            hb = gs.status("HEARTBEAT")
            assert hb["autopilot"] == 12 and hb["custom_mode"] == POSCTL  # PX4, POSCTL
            assert int(hb["base_mode"]) & 128 == 0  # disarmed
            gp = gs.status("GLOBAL_POSITION_INT")
            lat, lon, alt = enu_to_geodetic((x, y, z), DEFAULT_SWARM_ORIGIN)
            assert gp["lat"] * 1e-7 == pytest.approx(lat, abs=2e-7), sysid
            assert gp["lon"] * 1e-7 == pytest.approx(lon, abs=3e-7), sysid
            assert gp["alt"] * 1e-3 == pytest.approx(alt, abs=0.05)
            bat = gs.status("BATTERY_STATUS")
            assert bat["battery_remaining"] == 100 and bat["current_battery"] < 100
            st = gs.status("SYS_STATUS")
            assert st["voltage_battery"] == pytest.approx(16800, abs=50)
            assert gs.wait(r"Flight battery:\s+(\d+)%", gs.send("bat")).group(1) == "100"
        positions = ground()
        assert np.linalg.norm(positions[0] - positions[1]) > 2.0  # four distinct places

        # arming state and modes, as MAVProxy says them: fly vehicle 2 up and down from it
        gs.wait(r"Set vehicle 2\b", gs.send("vehicle 2"))
        gs.wait(r"\bARMED\b", gs.send("arm throttle"))
        assert int(gs.status("HEARTBEAT")["base_mode"]) & 128
        mark = gs.send("takeoff 3")
        gs.wait(r"Mode TAKEOFF", mark)
        gs.wait(r"Mode LOITER", mark, timeout=15.0)  # PX4 holds once up there
        assert gs.status("GLOBAL_POSITION_INT")["relative_alt"] == pytest.approx(3000, abs=100)
        time.sleep(1.2)  # a BATTERY_STATUS (1 Hz) from the hovering vehicle
        assert gs.status("BATTERY_STATUS")["current_battery"] >= 1200  # hover: ~14 A
        mark = gs.send("long NAV_LAND")
        gs.wait(r"Mode LAND", mark)
        gs.wait(r"\bDISARMED\b", mark, timeout=20.0)  # landed: PX4 disarms
        assert abs(gs.status("GLOBAL_POSITION_INT")["relative_alt"]) < 100
        gs.wait(r"Set vehicle 3\b", gs.send("vehicle 3"))  # the others never moved
        assert gs.status("HEARTBEAT")["custom_mode"] == POSCTL

        time.sleep(1.5)  # a last SYS_STATUS from every vehicle
        said = [line for line in gs.lines if not DUMP.search(line)]  # not our status dumps
        alarms = [line for line in said if ALARMS.search(line)]
        assert alarms == [], alarms

        # a real breach does show: a 2 m ceiling (GF_MAX_VER_DIST), a 3 m takeoff
        mark = gs.send("vehicle 4")
        gs.wait(r"Received 22 parameters", mark, timeout=15.0)  # vehicle 4's, to set one
        mark = gs.send("param set GF_MAX_VER_DIST 2")
        gs.wait(r"fence enabled", mark)  # SYS_STATUS: the geofence present and enabled
        gs.wait(r"\bARMED\b", gs.send("arm throttle"))
        mark = gs.send("takeoff 3")
        gs.wait(r"fence breach", mark, timeout=15.0)
        gs.wait(r"Mode LOITER", mark, timeout=10.0)  # GF_ACTION 2: PX4 holds there
        time.sleep(1.5)
        alt = gs.status("GLOBAL_POSITION_INT")["relative_alt"] * 1e-3
        assert 2.0 < alt < 2.6, alt  # held just above the ceiling, short of 3 m
        mark = gs.send("long NAV_LAND")
        gs.wait(r"fence OK", mark, timeout=15.0)  # back under the ceiling
        gs.wait(r"\bDISARMED\b", mark, timeout=20.0)
    finally:
        gs.close()
        stop(emulate)
