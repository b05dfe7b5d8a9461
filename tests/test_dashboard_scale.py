"""The dashboard stays smooth with 64 drones: a real router and dashboard process, 64 agents'
states and plans published over real Zenoh at the swarm's rates (states 20 Hz, plans 5 Hz;
synthetic motion on circles, generated here, not a planner run), and Debian's Chromium
measuring what the page does: it draws all 64, receives ~10 snapshots per second, renders
each one, and its animation loop keeps at least 30 frames per second."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from browser_helpers import WIDE, chromium_page, needs_chromium
from swarm_helpers import Publishers

from coordinator.swarm import Swarm, free_port
from protocol import keys
from protocol.codec import encode
from protocol.messages import Plan, PlanStatus, State
from protocol.session import declare_stream_publisher

N = 64

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(180),
    needs_chromium,
]


def publish_swarm(pubs: Publishers, swarm: str, stop: threading.Event) -> None:
    """As the sim and the 64 agents would: each key from its publisher's session."""
    ids = [f"a{i}" for i in range(N)]
    state_pubs = [declare_stream_publisher(pubs.for_key(k), k)
                  for k in (keys.state_key(swarm, a) for a in ids)]
    plan_pubs = [declare_stream_publisher(pubs.for_key(k), k)
                 for k in (keys.plan_key(swarm, a) for a in ids)]
    t0 = time.time()
    k = 0
    while not stop.is_set() and k < 20 * 120:  # bounded: at most 2 minutes at 20 Hz
        now = time.time()
        for i, a in enumerate(ids):
            ang = 2 * math.pi * i / N + 0.3 * (now - t0)
            r = 2.0 + 0.5 * (i % 2)
            p = np.array([r * math.cos(ang), r * math.sin(ang), 0.7 + 0.6 * (i % 2)])
            v = 0.3 * r * np.array([-math.sin(ang), math.cos(ang), 0.0])
            state_pubs[i].put(encode(State(sender=a, seq=k, stamp_ns=int(now * 1e9),
                                           position_m=p, velocity_m_s=v, failsafe=False)))
            if k % 4 == 0:
                ctrl = p[None, :] + np.linspace(0, 3, 6)[:, None] * v[None, :] * 0.5
                plan_pubs[i].put(encode(Plan(
                    sender=a, seq=k, stamp_ns=int(now * 1e9), ctrl_pts_m=ctrl,
                    t0_ns=int(now * 1e9), horizon_s=3.0, degree=3, r_safe_m=0.4,
                    v_max_mps=1.73, status=PlanStatus.OK)))
        k += 1
        stop.wait(max(0.0, t0 + k / 20.0 - time.time()))
    for pub in state_pubs + plan_pubs:
        pub.undeclare()


def test_dashboard_draws_64_drones_smoothly(tmp_path: Path) -> None:
    stop = threading.Event()
    with Swarm(swarm_id="scale64", log_dir=tmp_path) as swarm:
        swarm.start_router()
        port = free_port()
        swarm.start_dashboard(port)
        publishers = Publishers(swarm)
        pub = threading.Thread(target=publish_swarm, args=(publishers, swarm.swarm_id, stop),
                               daemon=True)
        pub.start()
        try:
            errors: list[str] = []
            with chromium_page(WIDE, errors) as page:
                page.goto(f"http://127.0.0.1:{port}/")
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    if page.evaluate("Object.keys(window.__swarm.drawn).length") >= N:
                        break
                    page.wait_for_timeout(200)
                assert page.evaluate("Object.keys(window.__swarm.drawn).length") == N
                # count animation frames, snapshots and renders over 4 s
                page.evaluate("""() => { window.__raf = 0;
                    const tick = () => { window.__raf++; requestAnimationFrame(tick); };
                    requestAnimationFrame(tick); }""")
                f0, r0 = page.evaluate("[window.__swarm.frames, window.__swarm.renders]")
                page.wait_for_timeout(4000)
                f1, r1, raf = page.evaluate(
                    "[window.__swarm.frames, window.__swarm.renders, window.__raf]")
                page.screenshot(path=str(tmp_path / "dashboard-64.png"))
        finally:
            stop.set()
            pub.join(10)
            publishers.close()
    snapshots, renders, fps = (f1 - f0) / 4.0, (r1 - r0) / 4.0, raf / 4.0
    print(f"64 drones: {snapshots:.1f} snapshots/s, {renders:.1f} renders/s, {fps:.0f} fps")
    assert not errors, errors
    assert snapshots >= 7.0, snapshots  # the ~10 Hz stream keeps up
    assert renders >= 0.9 * snapshots, (renders, snapshots)  # every snapshot is drawn
    assert fps >= 30.0, fps  # the page stays smooth
