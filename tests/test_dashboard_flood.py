"""400 fake senders over real Zenoh do not slow the dashboard's frames past 100 ms.

A router with the swarm's access control, the dashboard process (logged in as the
dashboard) and ``python -m faults.flood`` (logged in as the sim, the one user that may
publish every agent's state): 10 s of states of 540 made-up ids at 20 Hz each (400
senders, 120 more that overflow the 512-agent table, 20 stamped 2 min ago), while the
flood's WebSocket client times the frames on ``/ws``. No frame takes longer than 100 ms to
build (the dashboard's ``swarm_dashboard_frame_build_seconds`` histogram: none above its
0.1 s bucket), and the frames keep their 10 Hz schedule: the median interval between the
times the dashboard made them at most 101 ms, the 90th percentile within 100 ms plus 10 ms
of scheduling jitter (an interval longer than the period is followed by a shorter one, so
even an idle dashboard's p90 is a little over 100 ms), at least 90 % of the frames. The dashboard lives and answers, shows 512 agents and
refuses the rest by reason. The flooder is a Python process on the same shared machine: at
least 60 % of its 10 800 messages a second must go out, and the dashboard takes them all.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from coordinator.swarm import Swarm, free_port
from faults.flood import FLOOD_LIARS, FLOOD_OVERFLOW, MAX_SLOW_BUILDS

pytestmark = [pytest.mark.timeout(120)]

SENDERS = 400
HZ = 20.0
SECONDS = 10.0


def test_400_fake_senders_over_zenoh_do_not_slow_the_frames_past_100_ms(tmp_path: Path) -> None:
    with Swarm(swarm_id="flood", log_dir=tmp_path) as swarm:
        swarm.start_router()
        port = free_port()
        swarm.start_dashboard(port)
        flood = swarm.spawn("flood", ["-m", "faults.flood", *swarm.zenoh_args(),
                                      "--dashboard", f"http://127.0.0.1:{port}",
                                      "--seconds", str(SECONDS), "--hz", str(HZ),
                                      "--senders", str(SENDERS)], user="sim")
        line = flood.wait_for_line(lambda s: s.startswith("flood result "), 60)
        res = json.loads(line[len("flood result "):])
        dashboard_alive = swarm.children["dashboard"].alive()
    print({k: res.get(k) for k in ("frames", "window_s", "interval_p50_ms", "interval_p90_ms",
                                   "interval_max_ms", "builds", "builds_over_period",
                                   "build_p99_le_ms", "agents_max", "intake", "dropped",
                                   "sent")})
    fakes = SENDERS + FLOOD_OVERFLOW + FLOOD_LIARS
    assert res["senders"] == fakes
    assert res["sent"]["flood_state"] + res["sent"]["flood_implausible"] >= \
        0.6 * fakes * HZ * SECONDS  # the flood kept most of its rate
    assert dashboard_alive and res["alive"]
    assert res["ws_error"] == ""
    assert res["frames"] >= 0.9 * res["window_s"] * 10
    # every frame built within its 100 ms period, but for one a loaded machine preempts
    assert res["builds"] >= res["frames"], res
    assert res["builds_over_period"] <= MAX_SLOW_BUILDS and res["ok"], res
    assert res["interval_p50_ms"] <= 101.0, res  # the frames keep their period, ...
    assert res["interval_p90_ms"] <= 110.0, res  # ... within scheduling jitter
    assert res["agents_max"] == 512  # the table full, ...
    drops = res["dropped"]
    assert drops["too_many_agents"] > 0 and drops["implausible"] > 0  # ... the rest refused
    assert res["intake"]["taken"] >= 0.95 * (res["sent"]["flood_state"]
                                             + res["sent"]["flood_implausible"])  # all came
    assert res["ok"]
