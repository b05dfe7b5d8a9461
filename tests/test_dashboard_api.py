"""The dashboard's HTTP and WebSocket API with FastAPI's TestClient, on a plain SwarmStore fed
with protocol messages and a recording publisher instead of Zenoh (pure unit tests)."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dashboard.app import SnapshotHub, _Client, create_app
from dashboard.bridge import SwarmStore
from dashboard.settings import DashboardSettings, resolve_token
from protocol import keys
from protocol.messages import (
    Command,
    Control,
    Message,
    Mission,
    Phase,
    Plan,
    PlanStatus,
    RunStatus,
    State,
    Telemetry,
    Truth,
)

SWARM = "t1"
TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BMIN, BMAX = (-1.8, -1.8, 0.0), (1.8, 1.8, 2.0)
BASE = "http://127.0.0.1:8000"  # the dashboard's own address (Host is checked)


class Clock:
    def __init__(self) -> None:
        self.t = 1_700_000_000.0

    def __call__(self) -> float:
        return self.t


class RecordingBridge:
    """The app's bridge interface, recording what would be published."""

    def __init__(self, store: SwarmStore) -> None:
        self.store = store
        self.sent: list[tuple[str, Message]] = []
        self._seq = 0

    def publish(self, key: str, msg: Message) -> None:
        self.sent.append((key, msg))

    def next_seq(self, topic: str) -> int:
        self._seq += 1
        return self._seq


def plan(aid: str, pos: tuple[float, float, float], t: float) -> Plan:
    ctrl = np.repeat(np.array(pos, float)[None], 6, 0) + np.linspace(0, 0.5, 6)[:, None]
    return Plan(sender=aid, seq=1, stamp_ns=round(t * 1e9), ctrl_pts_m=ctrl,
                t0_ns=round(t * 1e9), horizon_s=3.0, degree=3, r_safe_m=0.4, v_max_mps=1.7,
                status=PlanStatus.OK)


def feed(store: SwarmStore, clock: Clock, positions: dict[str, tuple[float, float, float]],
         mission: bool = True) -> None:
    for n, (aid, p) in enumerate(positions.items()):
        store.set_alive("agent", aid, True)
        store.add_state(State(sender=aid, seq=7, stamp_ns=1, position_m=p,
                              velocity_m_s=(0.0, 0.0, 0.0), failsafe=False))
        store.add_plan(plan(aid, p, clock.t))
        store.add_telemetry(Telemetry(
            sender=aid, seq=n, stamp_ns=1, qp_ms=0.2 + n, step_ms=1.0, status="ok",
            slack_max=0.01, conflicts=1, neighbours=2, oldest_plan_age_s=0.1,
            missed_periods=0, invalid_dropped=0, arrived=False, goal_m=(1.0, 1.0, 1.0),
            blocked_by=""))
        if mission:
            store.add_mission(aid, Mission(
                sender="coordinator", seq=1, stamp_ns=1, goal_m=(1.0, 1.0, 1.0),
                start_m=p, r_min_m=0.3, bounds_min_m=BMIN, bounds_max_m=BMAX))
    store.add_truth(Truth(
        sender="sim", seq=3, stamp_ns=1, positions_m=np.array(list(positions.values())),
        velocities_m_s=np.zeros((len(positions), 3)), ids=tuple(positions),
        min_distance_m=0.5, violations=0, failsafe=tuple(False for _ in positions),
        sim_time_s=2.0))
    store.add_status(RunStatus(sender="coordinator", seq=1, stamp_ns=1, phase=Phase.FLYING,
                               alive=len(positions), expected=len(positions), arrived=0,
                               min_distance_m=0.5, elapsed_s=2.0, message=""))


@pytest.fixture
def env(tmp_path: Path) -> dict[str, Any]:
    clock = Clock()
    store = SwarmStore(SWARM, clock=clock, stale_after_s=0.5, forget_after_s=30.0)
    bridge = RecordingBridge(store)
    (tmp_path / "scen").mkdir()
    (tmp_path / "scen" / "swap.toml").write_text(
        'version = 1\nname = "swap"\n[[agents]]\nstart = [-1, 0, 1]\ngoal = [1, 0, 1]\n'
        '[[agents]]\nstart = [1, 0, 1]\ngoal = [-1, 0, 1]\n')
    (tmp_path / "scen" / "broken.toml").write_text('version = 1\nr_min = "wide"\n')
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "run1.json").write_text(json.dumps(
        {"success": True, "arrived": 4, "trajectory_10hz": [[0, 0, 0]] * 100}))
    (tmp_path / "rep" / "junk.json").write_text("{not json")
    settings = DashboardSettings(swarm_id=SWARM, scenario_dir=tmp_path / "scen",
                                 report_dir=tmp_path / "rep", snapshot_hz=20.0)
    app = create_app(settings, TOKEN, bridge)
    with TestClient(app, base_url=BASE) as client:
        yield {"client": client, "store": store, "bridge": bridge, "clock": clock}


# --------------------------------------------------------------------------- read-only
def test_page_and_static_files_are_served_from_the_package(env: dict[str, Any]) -> None:
    c = env["client"]
    r = c.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    for marker in ('id="top"', 'id="side"', 'id="dist"', 'id="agents"', "/static/app.js",
                   "no swarm: waiting for data"):
        assert marker in r.text
    assert "http://" not in r.text and "https://" not in r.text  # nothing from a CDN
    for f in ("app.js", "style.css"):
        assert c.get(f"/static/{f}").status_code == 200
    assert "requestAnimationFrame" in c.get("/static/app.js").text


def test_healthz_and_empty_snapshot(env: dict[str, Any]) -> None:
    c = env["client"]
    assert c.get("/healthz").json() == {"ok": True, "swarm": SWARM, "connected": False,
                                        "agents": 0}
    snap = c.get("/api/snapshot").json()
    assert snap["has_data"] is False and snap["agents"] == [] and snap["alerts"] == []


def test_snapshot_holds_positions_plans_telemetry_and_bounds(env: dict[str, Any]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0), "a1": (1.0, 0.0, 1.0)})
    snap = env["client"].get("/api/snapshot").json()
    assert snap["has_data"] and [a["id"] for a in snap["agents"]] == ["a0", "a1"]
    a0 = snap["agents"][0]
    assert a0["position_m"] == [0.0, 0.0, 1.0] and a0["position_seq"] == 7
    assert a0["status"] == "ok" and a0["alive"] and a0["goal_m"] == [1.0, 1.0, 1.0]
    assert len(a0["plan"]["ctrl_pts_m"]) == 6 and a0["plan"]["degree"] == 3
    assert a0["telemetry"]["qp_ms"] == pytest.approx(0.2)
    assert snap["r_min_m"] == 0.3 and snap["bounds"] == {"min_m": list(BMIN),
                                                          "max_m": list(BMAX)}
    assert snap["min_distance_m"] == pytest.approx(1.0) and snap["closest_pair"] == ["a0", "a1"]
    assert snap["truth"]["min_distance_so_far_m"] == 0.5 and snap["status"]["phase"] == "flying"
    assert snap["alerts"] == []
    r = env["client"].get("/api/agents/a1")
    assert r.status_code == 200 and r.json()["position_m"] == [1.0, 0.0, 1.0]
    r = env["client"].get("/api/agents/nobody")
    assert r.status_code == 404 and "unknown agent 'nobody'" in r.json()["detail"]


def test_alerts_for_too_close_lost_and_stale(env: dict[str, Any]) -> None:
    store, clock = env["store"], env["clock"]
    feed(store, clock, {"a0": (0.0, 0.0, 1.0), "a1": (0.2, 0.0, 1.0), "a2": (1.5, 1.5, 1.0)})
    snap = env["client"].get("/api/snapshot").json()
    assert [(a["kind"], a["agents"]) for a in snap["alerts"]] == [("too_close", ["a0", "a1"])]
    assert snap["alerts"][0]["distance_m"] == pytest.approx(0.2)
    clock.t += 1.0  # no plans for 1 s: stale; a2's token vanishes: lost
    store.set_alive("agent", "a2", False)
    kinds = {(a["kind"], a["agents"][0]) for a in env["client"].get("/api/snapshot").json()[
        "alerts"]}
    assert kinds == {("too_close", "a0"), ("stale", "a0"), ("stale", "a1"), ("lost", "a2")}
    assert env["client"].get("/api/agents/a2").json()["status"] == "lost"
    clock.t += 31.0  # a lost agent not heard from for forget_after_s is forgotten
    assert [a["id"] for a in env["client"].get("/api/snapshot").json()["agents"]] == ["a0", "a1"]


def test_a_drone_the_run_status_names_stuck_is_a_live_alert(env: dict[str, Any]) -> None:
    """The coordinator's status message names the stuck drones (protocol.progress): the
    snapshot's alerts carry each one with its text, while the run flies."""
    from protocol.progress import stuck_status

    store, clock = env["store"], env["clock"]
    feed(store, clock, {"a0": (0.0, 0.0, 1.0), "a1": (1.5, 1.5, 1.0)})
    episode = {"id": "a1", "since_s": 4.2, "goal_distance_m": 0.16,
               "near": [{"id": "a0"}]}
    store.add_status(RunStatus(sender="coordinator", seq=2, stamp_ns=2, phase=Phase.FLYING,
                               alive=2, expected=2, arrived=1, min_distance_m=0.5,
                               elapsed_s=6.0, message=stuck_status([episode])))
    alerts = env["client"].get("/api/snapshot").json()["alerts"]
    stuck = [a for a in alerts if a["kind"] == "stuck"]
    assert [a["agents"] for a in stuck] == [["a1"]]
    assert "since 4.2 s (0.16 m from its goal, near a0)" in stuck[0]["text"]


def test_reports_from_zenoh_and_from_the_report_dir(env: dict[str, Any]) -> None:
    env["store"].add_report({"success": False, "message": "duration ran out",
                             "trajectory_10hz": [[1]]})
    body = env["client"].get("/api/reports").json()
    assert [r["report"] for r in body["live"]] == [{"success": False,
                                                     "message": "duration ran out"}]
    files = {f["name"]: f for f in body["files"]}
    assert files["run1.json"]["report"] == {"success": True, "arrived": 4}
    assert "not a JSON report" in files["junk.json"]["error"]


def test_scenarios_lists_presets_generators_and_toml_files(env: dict[str, Any]) -> None:
    body = env["client"].get("/api/scenarios").json()
    assert {p["name"]: p["agents"] for p in body["presets"]} == {"paper-4": 4, "paper-8": 8}
    assert [g["pattern"] for g in body["generators"]] == ["antipodal:N", "random:N:SEED"]
    files = {f["name"]: f for f in body["files"]}
    assert files["swap.toml"]["agents"] == 2 and files["swap.toml"]["scenario"] == "swap"
    assert "r_min" in files["broken.toml"]["error"]


def test_metrics_are_prometheus_text(env: dict[str, Any]) -> None:
    """/metrics parses with prometheus_client's own parser: seconds, counters with _total,
    the agents' QP times as a histogram."""
    from prometheus_client.parser import text_string_to_metric_families

    store, clock = env["store"], env["clock"]
    feed(store, clock, {"a0": (0.0, 0.0, 1.0), "a1": (1.0, 0.0, 1.0)})
    store.drops.drop("invalid", "test")
    r = env["client"].get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    fams = {f.name: f for f in text_string_to_metric_families(r.text)}
    values = {(smp.name, tuple(sorted(smp.labels.items()))): smp.value
              for f in fams.values() for smp in f.samples}
    assert values[("swarm_agents_alive", ())] == 2
    assert values[("swarm_plan_age_seconds", (("agent", "a0"),))] == 0.0
    assert values[("swarm_agent_last_qp_seconds", (("agent", "a1"),))] == pytest.approx(1.2e-3)
    assert fams["swarm_dashboard_qp_seconds"].type == "histogram"
    assert values[("swarm_dashboard_qp_seconds_bucket", (("agent", "a1"), ("le", "0.001")))] == 0
    assert values[("swarm_dashboard_qp_seconds_bucket", (("agent", "a1"), ("le", "0.002")))] == 1
    assert values[("swarm_dashboard_qp_seconds_count", (("agent", "a0"),))] == 1
    assert values[("swarm_min_distance_meters", ())] == pytest.approx(1.0)
    assert values[("swarm_min_distance_so_far_meters", ())] == 0.5
    assert fams["swarm_violation_steps"].type == "counter"
    assert values[("swarm_violation_steps_total", ())] == 0
    assert values[("swarm_dashboard_dropped_messages_total", (("reason", "invalid"),))] == 1
    assert values[("swarm_dashboard_ws_clients", ())] == 0
    counters = [f for f in fams.values() if f.type == "counter"]
    assert counters and all(smp.name.endswith("_total") for f in counters for smp in f.samples)

# --------------------------------------------------------------------------- control API
CONTROL_CALLS = [
    ("/api/agents/a0/goal", {"goal": [0.5, 0.5, 1.0]}),
    ("/api/control", {"command": "start"}),
    ("/api/scenario", {"scenario": "paper-4"}),
]


@pytest.mark.parametrize(("url", "body"), CONTROL_CALLS)
@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"},
                                     {"Authorization": TOKEN}, {"Authorization": "Basic x"}])
def test_control_endpoints_need_the_token(env: dict[str, Any], url: str, body: dict,
                                          headers: dict[str, str]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0)})
    r = env["client"].post(url, json=body, headers=headers)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert "Authorization: Bearer" in r.json()["detail"]
    assert env["bridge"].sent == []


def test_goal_publishes_a_mission_that_keeps_start_rmin_and_bounds(env: dict[str, Any]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0), "a1": (1.0, 0.0, 1.0)})
    r = env["client"].post("/api/agents/a1/goal", json={"goal": [-0.5, 0.25, 1.5]},
                           headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["goal_m"] == [-0.5, 0.25, 1.5]
    [(key, msg)] = env["bridge"].sent
    assert key == keys.mission_key(SWARM, "a1") == "swarm/t1/mission/a1"
    assert isinstance(msg, Mission) and msg.sender == "dashboard"
    assert msg.goal_m.tolist() == [-0.5, 0.25, 1.5] and msg.start_m.tolist() == [1.0, 0.0, 1.0]
    assert msg.r_min_m == 0.3
    assert msg.bounds_min_m.tolist() == list(BMIN) and msg.bounds_max_m.tolist() == list(BMAX)


@pytest.mark.parametrize("goal", [[2.0, 0.0, 1.0], [0.0, -1.9, 1.0], [0.0, 0.0, 2.5]])
def test_goal_outside_the_bounds_is_422(env: dict[str, Any], goal: list[float]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0)})
    r = env["client"].post("/api/agents/a0/goal", json={"goal": goal}, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["detail"] == (f"goal {goal} is outside the swarm bounds: min [-1.8, -1.8, "
                                  "0.0], max [1.8, 1.8, 2.0] [m]")
    assert env["bridge"].sent == []


@pytest.mark.parametrize("body", [{"goal": [1.0, 2.0]}, {"goal": "here"}, {},
                                  {"goal": [1, 2, 3, 4]}])
def test_malformed_goal_body_is_422(env: dict[str, Any], body: dict) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0)})
    r = env["client"].post("/api/agents/a0/goal", json=body, headers=AUTH)
    assert r.status_code == 422 and env["bridge"].sent == []


def test_goal_for_unknown_agent_is_404_and_without_mission_409(env: dict[str, Any]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0)}, mission=False)
    c = env["client"]
    r = c.post("/api/agents/zz/goal", json={"goal": [0, 0, 1]}, headers=AUTH)
    assert r.status_code == 404 and r.json()["detail"] == "unknown agent 'zz'"
    r = c.post("/api/agents/a0/goal", json={"goal": [0, 0, 1]}, headers=AUTH)
    assert r.status_code == 409 and "no mission seen for agent 'a0'" in r.json()["detail"]
    assert env["bridge"].sent == []


@pytest.mark.parametrize("command", ["start", "stop", "land"])
def test_control_publishes_control(env: dict[str, Any], command: str) -> None:
    r = env["client"].post("/api/control", json={"command": command}, headers=AUTH)
    assert r.status_code == 200 and r.json()["key"] == "swarm/t1/control"
    [(key, msg)] = env["bridge"].sent
    assert key == keys.control_key(SWARM) and isinstance(msg, Control)
    assert msg.command == Command(command) and msg.sender == "dashboard"


def test_control_rejects_unknown_commands(env: dict[str, Any]) -> None:
    r = env["client"].post("/api/control", json={"command": "self-destruct"}, headers=AUTH)
    assert r.status_code == 422 and env["bridge"].sent == []


class FakeRunner:
    """Stands in for the process launcher in these pure API tests (the real one is flown in
    tests/test_dashboard_run.py)."""

    def __init__(self) -> None:
        self.started: list[str] = []
        self.spec = ""
        self.log_path = self.report_path = None

    def running(self) -> bool:
        return bool(self.started)

    def start(self, spec: str) -> int:
        self.started.append(spec)
        self.spec = spec
        return 4242

    def stop(self) -> None:
        pass


def test_scenario_start_launches_one_run_at_a_time(env: dict[str, Any]) -> None:
    c = env["client"]
    runner = FakeRunner()
    c.app.state.runner = runner
    for spec in ("nonsense", "../../etc/x.toml", "missing.toml", "broken.toml"):
        r = c.post("/api/scenario", json={"scenario": spec}, headers=AUTH)
        assert r.status_code == 422, (spec, r.text)
    assert runner.started == []
    r = c.post("/api/scenario", json={"scenario": "paper-4"}, headers=AUTH)
    assert r.status_code == 202 and r.json()["started"] == "paper-4" and r.json()["pid"] == 4242
    r = c.post("/api/scenario", json={"scenario": "paper-8"}, headers=AUTH)
    assert r.status_code == 409 and "still flying" in r.json()["detail"]
    assert runner.started == ["paper-4"]
    # another launcher's swarm alive on the same router and swarm id: refused too
    c.app.state.runner = FakeRunner()
    env["store"].set_alive("agent", "a0", True)
    r = c.post("/api/scenario", json={"scenario": "swap.toml"}, headers=AUTH)
    assert r.status_code == 409 and "already flying" in r.json()["detail"]
    assert env["bridge"].sent == []


# --------------------------------------------------------------------------- websocket
def test_websocket_streams_snapshots_at_the_configured_rate(env: dict[str, Any]) -> None:
    feed(env["store"], env["clock"], {"a0": (0.0, 0.0, 1.0), "a1": (1.0, 0.0, 1.0)})
    with env["client"].websocket_connect("ws://127.0.0.1:8000/ws") as ws:
        first = ws.receive_json()
        t0 = time.monotonic()
        frames = [ws.receive_json() for _ in range(10)]
        dt = time.monotonic() - t0
    assert first["swarm"] == SWARM and [a["id"] for a in first["agents"]] == ["a0", "a1"]
    assert all(f["has_data"] for f in frames)
    assert 0.3 < dt < 1.5, f"10 frames at 20 Hz took {dt:.2f} s"
    from prometheus_client.parser import text_string_to_metric_families

    text = env["client"].get("/metrics").text
    built = {smp.name: smp.value for f in text_string_to_metric_families(text)
             if f.name == "swarm_dashboard_frame_build_seconds" for smp in f.samples}
    assert built["swarm_dashboard_frame_build_seconds_count"] >= 11  # every frame timed
    assert 0.0 < built["swarm_dashboard_frame_build_seconds_sum"] < 11.0



def test_metrics_read_the_frames_snapshot_while_frames_are_built(env: dict[str, Any]) -> None:
    """A scrape while frames are built reads the last frame's snapshot and builds none; with
    no fresh frame (nobody watching) it builds its own."""
    from types import SimpleNamespace

    from dashboard.metrics import DashboardMetrics

    store = env["store"]
    feed(store, env["clock"], {"a0": (0.0, 0.0, 1.0), "a1": (1.0, 0.0, 1.0)})
    frame = store.snapshot()
    calls = {"n": 0}
    real = store.snapshot

    def counted() -> dict[str, Any]:
        calls["n"] += 1
        return real()

    store.snapshot = counted
    hub = SimpleNamespace(fresh_snapshot=lambda: frame, clients=set(), skipped=0)
    assert b"swarm_agents_alive 2.0" in DashboardMetrics(store, lambda: hub).text()
    assert calls["n"] == 0
    hub.fresh_snapshot = lambda: None
    assert b"swarm_agents_alive 2.0" in DashboardMetrics(store, lambda: hub).text()
    assert calls["n"] == 1


def test_a_slow_client_gets_fewer_frames_and_never_queues() -> None:
    """Broadcast at 100 Hz to a client whose sends take 100 ms: it receives about 10 frames
    a second, always the newest, and its mailbox never holds more than one frame."""
    store = SwarmStore(SWARM)

    class SlowSocket:
        def __init__(self) -> None:
            self.got: list[str] = []

        async def send_text(self, text: str) -> None:
            await asyncio.sleep(0.1)
            self.got.append(text)

    async def scenario() -> tuple[int, int, int]:
        hub = SnapshotHub(store, hz=100.0)
        ws = SlowSocket()
        client = hub.register()
        async with asyncio.TaskGroup() as tg:
            b = tg.create_task(hub.broadcast())
            p = tg.create_task(hub.pump(ws, client))  # type: ignore[arg-type]
            await asyncio.sleep(1.0)
            b.cancel()
            hub.unregister(client)
            p.cancel()
        return len(ws.got), client.skipped, hub.frames

    sent, skipped, frames = asyncio.run(scenario())
    assert 6 <= sent <= 11 and frames >= 60
    assert skipped >= frames - sent - 2  # everything not sent was dropped, not queued
    c = _Client()
    c.offer("a")
    c.offer("b")
    assert c.frame == "b" and c.skipped == 1


# --------------------------------------------------------------------------- settings, cli
def test_settings_defaults_env_and_token(monkeypatch: pytest.MonkeyPatch) -> None:
    s = DashboardSettings()
    assert (s.host, s.port, s.swarm_id, s.zenoh_mode) == ("127.0.0.1", 8000, "default",
                                                          "client")
    token, generated = resolve_token(s)
    assert generated and len(token) >= 20 and resolve_token(s)[0] != token
    monkeypatch.setenv("SWARM_DASHBOARD_TOKEN", "from-env")
    monkeypatch.setenv("SWARM_DASHBOARD_PORT", "9001")
    s = DashboardSettings()
    assert resolve_token(s) == ("from-env", False) and s.port == 9001
    assert DashboardSettings(port=1234).port == 1234  # arguments beat the environment
    with pytest.raises(ValueError, match="invalid swarm id"):
        DashboardSettings(swarm_id="a/b")


def test_swarm_cli_has_the_dashboard_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    from coordinator.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["dashboard", "--help"])
    assert exc.value.code == 0
    assert "--zenoh-connect" in capsys.readouterr().out
    assert main(["dashboard", "--swarm-id", "bad/id"]) == 2
    assert "invalid swarm id" in capsys.readouterr().err
