"""Prometheus metrics: the collector's conventions, and every service of a real `swarm up`
paper-4 flight scraped over HTTP while it flies and parsed with prometheus_client's own
parser."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families
from swarm_helpers import free_port_range

from coordinator.swarm import ROOT
from protocol.metrics import Figure, Figures, MetricsServer


def _families(text: str) -> dict[str, object]:
    return {f.name: f for f in text_string_to_metric_families(text)}


def test_figures_are_read_at_scrape_time_with_prometheus_names() -> None:
    state = {"steps": 3}
    reg = CollectorRegistry()
    reg.register(Figures(lambda: [
        Figure("swarm_x_steps", "counter", "steps", state["steps"]),
        Figure("swarm_x_dropped", "counter", "drops", 2, (("reason", "seq"),)),
        Figure("swarm_x_dropped", "counter", "drops", 5, (("reason", "stale"),)),
        Figure("swarm_x_gap_meters", "gauge", "gap", 0.5)]))
    state["steps"] = 7
    text = generate_latest(reg).decode()
    assert "# TYPE swarm_x_steps_total counter\nswarm_x_steps_total 7.0\n" in text
    assert 'swarm_x_dropped_total{reason="stale"} 5.0' in text
    fams = _families(text)
    assert fams["swarm_x_gap_meters"].type == "gauge"  # type: ignore[attr-defined]


def test_a_metrics_server_serves_its_registry_and_frees_the_port() -> None:
    reg = CollectorRegistry()
    reg.register(Figures(lambda: [Figure("swarm_y_up", "gauge", "up", 1)]))
    with MetricsServer(reg, 0) as server:
        body = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/metrics",
                                      timeout=5).read().decode()
        port = server.port
    assert "swarm_y_up 1.0" in body
    with socket.socket() as s:  # closed: nothing listens there (TIME_WAIT aside)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def _scrape_until(proc: subprocess.Popen, ports: dict[str, int]) -> dict[str, str]:
    """The latest scrape of each port while ``proc`` runs (bounded by its timeout)."""
    last: dict[str, str] = {}
    while proc.poll() is None:
        for name, port in ports.items():
            try:
                last[name] = urllib.request.urlopen(
                    f"http://127.0.0.1:{port}/metrics", timeout=2).read().decode()
            except OSError:
                pass
        time.sleep(0.5)
    return last


def test_every_service_of_a_flight_serves_its_metrics(tmp_path: Path) -> None:
    base = free_port_range(7)
    report = tmp_path / "report.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "up", "paper-4", "--quiet", "--swarm-id",
         f"m{uuid.uuid4().hex[:8]}", "--logs", str(tmp_path / "logs"), "--json", str(report),
         "--metrics-base-port", str(base)], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)
    ports = {"sim": base, "coordinator": base + 1,
             **{f"a{i}": base + 2 + i for i in range(4)}, "router": base + 6}
    got: dict[str, str] = {}
    timer = threading.Timer(240.0, proc.kill)
    timer.start()
    try:
        got = _scrape_until(proc, ports)
        out = proc.communicate(timeout=30)[0]
    finally:
        timer.cancel()
        proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert json.loads(report.read_text())["success"]
    assert set(got) == set(ports), (sorted(got), out[-2000:])
    for aid in ("a0", "a1", "a2", "a3"):
        fams = _families(got[aid])
        periods = fams["swarm_agent_periods"].samples[0]  # type: ignore[attr-defined]
        assert periods.name == "swarm_agent_periods_total" and periods.value >= 20
        assert periods.labels == {"agent": aid}
        solve = {s.name: s.value for s in fams["swarm_agent_solve_seconds"].samples}  # type: ignore[attr-defined]
        assert solve["swarm_agent_solve_seconds_count"] >= 20
        assert 0 < solve["swarm_agent_solve_seconds_sum"] / solve[
            "swarm_agent_solve_seconds_count"] < 0.05  # seconds, not milliseconds
        lat = {s.name: s.value for s in fams["swarm_agent_plan_latency_seconds"].samples}  # type: ignore[attr-defined]
        assert lat["swarm_agent_plan_latency_seconds_count"] >= 3 * 20  # 3 neighbours
        assert "swarm_agent_plan_age_seconds" in fams
    sim = _families(got["sim"])
    assert sim["swarm_sim_steps"].samples[0].value > 500  # type: ignore[attr-defined]
    assert sim["swarm_sim_min_distance_meters"].samples[0].value > 0.3  # type: ignore[attr-defined]
    coord = _families(got["coordinator"])
    phases = {s.labels["phase"]: s.value for s in coord["swarm_run_phase"].samples}  # type: ignore[attr-defined]
    assert sum(phases.values()) == 1 and phases["flying"] + phases["done"] == 1
    assert coord["swarm_run_agents"].samples[0].value == 4  # type: ignore[attr-defined]
