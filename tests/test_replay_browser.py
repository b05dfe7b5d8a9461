"""`swarm replay` in a real browser: `swarm up` (real processes over Zenoh) records a
four-drone flight; `swarm replay run.mcap` serves it; in Chromium, "jump to closest
approach" shows the report's minimum distance and pair (to within what the drones move
between two truth samples), and scrubbing the timeline shows the truth of that time, as
computed here from the file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser_helpers import chromium_page, needs_chromium
from mcap.reader import make_reader
from swarm_helpers import leftover_pids

from coordinator.swarm import ROOT, free_port
from protocol.codec import decode
from protocol.commandline import EXIT_INTERRUPTED
from protocol.messages import Truth

TOKEN = "replay-browser-token"

pytestmark = [
    pytest.mark.browser, pytest.mark.timeout(420),
    needs_chromium]


def _truths(path: Path) -> list[tuple[float, Truth]]:
    """Each recorded truth with its time [s from the first replayed message]."""
    with open(path, "rb") as f:
        msgs = [(m.log_time, ch.topic, m.data) for _s, ch, m
                in make_reader(f).iter_messages(log_time_order=True)
                if ch.topic.startswith(("/agent/", "/mission/", "/alive/"))
                or ch.topic in ("/truth", "/status", "/report")]
    t0 = msgs[0][0]
    return [((t - t0) / 1e9, decode(bytes(d), Truth)) for t, topic, d in msgs  # type: ignore[misc]
            if topic == "/truth"]


def _closest(truth: Truth) -> tuple[float, list[str], float]:
    """The closest pair's distance [m], ids and relative speed [m/s] (every pair tried)."""
    p, v, ids = truth.positions_m, truth.velocities_m_s, truth.ids
    d, i, j = min((float(np.linalg.norm(p[i] - p[j])), i, j)
                  for i in range(len(ids)) for j in range(i + 1, len(ids)))
    return d, sorted([ids[i], ids[j]]), float(np.linalg.norm(v[i] - v[j]))


#: two drones pass each other 0.2 m apart sideways, two more fly 1.3 m away: one pair comes
#: closest by far (paper-4's symmetry can bring two pairs within a millimetre of the
#: minimum, and the report then names the later one)
SCENARIO = """version = 1
name = "pass"
r_min = 0.3
[bounds]
min = [-1.8, -1.8, 0.0]
max = [1.8, 1.8, 2.0]
[[agents]]
start = [-1.2, 0.1, 1.0]
goal = [1.2, 0.1, 1.0]
[[agents]]
start = [1.2, -0.1, 1.0]
goal = [-1.2, -0.1, 1.0]
[[agents]]
start = [-1.2, 1.4, 1.0]
goal = [1.2, 1.4, 1.0]
[[agents]]
start = [1.2, -1.4, 1.0]
goal = [-1.2, -1.4, 1.0]
"""


def _fly(tmp: Path) -> tuple[dict[str, Any], Path]:
    swarm_id = f"rb{uuid.uuid4().hex[:8]}"
    (tmp / "pass.toml").write_text(SCENARIO)
    done = subprocess.run([sys.executable, "-m", "coordinator.cli", "up",
                           str(tmp / "pass.toml"), "--swarm-id", swarm_id, "--logs",
                           str(tmp / "logs")],
                          cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert leftover_pids(swarm_id) == []
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return json.loads((tmp / "logs" / "report.json").read_text()), tmp / "logs" / "run.mcap"


def _serve(mcap: Path, port: int) -> tuple[subprocess.Popen[str], str]:
    env = {**os.environ, "SWARM_DASHBOARD_TOKEN": TOKEN}
    proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "replay", str(mcap),
                             "--port", str(port), "--speed", "4"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # bounded by the test's timeout
        lines.append(line)
        if line.startswith("dashboard listening on"):
            return proc, line
    raise AssertionError("".join(lines))


def _figures(page: Any) -> dict[str, tuple[float, list[str], str]]:
    """The page's closest approach, so far and now (distance, pair, text), read at once."""
    got = page.evaluate("['closest', 'so-far', 'now'].map(w => { const e = document."
                        "getElementById('replay-' + w); return [w, e.dataset.distance, "
                        "e.dataset.pair, e.textContent]; })")
    return {w: (float(d), p.split(","), text) for w, d, p, text in got}


def test_the_page_jumps_to_the_closest_approach_and_scrubs_the_timeline(
        tmp_path: Path) -> None:
    report, mcap = _fly(tmp_path)
    truths = _truths(mcap)
    t_2, truth_2 = max((x for x in truths if x[0] <= 2.0 + 1e-9), key=lambda x: x[0])
    port = free_port()
    errors: list[str] = []
    proc, line = _serve(mcap, port)
    try:
        base = f"http://127.0.0.1:{port}"
        assert line.startswith(f"dashboard listening on {base}/ (replay of {mcap}")
        with chromium_page(errors=errors) as page:
            page.goto(base + "/", wait_until="load", timeout=20_000)
            page.wait_for_function("window.__swarm.replay && window.__swarm.replay.closest "
                                   "&& !document.getElementById('replay').hidden",
                                   timeout=20_000)
            page.fill("#token", TOKEN)
            page.click("#replay-jump")
            page.wait_for_function("(r => !r.playing && Math.abs(r.t_s - r.closest.t_s) "
                                   "<= 0.0005)(window.__swarm.replay)", timeout=20_000)
            figures = _figures(page)
            t_s, clock = page.evaluate("[window.__swarm.replay.t_s, document."
                                       "getElementById('replay-clock').textContent]")
            page.evaluate("(() => { const r = document.getElementById('replay-time');"
                          " r.value = '2'; r.dispatchEvent(new Event('change')); })()")
            page.wait_for_function("window.__swarm.replay.t_s === 2", timeout=20_000)
            scrubbed = _figures(page)["now"]
            page.wait_for_function(  # the frames show the truth of that time
                "document.getElementById('summary').textContent.includes("
                f"'sim t={truth_2.sim_time_s:.1f} s')", timeout=20_000)
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        rc = proc.wait(timeout=30)
        rest = proc.stdout.read() if proc.stdout is not None else ""
    assert rc == EXIT_INTERRUPTED and "Traceback" not in rest, rest
    assert errors == [], errors
    # the closest approach on the page: the report's, to within one truth sample's motion
    sample = min(truths, key=lambda x: abs(x[0] - t_s))[1]
    d, pair, v_rel = _closest(sample)
    period_s = (truths[-1][0] - truths[0][0]) / (len(truths) - 1)
    now, closest = figures["now"], figures["closest"]
    assert now[:2] == closest[:2] == figures["so-far"][:2] == (round(d, 4), pair)
    assert pair == sorted(report["min_pair"]) == ["a0", "a1"]
    assert report["min_distance_m"] - 1e-4 <= now[0] <= report["min_distance_m"] + \
        v_rel * period_s + 1e-4, (now, report["min_distance_m"], v_rel, period_s)
    assert f"{now[0]:.3f} m ({pair[0]}–{pair[1]})" in now[2]
    print(f"page: closest approach {now[0]} m {pair} at t={t_s} s; report: "
          f"{report['min_distance_m']:.4f} m {report['min_pair']}; allowed above it: "
          f"{v_rel * period_s:.4f} m ({v_rel:.2f} m/s for {period_s * 1e3:.1f} ms)")
    assert clock.startswith("t = ") and float(clock.split()[2]) == pytest.approx(t_s, abs=0.006)
    # scrubbed to 2 s: the newest truth of that time
    d2, pair2, _ = _closest(truth_2)
    assert scrubbed[:2] == (round(d2, 4), pair2) and 1.9 < t_2 <= 2.0
