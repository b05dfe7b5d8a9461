"""Starting a scenario from the dashboard: a real router and dashboard process; POST
/api/scenario with the token launches `swarm up paper-4` on the dashboard's router and swarm
id, the dashboard sees the agents, and the run's report says every agent arrived with zero
violations of r_min."""

from __future__ import annotations

import json
import time
import urllib.request
from pathlib import Path

import pytest
from browser_helpers import chromium_page, needs_chromium

from coordinator.swarm import Swarm, free_port

pytestmark = pytest.mark.timeout(240)


def post(url: str, body: dict, token: str) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json",
                                          "Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


def test_dashboard_starts_a_scenario_that_flies_to_completion(tmp_path: Path) -> None:
    reports = tmp_path / "reports"
    with Swarm(swarm_id="dashrun", log_dir=tmp_path) as swarm:
        swarm.start_router()
        port = free_port()
        token_line, _ = swarm.start_dashboard(port, report_dir=reports)
        token = Path(token_line.split()[-1]).read_text().strip()  # the token file
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # uvicorn may print before it accepts
            try:
                get(base + "/healthz")
                break
            except OSError:
                time.sleep(0.2)
        status, body = post(base + "/api/scenario", {"scenario": "paper-4"}, "wrong")
        assert status == 401
        status, body = post(base + "/api/scenario", {"scenario": "paper-4"}, token)
        assert status == 202, body
        report_path = Path(body["report"])
        seen_agents = 0
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and not report_path.exists():
            snap = get(base + "/api/snapshot")
            seen_agents = max(seen_agents, sum(1 for a in snap["agents"] if a.get("alive")))
            time.sleep(0.5)
        assert report_path.exists(), (tmp_path / "dashboard.log").read_text()[-2000:]
        report = json.loads(report_path.read_text())
    assert seen_agents == 4  # the dashboard watched the run it started
    assert report["success"] is True and report["arrived"] == 4
    assert report["violations"] == 0 and report["min_distance_m"] >= 0.3


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.timeout(420)
@needs_chromium
def test_swarm_up_dashboard_stays_and_flies_the_next_run_from_its_page(tmp_path: Path) -> None:
    """`swarm up paper-4 --dashboard`: after the run the page still answers with the run's
    report; in a real browser the scenario picker lists the presets, and `fly` with the token
    starts paper-4 again on the same router, which flies to success; Ctrl-C then ends the
    launcher with the first run's exit code."""
    import signal
    import subprocess
    import sys

    from coordinator.swarm import ROOT

    port = free_port()
    logs = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "up", "paper-4", "--dashboard",
         "--dashboard-port", str(port), "--logs", str(logs), "--swarm-id", "staying"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # bounded by the test's timeout
            lines.append(line)
            if line.startswith("the dashboard stays up"):
                break
        assert lines and lines[-1].startswith("the dashboard stays up"), "".join(lines[-30:])
        base = f"http://127.0.0.1:{port}"
        first = get(base + "/api/reports")
        assert [r["report"]["success"] for r in first["live"]] == [True]
        token = (logs / "dashboard.token").read_text().strip()
        with chromium_page() as page:
            page.goto(base + "/", wait_until="load", timeout=20_000)
            page.wait_for_function("window.__swarm && window.__swarm.scenarios && "
                                   "window.__swarm.scenarios.includes('paper-8')",
                                   timeout=20_000)
            page.fill("#token", token)
            page.fill("#scenario", "paper-4")
            page.click("#btn-fly")
            page.wait_for_function("window.__swarm.lastPost && "
                                   "window.__swarm.lastPost.status === 202", timeout=20_000)
            report_path = Path(page.evaluate("window.__swarm.lastPost.body.report"))
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not report_path.exists():
            time.sleep(0.5)
        second = json.loads(report_path.read_text())
        assert second["success"] and second["arrived"] == 4 and second["violations"] == 0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0  # the first run's outcome
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
