"""400 fake senders over real Zenoh do not slow the dashboard's frames past 100 ms.

A router with the swarm's access control, the dashboard process (logged in as the
dashboard) and ``python -m faults.flood`` (logged in as the sim, the one user that may
publish every agent's state): 10 s of states of 540 made-up ids at 20 Hz each (400 senders,
120 more that overflow the 512-agent table, 20 stamped 2 min ago), 10 800 messages a
second, while the flood's WebSocket client times the frames on ``/ws``. The frames keep
their 10 Hz schedule (the 90th percentile of the intervals between the times the dashboard
made them within 100 ms plus 10 ms of scheduling jitter; at least 90 % of the frames), the
dashboard lives and answers, it shows 512 agents and refuses the rest by reason."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from coordinator.swarm import Swarm, free_port
from faults.flood import FLOOD_LIARS, FLOOD_OVERFLOW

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
                                   "interval_max_ms", "agents_max", "intake", "dropped",
                                   "sent")})
    fakes = SENDERS + FLOOD_OVERFLOW + FLOOD_LIARS
    assert res["senders"] == fakes
    assert res["sent"]["flood_state"] + res["sent"]["flood_implausible"] >= \
        0.8 * fakes * HZ * SECONDS  # the flood kept its rate
    assert dashboard_alive and res["alive"]
    assert res["ws_error"] == ""
    assert res["frames"] >= 0.9 * res["window_s"] * 10
    assert res["interval_p90_ms"] <= 110.0, res
    assert res["agents_max"] == 512  # the table full, ...
    drops = res["dropped"]
    assert drops["too_many_agents"] > 0 and drops["implausible"] > 0  # ... the rest refused
    assert res["intake"]["taken"] >= 0.8 * fakes * HZ * SECONDS
    assert res["ok"]
