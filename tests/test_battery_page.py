"""The page shows a low battery: a real router and dashboard process, agents' telemetry
published over real Zenoh (each as the agent's own user), and Debian's chromium reading the
table and the alerts: a drone below 15 % gets a ``low_battery`` alert and a red battery cell,
one above neither, one without a battery ``–``, and a telemetry with an absurd charge is
refused (counted ``implausible``) without ending the dashboard."""

from __future__ import annotations

import json
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser_helpers import chromium_page, needs_chromium
from swarm_helpers import Publishers

from coordinator.swarm import Swarm, free_port
from protocol import keys
from protocol.codec import encode
from protocol.messages import Telemetry

BATTERIES = {"a0": (0.09, 14.2), "a1": (0.62, 15.3), "a2": (None, None), "a3": (1.7, 15.0)}

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(180),
    needs_chromium,
]


def publish(pubs: Publishers, swarm: str, stop: threading.Event) -> None:
    """Every agent's telemetry at 5 Hz, as its agent would (bounded: at most a minute)."""
    for k in range(5 * 60):
        if stop.is_set():
            return
        for aid, (charge, volts) in BATTERIES.items():
            pubs.put(keys.telemetry_key(swarm, aid), encode(Telemetry(
                sender=aid, seq=k, stamp_ns=time.time_ns(), qp_ms=0.3, step_ms=1.0,
                status="hold", slack_max=0.0, conflicts=0, neighbours=3,
                oldest_plan_age_s=0.1, missed_periods=0, invalid_dropped=0, arrived=False,
                goal_m=np.array([0.0, 0.0, 1.0]), blocked_by="", battery_remaining=charge,
                battery_voltage_v=volts)))
        stop.wait(0.2)


def read_page(url: str) -> dict[str, Any]:
    with chromium_page() as page:
        page.goto(url, wait_until="load", timeout=20_000)
        page.wait_for_function("document.querySelectorAll('#agents tbody tr').length === 3 "
                               "&& document.querySelector('#alerts li.low_battery')",
                               timeout=30_000)
        return page.evaluate("""() => ({
            cells: Object.fromEntries([...document.querySelectorAll('#agents tbody tr')]
                .map((tr) => [tr.dataset.id, [tr.cells[9].textContent,
                                              tr.cells[9].className]])),
            alerts: [...document.querySelectorAll('#alerts li')]
                .map((li) => [li.className, li.textContent])})""")


def test_the_page_alerts_on_a_low_battery_and_marks_its_cell(tmp_path: Path) -> None:
    stop = threading.Event()
    with Swarm(swarm_id="battery", log_dir=tmp_path) as swarm, Publishers(swarm) as pubs:
        swarm.start_router()
        port = free_port()
        swarm.start_dashboard(port)
        feeder = threading.Thread(target=publish, args=(pubs, swarm.swarm_id, stop), daemon=True)
        feeder.start()
        try:
            seen = read_page(f"http://127.0.0.1:{port}/")
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/snapshot", timeout=10) as r:
                snap = json.loads(r.read())
        finally:
            stop.set()
            feeder.join(10)
    assert seen["cells"] == {"a0": ["9 %, 14.20 V", "battery bad"],
                             "a1": ["62 %, 15.30 V", "battery"], "a2": ["–", "battery"]}
    assert seen["alerts"] == [["low_battery", "a0: battery low, 9 % left, 14.20 V"]]
    assert [a["id"] for a in snap["agents"]] == ["a0", "a1", "a2"]  # a3's refused, each one
    assert snap["dropped"]["implausible"] >= 3
