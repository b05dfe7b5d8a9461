"""The dashboard hardened: POST /api/scenario takes only presets, generators with N <= 256
and names of files in its scenario directory (never a path, never echoing a file); deep,
huge or odd files in its folders are listed with a reason instead of breaking an endpoint;
every request and the WebSocket check Origin and Host; the token is never on a command
line nor printed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

import dashboard.folders
import protocol.scenario
from dashboard.app import create_app
from dashboard.bridge import SwarmStore
from dashboard.folders import MAX_REPORT_BYTES, MAX_SCENARIO_BYTES, ScenarioListing
from dashboard.guard import WS_POLICY_CLOSE
from dashboard.settings import DashboardSettings, resolve_token
from protocol.errors import ConfigError

TOKEN = "hardening-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8000"
SECRET = "hunter2-do-not-echo"
DEEP = 5000


class Bridge:
    def __init__(self, store: SwarmStore) -> None:
        self.store = store
        self.sent: list[Any] = []

    def publish(self, key: str, msg: Any) -> None:
        self.sent.append((key, msg))

    def next_seq(self, topic: str) -> int:
        return 1


class Runner:
    def __init__(self) -> None:
        self.started: list[str] = []
        self.spec = ""
        self.log_path = self.report_path = None

    def running(self) -> bool:
        return False

    def start(self, spec: str) -> int:
        self.started.append(spec)
        return 1

    def stop(self) -> None:
        pass


@pytest.fixture
def env(tmp_path: Path) -> Any:
    scen, rep = tmp_path / "scen", tmp_path / "rep"
    scen.mkdir()
    rep.mkdir()
    (scen / "swap.toml").write_text(
        'version = 1\nname = "swap"\n[[agents]]\nstart = [-1, 0, 1]\ngoal = [1, 0, 1]\n'
        '[[agents]]\nstart = [1, 0, 1]\ngoal = [-1, 0, 1]\n')
    (scen / "secret.toml").write_text(f'API_KEY = "{SECRET}"\n')
    (scen / "deep.toml").write_text("a = " + "[" * DEEP + "]" * DEEP + "\n")
    (scen / "table.toml").write_text("a = " + "{b = " * DEEP + "1" + "}" * DEEP + "\n")
    (scen / "huge.toml").write_text("# " + "x" * MAX_SCENARIO_BYTES + "\n")
    (scen / "value.toml").write_text(f'version = 1\nname = "{SECRET}"\nr_min = "{SECRET}"\n')
    os.mkfifo(scen / "fifo.toml")  # reading it would block forever
    (tmp_path / "outside.toml").write_text(f'token = "{SECRET}"\n')
    (rep / "good.json").write_text(json.dumps({"success": True, "arrived": 2}))
    (rep / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (rep / "nested.json").write_text(json.dumps({"a": "[" * 40 + "1" + "]" * 40})
                                     .replace('"[', "[").replace(']"', "]"))  # 41 deep
    with (rep / "huge.json").open("wb") as f:
        f.truncate(MAX_REPORT_BYTES + 1)
    os.mkfifo(rep / "fifo.json")
    settings = DashboardSettings(swarm_id="hard", scenario_dir=scen, report_dir=rep,
                                 allowed_origins="https://ops.example")
    store = SwarmStore("hard")
    app = create_app(settings, TOKEN, Bridge(store))
    with TestClient(app, base_url=BASE) as client:
        client.app.state.runner = Runner()
        yield client, store, tmp_path


def _post(client: TestClient, spec: str) -> Any:
    return client.post("/api/scenario", json={"scenario": spec}, headers=AUTH)


@pytest.mark.parametrize("spec", [
    "/etc/passwd", "/etc/hostname", "OUTSIDE", "../outside.toml", "./swap.toml",
    "scen/swap.toml", "secret.toml", "value.toml", "deep.toml", "table.toml", "huge.toml",
    "fifo.toml", "missing.toml", "antipodal:257", "antipodal:99999999", "random:300:1",
    "random:4:99999999999", "antipodal:1", "paper-4; rm -rf /"])
def test_scenario_requests_other_than_presets_generators_and_names_are_422(
        env: Any, spec: str) -> None:
    client, _, tmp_path = env
    spec = spec.replace("OUTSIDE", str(tmp_path / "outside.toml"))
    t0 = time.monotonic()
    r = _post(client, spec)
    took = time.monotonic() - t0
    assert r.status_code == 422 and r.headers["content-type"] == "application/json"
    assert SECRET not in r.text and "API_KEY" not in r.text and "root:" not in r.text
    assert took < 10.0, f"{spec}: answered after {took:.1f} s"
    assert client.app.state.runner.started == []


def test_presets_generators_up_to_256_and_named_files_start(env: Any) -> None:
    client, _, tmp_path = env
    for spec in ("paper-4", "antipodal:256", "random:12:7", "swap.toml"):
        r = _post(client, spec)
        assert r.status_code == 202, (spec, r.text)
        assert r.json()["started"] == spec
    started = client.app.state.runner.started
    assert started == ["paper-4", "antipodal:256", "random:12:7",
                       str(tmp_path / "scen" / "swap.toml")]


def test_a_run_that_cannot_write_its_report_is_503(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    settings = DashboardSettings(swarm_id="hard", report_dir=blocker / "reports")
    app = create_app(settings, TOKEN, Bridge(SwarmStore("hard")))
    with TestClient(app, base_url=BASE) as client:
        r = _post(client, "paper-4")
    assert r.status_code == 503 and r.headers["content-type"] == "application/json"
    assert r.json()["detail"].startswith(f"cannot start the run: report path {blocker}")


def test_odd_scenario_files_are_listed_with_a_reason(env: Any) -> None:
    client, _, _ = env
    r = client.get("/api/scenarios")
    assert r.status_code == 200 and SECRET not in r.text
    files = {f["name"]: f for f in r.json()["files"]}
    assert files["swap.toml"]["agents"] == 2
    assert files["deep.toml"]["error"] == "deep.toml: nested too deeply to parse"
    assert files["table.toml"]["error"] == "table.toml: nested too deeply to parse"
    assert files["huge.toml"]["error"] == f"huge.toml: larger than {MAX_SCENARIO_BYTES} bytes"
    assert files["fifo.toml"]["error"] == "fifo.toml: not a regular file"
    assert files["secret.toml"]["error"].startswith("secret.toml: unknown key (known: ")
    assert files["value.toml"]["error"] == "value.toml: r_min: expected a finite number"
    assert [g["max_n"] for g in r.json()["generators"]] == [256, 256]


def _count_calls(monkeypatch: pytest.MonkeyPatch, calls: dict[str, int]) -> None:
    """Count the scenario folder's file reads and scenario parses (presets included)."""
    def counted(name: str, fn: Any) -> Any:
        def wrapper(*a: Any, **kw: Any) -> Any:
            calls[name] += 1
            return fn(*a, **kw)
        return wrapper
    monkeypatch.setattr(dashboard.folders, "read_bounded",
                        counted("read", dashboard.folders.read_bounded))
    parse = counted("parse", protocol.scenario.parse_scenario)
    monkeypatch.setattr(dashboard.folders, "parse_scenario", parse)
    monkeypatch.setattr(protocol.scenario, "parse_scenario", parse)


def test_the_scenario_listing_reads_a_file_again_only_once_it_changed(
        env: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    client, _, tmp_path = env
    calls = {"read": 0, "parse": 0}
    _count_calls(monkeypatch, calls)
    first = client.get("/api/scenarios").json()
    assert len(first["files"]) == 7
    assert calls == {"read": 7, "parse": 3}  # swap, secret and value are TOML tables
    calls.update(read=0, parse=0)
    assert client.get("/api/scenarios").json() == first
    assert calls == {"read": 0, "parse": 0}
    swap = tmp_path / "scen" / "swap.toml"
    swap.write_text("r_min = 0.4\n" + swap.read_text())
    (tmp_path / "scen" / "value.toml").unlink()
    third = client.get("/api/scenarios").json()
    assert calls == {"read": 1, "parse": 1}
    files = {f["name"]: f for f in third["files"]}
    assert files["swap.toml"]["r_min"] == 0.4 and "value.toml" not in files
    assert [f for f in third["files"] if f["name"] != "swap.toml"] == [
        f for f in first["files"] if f["name"] not in ("swap.toml", "value.toml")]


def test_the_scenario_listing_keeps_only_the_files_it_lists(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dashboard.folders, "MAX_SCENARIOS_LISTED", 3)
    for i in range(5):
        (tmp_path / f"s{i}.toml").write_text(
            f'version = 1\nr_min = 0.{i + 1}\n[[agents]]\nstart = [0, 0, 1]\ngoal = [1, 0, 1]\n')
    listing = ScenarioListing()
    files = listing.files(tmp_path)
    assert [(f["name"], f["r_min"]) for f in files] == [
        ("s0.toml", 0.1), ("s1.toml", 0.2), ("s2.toml", 0.3)]
    assert listing.kept == 3
    (tmp_path / "s0.toml").unlink()
    assert [f["name"] for f in listing.files(tmp_path)] == ["s1.toml", "s2.toml", "s3.toml"]
    assert listing.kept == 3


def test_a_scenario_file_of_more_agents_than_a_swarm_has_is_refused(env: Any) -> None:
    client, _, tmp_path = env
    body = 'version = 1\nr_min = 0.01\n[bounds]\nmin = [-1, -1, -1]\nmax = [100, 100, 100]\n'
    n = 0
    while len(body) < MAX_SCENARIO_BYTES - 64:  # ~6400 agents within the size limit
        i, j, k = n % 20, n // 20 % 20, n // 400
        body += f"[[agents]]\nstart=[{i},{j},{k}]\ngoal=[{i},{j},{k}]\n"
        n += 1
    (tmp_path / "scen" / "big.toml").write_text(body)
    assert n > 6000
    files = {f["name"]: f for f in client.get("/api/scenarios").json()["files"]}
    assert files["big.toml"]["error"] == ("big.toml: agents: a swarm has at most 256 agents "
                                          "(MAX_AGENTS: the most one Truth message carries)")
    r = _post(client, "big.toml")
    assert r.status_code == 422 and "at most 256 agents" in r.text


def test_odd_report_files_are_listed_with_a_reason(env: Any) -> None:
    client, _, _ = env
    r = client.get("/api/reports")
    assert r.status_code == 200
    files = {f["name"]: f for f in r.json()["files"]}
    assert files["good.json"]["report"] == {"success": True, "arrived": 2}
    assert files["deep.json"]["error"] == "deep.json: nested too deeply to parse"
    assert files["nested.json"]["error"] == "nested.json: nested deeper than 32 levels"
    assert files["huge.json"]["error"] == f"huge.json: larger than {MAX_REPORT_BYTES} bytes"
    assert files["fifo.json"]["error"] == "fifo.json: not a regular file"


READ_URLS = ["/", "/healthz", "/api/snapshot", "/api/reports", "/api/scenarios", "/metrics",
             "/static/app.js"]


@pytest.mark.parametrize("url", READ_URLS)
def test_read_endpoints_check_origin_and_host(env: Any, url: str) -> None:
    client, store, _ = env
    assert client.get(url).status_code == 200  # no Origin: curl, Prometheus
    for origin in (BASE, "https://ops.example", "https://ops.example:443"):
        assert client.get(url, headers={"Origin": origin}).status_code == 200, origin
    assert client.get(url, headers={"Host": "localhost:8000"}).status_code == 200
    refused = [({"Origin": "http://evil.example"}, "origin"),
               ({"Origin": "http://127.0.0.1:3000"}, "origin"),  # another local page
               ({"Origin": "null"}, "origin"),
               ({"Host": "evil.example:8000"}, "host"),  # DNS rebinding
               ({"Host": "evil.example:8000", "Origin": "http://evil.example:8000"}, "host")]
    for headers, reason in refused:
        r = client.get(url, headers=headers)
        assert r.status_code == 403 and r.headers["content-type"] == "application/json"
        detail = r.json()["detail"]
        assert detail.startswith("Origin " if reason == "origin" else "Host "), detail
    assert store.drops.count("origin") == 3 and store.drops.count("host") == 2


def test_control_endpoints_check_origin_before_the_token(env: Any) -> None:
    client, _, _ = env
    r = client.post("/api/control", json={"command": "land"},
                    headers={**AUTH, "Origin": "http://evil.example"})
    assert r.status_code == 403
    r = client.post("/api/control", json={"command": "land"}, headers={**AUTH, "Origin": BASE})
    assert r.status_code == 200


def test_websocket_checks_origin_and_host(env: Any) -> None:
    client, store, _ = env
    url = "ws://127.0.0.1:8000/ws"
    with client.websocket_connect(url, headers={"Origin": BASE}) as ws:
        assert ws.receive_json()["swarm"] == "hard"
    for headers in ({"Origin": "http://evil.example"}, {"Host": "evil.example:8000"}):
        with pytest.raises(WebSocketDisconnect) as exc:
            with client.websocket_connect(url, headers=headers) as ws:
                ws.receive_json()
        assert exc.value.code == WS_POLICY_CLOSE == 1008
    assert store.drops.count("origin") == 1 and store.drops.count("host") == 1


def test_token_file_is_written_0600_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "d" / "token"
    token, generated = resolve_token(DashboardSettings(token_file=path))
    assert generated and path.stat().st_mode & 0o777 == 0o600
    assert path.read_text() == token + "\n"
    assert resolve_token(DashboardSettings(token_file=path)) == (token, False)
    path.write_text("\n")
    with pytest.raises(ConfigError, match=f"token file {path}: holds no token"):
        resolve_token(DashboardSettings(token_file=path))
    with pytest.raises(ValueError, match="'ftp:/x' is not an origin"):
        DashboardSettings(allowed_origins="https://ok.example,ftp:/x")


def test_the_token_is_refused_on_the_command_line() -> None:
    r = subprocess.run([sys.executable, "-m", "dashboard", "--token", "visible-in-ps"],
                       capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.startswith("swarm dashboard: error: --token: a token on the command line")
    assert "visible-in-ps" not in r.stderr
