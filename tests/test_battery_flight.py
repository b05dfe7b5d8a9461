"""The dashboard shows each real vehicle's battery draining as it flies: ``swarm emulate
paper-4`` (PX4-like autopilots whose packs drain with the thrust they fly with, reported in
SYS_STATUS and BATTERY_STATUS) runs as its own process, and ``swarm up paper-4 --vehicle
mavsdk --external --dashboard`` flies it with four MAVSDK agents; the dashboard's
``/api/snapshot``, polled through the flight, has every drone's charge left falling from
full, each figure the emulator's own charge (its truth log) to the per cent, and its page's
table (read in Debian's chromium when it is installed) shows the same figures. Real processes, loopback UDP and TCP on free ports, every wait bounded, both
stopped in finally blocks."""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path
from typing import Any

import pytest
from browser_helpers import CHROMIUM, chromium_page, needs_chromium
from emulate_helpers import free_udp_ports, start_emulate, stop

from coordinator.swarm import ROOT, free_port

pytestmark = pytest.mark.timeout(300)

IDS = ["a0", "a1", "a2", "a3"]
CAPACITY_MAH = 400.0  # small packs, so that one short flight drains them measurably
CELLS, CELL_FULL_V, CELL_EMPTY_V = 4, 4.2, 3.5  # sim.px4_battery.BatteryConfig's pack
HOVER_A = 14.0


def get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


class Lines:
    """A child's output read on a thread; ``seen(prefix)`` is set once a line starts so."""

    def __init__(self, proc: subprocess.Popen[str], prefix: str) -> None:
        self.lines: list[str] = []
        self.seen = threading.Event()
        self._proc, self._prefix = proc, prefix
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self.lines.append(line)
            if line.startswith(self._prefix):
                self.seen.set()

    def tail(self) -> str:
        return "".join(self.lines[-40:])


def watch_batteries(base: str, done: threading.Event, deadline: float
                    ) -> dict[str, list[tuple[float, float]]]:
    """Each agent's (charge left, voltage [V]) as the snapshots show them, every change,
    polled every 0.25 s until ``done`` is set."""
    series: dict[str, list[tuple[float, float]]] = {a: [] for a in IDS}
    while not done.is_set() and time.monotonic() < deadline:
        try:
            snap = get(base + "/api/snapshot")
        except OSError:  # the dashboard is still starting
            time.sleep(0.25)
            continue
        for a in snap["agents"]:
            tel = a["telemetry"]
            if a["id"] in series and tel is not None and tel["battery_remaining"] is not None:
                figure = (tel["battery_remaining"], tel["battery_voltage_v"])
                if not series[a["id"]] or series[a["id"]][-1] != figure:
                    series[a["id"]].append(figure)
        time.sleep(0.25)
    return series


def read_table(base: str) -> dict[str, str]:
    """The battery cell of each row of the page's agent table, read in chromium."""
    with chromium_page() as page:
        page.goto(base + "/", wait_until="load", timeout=20_000)
        page.wait_for_function("document.querySelectorAll('#agents tbody tr').length === 4 "
                               "&& [...document.querySelectorAll('#agents tbody td.battery')]"
                               ".every((td) => td.textContent.includes('%'))",
                               timeout=20_000)
        cells: dict[str, str] = page.evaluate(
            "Object.fromEntries([...document.querySelectorAll('#agents tbody tr')].map("
            "(tr) => [tr.dataset.id, tr.cells[9].textContent]))")
        return cells


def fly(tmp_path: Path) -> tuple[dict[str, list[tuple[float, float]]], dict[str, Any],
                                 dict[str, str] | None, dict[str, Any]]:
    """Emulate and fly paper-4 with the dashboard: the batteries seen through the flight,
    the snapshot after it, the page's battery cells (None without chromium), the report."""
    base_port, gcs = free_udp_ports(4), free_udp_ports(1)
    port, report_path = free_port(), tmp_path / "report.json"
    emulate = start_emulate(tmp_path, base_port, gcs, "--battery-mah", str(CAPACITY_MAH),
                            "--truth-log", str(tmp_path / "truth.jsonl"))
    try:
        up = subprocess.Popen(
            [sys.executable, "-m", "coordinator.cli", "up", "paper-4", "--vehicle", "mavsdk",
             "--external", "--mavlink-base-port", str(base_port), "--dashboard",
             "--dashboard-port", str(port), "--json", str(report_path), "--no-record",
             "--swarm-id", f"b{uuid.uuid4().hex[:8]}", "--logs", str(tmp_path / "logs")],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
            start_new_session=True)
        lines = Lines(up, "the dashboard stays up")
        base = f"http://127.0.0.1:{port}"
        try:
            series = watch_batteries(base, lines.seen, time.monotonic() + 200)
            assert lines.seen.is_set(), lines.tail()
            after = get(base + "/api/snapshot")
            page = read_table(base) if CHROMIUM.exists() else None
        finally:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGINT)
            try:
                up.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait(10)
    finally:
        stop(emulate)
    return series, after, page, json.loads(report_path.read_text())


Flight = tuple[dict[str, list[tuple[float, float]]], dict[str, Any], dict[str, str] | None,
               dict[str, Any], Path]


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    tmp = tmp_path_factory.mktemp("battery")
    return (*fly(tmp), tmp)


def test_the_dashboard_shows_every_emulated_drones_battery_draining(flight: Flight) -> None:
    series, after, _, report, tmp_path = flight
    assert report["success"] and report["truth_source"] == "vehicles", report["message"]
    flight_s = report["termination_time_s"]
    print({a: (s[0], s[-1], len(s)) for a, s in series.items()}, f"flight {flight_s} s")
    full_v = CELLS * CELL_FULL_V
    for aid, s in series.items():
        charges = [c for c, _ in s]
        assert len(charges) >= 3, (aid, s)  # several reports, each a change
        assert charges[0] >= 0.97, (aid, s)  # full when the agent first reported it
        assert all(b <= a for a, b in itertools.pairwise(charges)), (aid, s)
        # a hover draws HOVER_A: the flight alone takes about this much out of the pack (half
        # of it at least: the charge is reported in whole per cent)
        drawn = HOVER_A * flight_s / 3.6 / CAPACITY_MAH
        assert charges[-1] <= charges[0] - 0.5 * drawn, (aid, s, drawn)
        assert charges[-1] < 1.0
        for _, volts in s:
            assert volts is not None and math.isfinite(volts)
            assert CELLS * CELL_EMPTY_V - 1.0 < volts <= full_v, (aid, s)
        assert s[-1][1] < s[0][1], (aid, s)  # the voltage fell with the charge and the load
    shown = {a["id"]: a["telemetry"] for a in after["agents"]}
    assert sorted(shown) == IDS
    for aid in IDS:  # after the flight the table keeps each drone's last figures
        assert shown[aid]["battery_remaining"] == series[aid][-1][0]
        assert shown[aid]["battery_voltage_v"] == series[aid][-1][1]
    assert "implausible" not in after["dropped"], after["dropped"]
    logs = "".join((tmp_path / "logs" / f"agent-{a}.log").read_text() for a in IDS)
    assert "battery reading refused" not in logs
    # every figure shown is the emulator's own charge (its truth log, 20 Hz), rounded to the
    # whole per cent MAVLink carries
    ticks = [json.loads(line) for line in (tmp_path / "truth.jsonl").read_text().splitlines()]
    truth = [t["battery_remaining"] for t in ticks if "battery_remaining" in t]
    for i, aid in enumerate(IDS):
        for charge, _ in series[aid]:
            assert min(abs(t[i] - charge) for t in truth) <= 0.0051, (aid, charge)


@pytest.mark.browser
@needs_chromium
def test_the_page_shows_the_same_battery_figures(flight: Flight) -> None:
    series, _, page, _, _ = flight
    assert page is not None
    for aid in IDS:
        charge, volts = series[aid][-1]
        assert page[aid] == f"{100 * charge:.0f} %, {volts:.2f} V", page
        assert re.fullmatch(r"\d{1,2} %, \d\d\.\d\d V", page[aid]), page
