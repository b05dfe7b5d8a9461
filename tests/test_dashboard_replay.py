"""The dashboard replaying a recording: the replay clock (play, pause, speed, seek, the end),
the closest approach from the recorded truth against a direct computation over every pair,
the replay source feeding the store through the live path (seek forward and back), the
/api/replay endpoints (token, JSON 4xx for bad values, the steering endpoints refused), and
`swarm replay` on files it cannot replay (one error line naming the file, exit 2). The
recordings are written by the project's recorder (:class:`coordinator.recorder.Recorder`)
from protocol messages (pure unit tests: no processes, no Zenoh)."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from coordinator.recorder import Recorder
from coordinator.swarm import ROOT
from dashboard.app import create_app
from dashboard.bridge import SwarmStore
from dashboard.recording import RecordingError, load
from dashboard.replay import ReplayClock, ReplaySource
from dashboard.settings import DashboardSettings
from protocol import keys
from protocol.codec import encode
from protocol.commandline import EXIT_REFUSED
from protocol.messages import Mission, Plan, PlanStatus, State, Truth
from protocol.scenario import resolve_scenario

SWARM = "rp1"
TOKEN = "replay-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8000"
T0_NS = 1_800_000_000_000_000_000  # the recording's first message [ns]
IDS = ("a0", "a1", "a2", "a3")
LATE = "a3"  # its states start at LATE_S only
LATE_S = 5.0
GONE = "a1"  # its liveliness token vanishes at GONE_S
GONE_S = 8.5
DURATION_S = 10.0
TRUTH_HZ = 20.0


class Wall:
    """A hand-moved monotonic clock [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def positions(t: float) -> np.ndarray:
    """Four drones on circles of different phases and rates inside paper-4's volume [m]."""
    ph = np.array([0.0, 1.7, 3.1, 4.4]) + t * np.array([0.9, -0.7, 0.5, -1.1])
    r = np.array([1.2, 1.0, 0.8, 0.6])
    return np.stack([r * np.cos(ph), r * np.sin(ph), 1.0 + 0.2 * np.sin(ph)], axis=1)


def _truth(k: int, t: float) -> Truth:
    p = positions(t)
    return Truth(sender="sim", seq=k + 1, stamp_ns=T0_NS + round(t * 1e9), positions_m=p,
                 velocities_m_s=np.zeros((4, 3)), ids=IDS, min_distance_m=1.0, violations=0,
                 failsafe=(False,) * 4, sim_time_s=t)


def write_recording(path: Path, truth: bool = True) -> Path:
    """A recording of paper-4's agents over DURATION_S: a mission each at the start, truth
    at TRUTH_HZ, each agent's state (from LATE_S for LATE) and a plan every 0.2 s; each
    agent's liveliness token from its first state on, GONE's vanishing at GONE_S."""
    scenario = resolve_scenario("paper-4")
    rec = Recorder(path, SWARM, scenario, scenario.to_toml())
    for aid in IDS:
        t_ns = T0_NS + round((LATE_S if aid == LATE else 0.0) * 1e9)
        rec.record_alive(keys.alive_key(SWARM, keys.Role.AGENT, aid), True, t_ns)
    rec.record_alive(keys.alive_key(SWARM, keys.Role.AGENT, GONE), False,
                     T0_NS + round(GONE_S * 1e9))
    for a in scenario.agents:
        rec.record(keys.mission_key(SWARM, a.id), encode(Mission(
            sender="coordinator", seq=1, stamp_ns=T0_NS, goal_m=a.goal, start_m=a.start,
            r_min_m=scenario.r_min, bounds_min_m=scenario.bounds_min,
            bounds_max_m=scenario.bounds_max)), T0_NS)
    prefix = keys.swarm_prefix(SWARM)
    for k in range(int(DURATION_S * TRUTH_HZ) + 1):
        t = k / TRUTH_HZ
        t_ns = T0_NS + round(t * 1e9)
        if truth:
            rec.record(keys.truth_key(SWARM), encode(_truth(k, t)), t_ns)
        for i, aid in enumerate(IDS):
            if aid == LATE and t < LATE_S:
                continue
            rec.record(f"{prefix}/agent/{aid}/state", encode(State(
                sender=aid, seq=k + 1, stamp_ns=t_ns, position_m=positions(t)[i],
                velocity_m_s=np.zeros(3), failsafe=False)), t_ns)
            if k % 4 == 0:
                ctrl = np.repeat(positions(t)[i][None], 6, 0)
                rec.record(f"{prefix}/agent/{aid}/plan", encode(Plan(
                    sender=aid, seq=k + 1, stamp_ns=t_ns, ctrl_pts_m=ctrl, t0_ns=t_ns,
                    horizon_s=3.0, degree=3, r_safe_m=0.4, v_max_mps=1.7,
                    status=PlanStatus.OK)), t_ns)
    return rec.finish()


def direct_closest(t: float) -> tuple[float, tuple[str, str]]:
    """Every pair's distance at time ``t``, the smallest and its pair (no numpy tricks)."""
    p = positions(t)
    best = min((math.dist(p[i], p[j]), (IDS[i], IDS[j]))
               for i, j in itertools.combinations(range(4), 2))
    return best


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_recording(tmp_path_factory.mktemp("replay") / "run.mcap")


# --------------------------------------------------------------------------- clock
def test_the_clock_plays_at_its_speed_pauses_seeks_and_stops_at_the_end() -> None:
    wall = Wall()
    c = ReplayClock(10.0, speed=2.0, wall=wall)
    wall.t += 1.5
    assert c.now() == pytest.approx(3.0)
    c.play(False)
    wall.t += 5.0
    assert c.now() == pytest.approx(3.0) and not c.playing
    c.seek(7.25)
    assert c.now() == pytest.approx(7.25)
    c.set_speed(0.5)
    c.play(True)
    wall.t += 2.0
    assert c.now() == pytest.approx(8.25)
    wall.t += 100.0
    assert c.now() == pytest.approx(10.0) and not c.playing  # held at the end
    c.play(True)  # from the start again
    wall.t += 1.0
    assert c.now() == pytest.approx(0.5) and c.playing
    c.seek(-3.0)
    assert c.now() == 0.0
    c.seek(99.0)
    assert c.now() == 10.0
    for bad in (0.0, -1.0, 1000.0, float("nan")):
        with pytest.raises(ValueError):
            c.set_speed(bad)
    assert c.speed == 0.5


# --------------------------------------------------------------------------- closest approach
def test_the_closest_approach_from_the_truth_matches_every_pair_directly(
        recording: Path) -> None:
    data = load(recording)
    a = data.approach
    assert data.swarm == SWARM and data.invalid_truth == 0
    assert len(a.d_m) == int(DURATION_S * TRUTH_HZ) + 1
    times = np.arange(len(a.d_m)) / TRUTH_HZ
    direct = [direct_closest(t) for t in times]
    for k in range(0, len(times), 7):  # now, at sample times and between them
        for dt in (0.0, 0.3 / TRUTH_HZ):
            d, pair = direct[k]
            now = a.now(times[k] + dt)
            assert now is not None and now["pair"] == list(pair)
            assert now["distance_m"] == pytest.approx(d, abs=5e-5)
            d_far, k_far = min((direct[j][0], j) for j in range(k + 1))
            so_far = a.so_far(times[k] + dt)
            assert so_far is not None and so_far["distance_m"] == pytest.approx(d_far, abs=5e-5)
            assert so_far["pair"] == list(direct[k_far][1])
            assert so_far["t_s"] == pytest.approx(times[k_far], abs=1e-6)
    d_min, k_min = min((d, j) for j, (d, _p) in enumerate(direct))
    closest = a.closest()
    assert closest is not None and closest["distance_m"] == pytest.approx(d_min, abs=5e-5)
    assert closest["pair"] == list(direct[k_min][1])
    assert closest["t_s"] == pytest.approx(times[k_min], abs=1e-6)
    assert a.now(-0.01) is None and a.so_far(-0.01) is None  # before the first sample


# --------------------------------------------------------------------------- source
def _agent(snap: dict[str, Any], aid: str) -> dict[str, Any] | None:
    return next((a for a in snap["agents"] if a["id"] == aid), None)


def test_the_source_feeds_the_store_at_the_clock_s_time_forward_and_back(
        recording: Path) -> None:
    data = load(recording)
    wall = Wall()
    clock = ReplayClock(data.duration_s, playing=False, wall=wall)
    src = ReplaySource(data, clock)
    clock.seek(7.1)
    src.sync()
    snap = src.store.snapshot()
    assert snap["now_ns"] == T0_NS + 7_100_000_000  # the store's clock is the recording's
    assert snap["truth"]["sim_time_s"] == pytest.approx(7.1)
    a0 = _agent(snap, "a0")
    assert a0 is not None and a0["position_m"] == pytest.approx(positions(7.1)[0], abs=1e-4)
    assert a0["plan"]["age_s"] == pytest.approx(0.1, abs=1e-6)  # plans at 0, 0.2, ... 7.0 s
    late = _agent(snap, LATE)
    assert late is not None and late["plan"] is not None and late["position_source"] == "state"
    assert src.store.drops.as_dict() == {}  # every message passed the live checks
    assert [_agent(snap, a)["alive"] for a in IDS] == [True] * 4  # type: ignore[index]
    clock.seek(2.0)  # back: the late agent has its mission, and no state, plan or token yet
    src.sync()
    snap = src.store.snapshot()
    late = _agent(snap, LATE)
    assert late is not None and late["plan"] is None and late["position_source"] == "truth"
    assert not late["alive"] and _agent(snap, GONE)["alive"]  # type: ignore[index]
    assert late["mission"] is not None and snap["truth"]["sim_time_s"] == pytest.approx(2.0)
    clock.set_speed(4.0)
    clock.play(True)
    wall.t += 0.5  # 2 s of the recording in one period: the newest of each key
    fed = src.fed
    assert src.sync() == pytest.approx(4.0)
    assert src.fed - fed == 1 + 3 + 3  # the truth, 3 agents' states and plans
    snap = src.store.snapshot()
    assert snap["truth"]["sim_time_s"] == pytest.approx(4.0)
    a0 = _agent(snap, "a0")
    assert a0 is not None and a0["position_m"] == pytest.approx(positions(4.0)[0], abs=1e-4)
    assert a0["plan"]["age_s"] == 0.0 and _agent(snap, LATE)["plan"] is None  # type: ignore[index]
    wall.t += 0.05  # one period: 0.2 s of the recording
    fed = src.fed
    assert src.sync() == pytest.approx(4.2)
    assert src.fed - fed == 1 + 3 + 3
    status = src.status()
    d, pair = direct_closest(4.2)
    assert status["now"]["distance_m"] == pytest.approx(d, abs=5e-5)
    assert status["now"]["pair"] == list(pair) and status["playing"]
    clock.seek(GONE_S + 0.5)  # past the vanishing of GONE's token
    src.sync()
    snap = src.store.snapshot()
    alive = [_agent(snap, a)["alive"] for a in IDS]  # type: ignore[index]
    assert alive == [a != GONE for a in IDS]


# --------------------------------------------------------------------------- API
@pytest.fixture
def client(recording: Path) -> Any:
    data = load(recording)
    src = ReplaySource(data, ReplayClock(data.duration_s, playing=False))
    app = create_app(DashboardSettings(swarm_id=SWARM), TOKEN, src)
    with TestClient(app, base_url=BASE) as c:
        yield c


def test_the_replay_api_seeks_pauses_and_sets_the_speed(client: TestClient) -> None:
    r = client.get("/api/replay").json()
    assert r["t_s"] == 0.0 and r["duration_s"] == pytest.approx(DURATION_S)
    closest = r["closest"]
    r = client.post("/api/replay", json={"t": closest["t_s"], "speed": 5}, headers=AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["now"] == closest and body["so_far"] == closest and body["speed"] == 5.0
    snap = client.get("/api/snapshot").json()
    assert snap["truth"]["sim_time_s"] == pytest.approx(closest["t_s"], abs=1e-6)
    body = client.post("/api/replay", json={"playing": True}, headers=AUTH).json()
    assert body["playing"] is True
    t = closest["t_s"] / 2
    body = client.post("/api/replay", json={"t": t, "playing": False}, headers=AUTH).json()
    assert body["t_s"] == round(t, 3) and body["now"]["t_s"] <= t  # paused exactly there
    assert client.get("/api/replay").json()["t_s"] == round(t, 3)


@pytest.mark.parametrize("body", [
    {}, {"t": -1}, {"t": 10.5}, {"t": "soon"}, {"speed": 0}, {"speed": 1e9},
    {"speed": "fast"}, {"playing": "maybe"}, {"t": 1, "extra": 2}, [1, 2]])
def test_bad_replay_requests_get_a_json_4xx(client: TestClient, body: Any) -> None:
    r = client.post("/api/replay", json=body, headers=AUTH)
    assert r.status_code == 422 and "detail" in r.json()


@pytest.mark.parametrize("text", ['{"t": NaN}', '{"speed": Infinity}', "not json"])
def test_non_numbers_in_a_replay_request_get_a_json_4xx(client: TestClient, text: str) -> None:
    r = client.post("/api/replay", content=text, headers={**AUTH,
                                                          "Content-Type": "application/json"})
    assert r.status_code == 422 and "detail" in r.json()


def test_the_replay_api_is_guarded_and_steering_is_refused(client: TestClient) -> None:
    assert client.post("/api/replay", json={"t": 1}).status_code == 401
    assert client.post("/api/replay", json={"t": 1},
                       headers={"Authorization": "Bearer wrong"}).status_code == 401
    r = client.post("/api/replay", json={"t": 1}, headers={**AUTH, "Origin": "http://evil.example"})
    assert r.status_code == 403
    assert client.post("/api/control", json={"command": "land"}, headers=AUTH).status_code == 503
    assert client.post("/api/scenario", json={"scenario": "paper-4"},
                       headers=AUTH).status_code == 409
    page = client.get("/").text
    for marker in ('id="replay-time"', 'id="replay-jump"', 'id="replay-speed"',
                   "/static/replay.js"):
        assert marker in page


class _LiveBridge:
    """A live dashboard's bridge interface (nothing is published in these tests)."""

    def __init__(self) -> None:
        self.store = SwarmStore(SWARM)

    def publish(self, key: str, msg: Any) -> None:
        raise AssertionError("nothing is published here")

    def next_seq(self, topic: str) -> int:
        return 1


def test_a_live_dashboard_has_no_replay_and_speed_needs_a_recording(
        capsys: pytest.CaptureFixture[str]) -> None:
    app = create_app(DashboardSettings(swarm_id=SWARM), TOKEN, _LiveBridge())
    with TestClient(app, base_url=BASE) as c:
        r = c.get("/api/replay")
        assert r.status_code == 200 and r.json() is None
        assert c.post("/api/replay", json={"t": 1}, headers=AUTH).status_code == 405
    from dashboard.__main__ import main

    assert main(["--speed", "2", "--port", "0"]) == EXIT_REFUSED
    errors = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert errors == ["swarm dashboard: error: --speed: only with --replay"]


# --------------------------------------------------------------------------- bad files
def _replay(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "coordinator.cli", "replay", str(path),
                           "--port", "0"], capture_output=True, text=True, cwd=ROOT,
                          timeout=60)


def test_files_that_cannot_be_replayed_give_one_line_and_exit_2(
        recording: Path, tmp_path: Path) -> None:
    (tmp_path / "text.mcap").write_text("hello, not a recording\n")
    (tmp_path / "cut.mcap").write_bytes(recording.read_bytes()[:20_000])
    write_recording(tmp_path / "notruth.mcap", truth=False)
    cases = {tmp_path / "missing.mcap": "cannot read",
             tmp_path / "text.mcap": "not an MCAP file",
             tmp_path / "cut.mcap": "truncated or damaged MCAP file",
             tmp_path / "notruth.mcap": "no ground truth"}
    for path, why in cases.items():
        with pytest.raises(RecordingError, match=why):
            load(path)
        done = _replay(path)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == EXIT_REFUSED, done.stderr
        assert len(lines) == 1 and lines[0].startswith(f"swarm replay: error: {path}: "), lines
        assert why in lines[0] and "Traceback" not in done.stderr
        assert "listening" not in done.stdout


def test_a_token_on_the_command_line_is_refused(recording: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from coordinator.replay import main

    assert main([str(recording), "--token", "visible-to-ps", "--port", "0"]) == EXIT_REFUSED
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if "error" in ln]
    assert len(errors) == 1 and errors[0].startswith(
        "swarm replay: error: --token: a token on the command line")
    assert "visible-to-ps" not in err
