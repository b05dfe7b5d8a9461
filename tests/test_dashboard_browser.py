"""The dashboard in headless Chromium (Debian's, driven by Playwright) against a real swarm:
router, sim, coordinator, 4 agents and the dashboard, each an OS process on explicit
tcp/127.0.0.1 ports, ground truth from the sim over our own Zenoh session.

What must hold: the page loads without console errors and says "no swarm: waiting for data"
before the swarm exists; then it draws 4 drones whose drawn positions move and equal the
sim's published states (matched by seq, within 2 mm: the page draws what the sim said);
the agent table fills; its B-spline evaluation equals agent/bspline.py; and a goal set
through the page (token field, click a drone, click a point, "start") brings that drone
there according to the sim's ground truth (within 0.15 m).
"""

from __future__ import annotations

import collections
import os
import secrets
import shutil
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser_helpers import WIDE, chromium_page, needs_chromium

from coordinator.swarm import ROOT, Swarm, free_port
from protocol import keys
from protocol.codec import decode_from_key
from protocol.errors import ProtocolError
from protocol.messages import State, Truth
from protocol.session import open_session

SPEC = "paper-4"
IDS = ["a0", "a1", "a2", "a3"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(300),
    needs_chromium,
]


class Watcher:
    """Our own view of the sim: states by (agent, seq) and the newest Truth."""

    def __init__(self, session: Any, swarm: str) -> None:
        self.swarm = swarm
        self.lock = threading.Lock()
        self.states: dict[str, collections.OrderedDict[int, np.ndarray]] = {
            a: collections.OrderedDict() for a in IDS}
        self.truth: Truth | None = None
        self._subs = [session.declare_subscriber(keys.all_states_key(swarm), self._on_state),
                      session.declare_subscriber(keys.truth_key(swarm), self._on_truth)]

    def _on_state(self, sample: Any) -> None:
        try:
            msg = decode_from_key(str(sample.key_expr), sample.payload.to_bytes(), State,
                                  self.swarm)
        except ProtocolError:
            return
        with self.lock:
            hist = self.states.setdefault(msg.sender, collections.OrderedDict())
            hist[msg.seq] = np.array(msg.position_m)
            while len(hist) > 1000:
                hist.popitem(last=False)

    def _on_truth(self, sample: Any) -> None:
        try:
            self.truth = decode_from_key(str(sample.key_expr), sample.payload.to_bytes(), Truth,
                                         self.swarm)
        except ProtocolError:
            pass

    def state_at(self, agent: str, seq: int) -> np.ndarray | None:
        with self.lock:
            return self.states.get(agent, {}).get(seq)

    def truth_position(self, agent: str) -> np.ndarray:
        t = self.truth
        assert t is not None, "no ground truth from the sim"
        return np.asarray(t.positions_m[list(t.ids).index(agent)])

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def wait_for(page: Any, expr: str, timeout_s: float, what: str) -> Any:
    """Poll a JS expression until truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = page.evaluate(expr)
        if value:
            return value
        page.wait_for_timeout(100)
    pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what} ({expr})")


def drawn(page: Any) -> dict[str, dict[str, Any]]:
    return page.evaluate("JSON.parse(JSON.stringify(window.__swarm.drawn))")


def click_world(page: Any, x: float, y: float) -> None:
    box = page.locator("#top").bounding_box()
    px, py = page.evaluate(f"window.__swarm.topToCanvas({x}, {y})")
    page.mouse.click(box["x"] + px, box["y"] + py)


def test_dashboard_watches_and_steers_a_live_swarm(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    from agent.bspline import SplineBasis

    swarm_id = f"d{uuid.uuid4().hex[:8]}"
    token = secrets.token_urlsafe(12)
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    errors: list[str] = []
    with Swarm(swarm_id, log_dir=tmp_path / "logs") as swarm:
        swarm.start_router()
        swarm.env["SWARM_DASHBOARD_TOKEN"] = token  # environment only, never an argv
        dash = swarm.spawn("dashboard", [
            "-m", "dashboard", "--swarm-id", swarm_id, "--zenoh-connect", swarm.endpoint,
            "--port", str(port), "--report-dir", str(tmp_path)], user="dashboard")
        dash.wait_for_line("dashboard listening", 30.0)
        with open_session(swarm.client_config()) as session, \
                chromium_page(WIDE, errors) as page:
            watcher = Watcher(session, swarm_id)
            try:
                page.goto(url, wait_until="load", timeout=20_000)

                # 1. no swarm yet: the page says so (banner and canvas), but is connected
                wait_for(page, "window.__swarm.frames >= 3", 10, "snapshots over /ws")
                assert page.locator("#banner").is_visible()
                assert page.locator("#banner").inner_text() == "no swarm: waiting for data"

                # 2. the swarm comes up: sim, coordinator, 4 agents
                swarm.start_sim(SPEC)
                swarm.wait_alive("sim", ["sim"], 60.0)
                coord = swarm.start_coordinator(SPEC, tmp_path / "report.json",
                                                ["--quiet", "--wait-timeout", "90"])
                for aid in IDS:
                    swarm.start_agent(aid, SPEC)
                swarm.wait_alive("agent", IDS, 90.0)
                wait_for(page, "window.__swarm.snap && window.__swarm.snap.agents.length === 4 "
                         "&& window.__swarm.snap.agents.every(a => a.plan && a.telemetry "
                         "&& a.mission)", 30, "4 agents with plans, telemetry and missions")
                assert not page.locator("#banner").is_visible()
                coord.wait_for_line("run started", 30.0)

                # 3. drawn positions move, and are the sim's states (same seq, same place)
                wait_for(page, "Object.keys(window.__swarm.drawn).length === 4", 5, "4 drawn")
                # (polled for up to 4 s: the drones start from rest, and on a loaded machine
                # two of four had moved 0.18 m in the first second)
                first = drawn(page)
                for _ in range(8):
                    page.wait_for_timeout(500)
                    second = drawn(page)
                    moved = {a: float(np.linalg.norm(np.subtract(
                        [second[a][c] for c in "xyz"], [first[a][c] for c in "xyz"])))
                        for a in IDS}
                    if sum(m > 0.2 for m in moved.values()) >= 3:
                        break
                assert sum(m > 0.2 for m in moved.values()) >= 3, moved
                checked = 0
                for _ in range(5):
                    for aid, d in drawn(page).items():
                        truth = watcher.state_at(aid, d["seq"])
                        if truth is None:
                            continue
                        err = float(np.linalg.norm(np.array([d["x"], d["y"], d["z"]]) - truth))
                        assert err < 0.002, (aid, err)
                        # and it is drawn where the view maps that position
                        px = page.evaluate(f"window.__swarm.topToCanvas({d['x']}, {d['y']})")
                        assert np.allclose(px, d["top"], atol=0.01)
                        checked += 1
                    page.wait_for_timeout(200)
                assert checked >= 12, f"only {checked} drawn positions matched a sim state"

                # 4. the agent table fills; the page's spline equals agent/bspline.py
                rows = page.locator("#agents tbody tr")
                assert rows.count() == 4
                assert sorted(rows.nth(i).get_attribute("data-id") for i in range(4)) == IDS
                qp = [rows.nth(i).locator("td").nth(4).inner_text() for i in range(4)]
                assert all(float(v) > 0 for v in qp), qp
                # the link column: each agent heard within the last second, no failsafe
                link = [rows.nth(i).locator("td").nth(8).inner_text() for i in range(4)]
                assert all(v.startswith("ok ") and float(v.split()[1]) < 1.0 for v in link), link
                # the battery column: the sim's plant has none, and the page says so
                bat = [rows.nth(i).locator("td").nth(9) for i in range(4)]
                assert [c.inner_text() for c in bat] == ["–"] * 4
                assert {c.get_attribute("title") for c in bat} == {"no battery reported"}
                plan = page.evaluate("window.__swarm.snap.agents[0].plan")
                ctrl = np.array(plan["ctrl_pts_m"])
                basis = SplineBasis(plan["degree"], len(ctrl), plan["horizon_s"])
                for t in np.linspace(0.0, plan["horizon_s"], 7):
                    js = page.evaluate("([c, p, T, t]) => window.__swarm.evalSpline(c, p, T, t)",
                                       [ctrl.tolist(), plan["degree"], plan["horizon_s"], t])
                    py, _, _ = basis.evaluate(ctrl, float(t))
                    assert np.allclose(js, py, atol=1e-9), (t, js, py)
                page.screenshot(path=str(tmp_path / "dashboard-flying.png"))

                # 5. the run ends; the coordinator's report reaches /api/reports
                rc = coord.wait(timeout=60.0)
                assert rc == 0, f"coordinator failed (logs: {swarm.log_dir})"
                live = page.evaluate("fetch('/api/reports').then(r => r.json())")["live"]
                assert live and live[-1]["report"]["success"] is True
                wait_for(page, "window.__swarm.snap.agents.every(a => a.telemetry && "
                         "a.plan && a.plan.status === 'hold')", 10, "agents holding after stop")

                # 6. steer a0 through the page: token, select, click a point, start
                page.fill("#token", token)
                d0 = drawn(page)["a0"]
                box = page.locator("#top").bounding_box()
                page.mouse.click(box["x"] + d0["top"][0], box["y"] + d0["top"][1])
                wait_for(page, "window.__swarm.selected === 'a0'", 3, "a0 selected")
                target = (0.2, 0.4)
                click_world(page, *target)
                post = wait_for(page, "window.__swarm.lastPost", 5, "the goal request")
                assert post["status"] == 200, post
                goal = np.array(post["body"]["goal_m"])
                assert np.allclose(goal[:2], target, atol=0.02) and goal[2] == pytest.approx(1.0)
                page.click("#btn-start")
                wait_for(page, "window.__swarm.lastPost && "
                         "window.__swarm.lastPost.url === '/api/control' && "
                         "window.__swarm.lastPost.status === 200", 5, "start accepted")
                deadline = time.monotonic() + 25.0
                err = np.inf
                while time.monotonic() < deadline:
                    err = float(np.linalg.norm(watcher.truth_position("a0") - goal))
                    if err < 0.15:
                        break
                    page.wait_for_timeout(200)
                assert err < 0.15, f"a0 is {err:.3f} m from the goal set in the page"
                page.wait_for_timeout(1500)  # let it settle and the page catch up
                final = float(np.linalg.norm(watcher.truth_position("a0") - goal))
                assert final < 0.15, final
                d0 = drawn(page)["a0"]
                assert np.linalg.norm(np.array([d0["x"], d0["y"], d0["z"]]) - goal) < 0.15
                for other in IDS[1:]:  # the others stayed where the run left them
                    spec_goal = np.array(page.evaluate(
                        f"window.__swarm.snap.agents.find(a => a.id === '{other}').goal_m"))
                    assert np.linalg.norm(watcher.truth_position(other) - spec_goal) < 0.15
                assert page.evaluate("window.__swarm.snap.agents.find(a => a.id === 'a0')"
                                     ".telemetry.goal_m") == pytest.approx(list(goal), abs=1e-3)
                page.screenshot(path=str(tmp_path / "dashboard.png"))
                print(f"a0 reached the page's goal within {final:.3f} m; "
                      f"frames {page.evaluate('window.__swarm.frames')}")
            finally:
                watcher.close()
    assert errors == [], errors
    # the screenshots stay under tmp_path; the README's picture (a paper-8 run) is refreshed
    # only when asked, so a test run never rewrites the repository
    if os.environ.get("SWARM_UPDATE_SCREENSHOT") == "1":
        shutil.copyfile(tmp_path / "dashboard-flying.png", ROOT / "docs" / "img" / "dashboard.png")
