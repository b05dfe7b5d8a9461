"""deploy/: the compose file validates, its commands are real (they fly paper-4 as local
processes with the credentials `swarm credentials --compose` makes), the zenoh configs
load, and the multi-host layout (ground router, edge router, companion computers as
clients, all with generated credentials and ACL) flies in network namespaces.

The compose file is read through ``docker-compose config`` (which interpolates
``SWARM_SCENARIO`` and friends exactly as ``docker compose up`` would). No Docker engine is
needed: each service's entrypoint + command + environment is run as a local process with the
container host names mapped to loopback ports (``tcp/router:7447`` -> ``tcp/127.0.0.1:<free
port>``); the upstream zenohd image is replaced by ``swarm router`` with the same config file.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from coordinator.swarm import free_port
from faults import compose as faults_compose
from faults.compose import COMPOSE, NO_COMPOSE, Localizer, compose_bin, swarm_argv
from faults.harness import child_env
from faults.netns import ManagedProcess, Testbed, cleanup_stale, missing_requirements
from protocol import auth

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ZENOH_CONFIGS = sorted((DEPLOY / "zenoh").glob("*.json5"))
COMPOSE_BIN = compose_bin()
SWARM_SERVICES = ("sim", "coordinator", "dashboard", "agent")
R_MIN = 0.3
IDS = {"a0", "a1", "a2", "a3"}
SECRETS_IN_CONTAINER = "/etc/zenoh/swarm"  # where the router's container sees the secrets
RELAY = "relay:7449"  # the plan relay service's address in the swarm network
VEHICLE_LINK = "tcp/sim:7450"  # the sim's vehicle link in the swarm network


# --------------------------------------------------------------------------- compose file


def compose_config(env: dict[str, str] | None = None,
                   overrides: tuple[Path, ...] = ()) -> dict[str, Any]:
    """``docker-compose config`` of deploy/docker-compose.yml (skipped without it)."""
    if COMPOSE_BIN is None:
        pytest.skip(reason=NO_COMPOSE)
    return faults_compose.compose_config(env, overrides)


def _router_listen_port(config_file: Path) -> int:
    endpoints = json.loads(zenoh.Config.from_file(str(config_file)).get_json("listen/endpoints"))
    (ep,) = endpoints
    return int(ep.rsplit(":", 1)[1])


def _report_ok(report: dict[str, Any]) -> None:
    summary = {k: report.get(k) for k in ("success", "message", "arrived", "agents",
                                          "violations", "min_distance_m",
                                          "termination_time_s")}
    print("report:", summary)
    assert report["success"], summary
    assert report["agents"] == 4 and report["arrived"] == 4, summary
    assert report["violations"] == 0, summary
    assert report["min_distance_m"] >= R_MIN, summary


# --------------------------------------------------------------------------- (1) validation


def test_compose_file_validates() -> None:
    if COMPOSE_BIN is None:
        pytest.skip(reason=NO_COMPOSE)
    for env in ({}, {"SWARM_SCENARIO": "paper-4", "SWARM_AGENTS": "4"}):
        full = {**{k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}, **env}
        res = subprocess.run([COMPOSE_BIN, "-f", str(COMPOSE), "config", "-q"],
                             capture_output=True, text=True, timeout=60, env=full, cwd=ROOT)
        assert res.returncode == 0, res.stderr


METRICS_SERVICES = ("prometheus", "grafana")


def test_compose_services_are_complete() -> None:
    cfg = compose_config()
    services = cfg["services"]
    assert set(services) == {"router", "relay", *SWARM_SERVICES, *METRICS_SERVICES}
    for name in METRICS_SERVICES:  # only with `--profile metrics`
        assert services[name]["profiles"] == ["metrics"], name
    pin = re.search(r"^eclipse-zenoh==(\S+)$", (ROOT / "constraints.txt").read_text(), re.M)
    assert pin and services["router"]["image"] == f"eclipse/zenoh:{pin.group(1)}"
    for name, svc in services.items():
        assert svc.get("restart"), f"{name}: no restart policy"
        assert svc.get("healthcheck", {}).get("test"), f"{name}: no health check"
        assert float(svc["cpus"]) > 0 and svc.get("mem_limit"), f"{name}: no resource limits"
    for name in SWARM_SERVICES:
        cmd = services[name]["command"]
        i = cmd.index("--zenoh-mode")
        assert cmd[i + 1] == "client", name
        assert cmd[cmd.index("--zenoh-connect") + 1] == "tcp/router:7447", name
        if name != "agent":  # the template; compose.agents.yml's services have it
            assert services[name]["depends_on"]["router"]["condition"] == "service_healthy"
    # the plan datagram path as the scorecard flies it: the relay alone beside the upstream
    # router with the relay key, the agents and the coordinator sending to it each with its
    # own key, and each agent's drone over the sim's vehicle link
    relay = services["relay"]
    assert relay["command"] == ["relay", "--listen", "0.0.0.0:7449"]
    assert relay["healthcheck"]["test"] == ["CMD", "swarm", "relay", "--check", "0.0.0.0:7449"]
    for name in ("relay", "coordinator", "agent"):
        assert services[name]["environment"]["SWARM_PLAN_KEY_FILE"] == "/run/swarm/plan.key"
    for name, file in (("relay", "plan.key"), ("coordinator", "plan-coordinator.key")):
        assert any(str(v).endswith(f"/{file}:/run/swarm/plan.key:ro")
                   for v in services[name]["volumes"]), name
        assert "SWARM_PLAN_KEY_FILE" not in services["sim"]["environment"]
    for name in ("coordinator", "agent"):
        cmd = services[name]["command"]
        assert cmd[cmd.index("--plan-relay") + 1] == RELAY, name
    assert services["coordinator"]["depends_on"]["relay"]["condition"] == "service_healthy"
    agent_cmd, sim_cmd = services["agent"]["command"], services["sim"]["command"]
    assert agent_cmd[agent_cmd.index("--vehicle-connect") + 1] == VEHICLE_LINK
    assert sim_cmd[sim_cmd.index("--vehicle-listen") + 1] == "tcp/0.0.0.0:7450"
    ports = services["dashboard"]["ports"]
    assert ports and all(str(p).startswith("127.0.0.1:") or
                         (isinstance(p, dict) and p.get("host_ip") == "127.0.0.1")
                         for p in ports), ports
    assert services["agent"]["deploy"]["replicas"] == 8
    # every service logs in with its own client file; the router takes the generated config
    assert services["router"]["command"] == ["-c", f"{SECRETS_IN_CONTAINER}/router.json5"]
    for name in SWARM_SERVICES:
        env = services[name]["environment"]
        assert env["SWARM_ZENOH_CONFIG"] == "/run/swarm/zenoh.json5", name
        if name != "agent":  # the template: compose.agents.yml mounts each agent's own
            assert any(str(v).endswith(f"client-{name}.json5:/run/swarm/zenoh.json5:ro")
                       for v in services[name]["volumes"]), services[name]["volumes"]
    # one variable picks the scenario for sim, coordinator and agents (default paper-8)
    for scenario, env in (("paper-8", {}), ("paper-4", {"SWARM_SCENARIO": "paper-4"})):
        svcs = compose_config(env)["services"]
        for name in ("sim", "coordinator", "agent"):
            assert scenario in svcs[name]["command"], (name, svcs[name]["command"])
        assert not any("paper" in a for a in svcs["dashboard"]["command"])


# --------------------------------------------------------------------------- (2) local run


@pytest.fixture
def procs() -> Iterator[list[ManagedProcess]]:
    started: list[ManagedProcess] = []
    yield started
    for p in reversed(started):
        p.close()


@pytest.mark.timeout(240)
def test_compose_commands_fly_paper4_locally(tmp_path: Path,
                                            procs: list[ManagedProcess]) -> None:
    swarm_id = f"d{uuid.uuid4().hex[:8]}"
    secrets = tmp_path / "secrets"
    assert auth.main(["paper-4", "--out", str(secrets), "--swarm-id", swarm_id,
                      "--compose"]) == 0
    cfg = compose_config({"SWARM_SCENARIO": "paper-4", "SWARM_ID": swarm_id,
                          "SWARM_SECRETS": str(secrets)}, (secrets / "compose.agents.yml",))
    services = cfg["services"]
    assert services["agent"]["deploy"]["replicas"] == 0  # one service per id instead
    assert {n for n in services if n.startswith("agent-")} == {f"agent-{a}" for a in IDS}
    for a in IDS:
        svc = services[f"agent-{a}"]
        assert svc["command"][svc["command"].index("--id") + 1] == a
        # the template's command but for the id (the plan relay, the vehicle link)
        template = services["agent"]["command"]
        assert svc["command"] == [a if x == "auto" else x for x in template]
        assert {n: d["condition"] for n, d in svc["depends_on"].items()} == {
            "router": "service_healthy", "relay": "service_healthy", "sim": "service_healthy"}
        assert sorted(svc["volumes"]) == sorted([
            f"{secrets / f'client-agent-{a}.json5'}:/run/swarm/zenoh.json5:ro",
            f"{secrets / f'plan-agent-{a}.key'}:/run/swarm/plan.key:ro"])
    rport, lport, vport, dport = (free_port() for _ in range(4))
    volumes = {name: tmp_path / name for name in cfg.get("volumes") or {}}
    for d in volumes.values():
        d.mkdir()
    loc = Localizer({"router:7447": f"127.0.0.1:{rport}", RELAY: f"127.0.0.1:{lport}",
                     "sim:7450": f"127.0.0.1:{vport}", "dashboard:8000": f"127.0.0.1:{dport}"},
                    volumes, tmp_path)

    def start(name: str, argv: list[str], env: dict[str, str]) -> ManagedProcess:
        p = ManagedProcess(argv, name=name, env=env, cwd=tmp_path)
        procs.append(p)
        return p

    # router: the zenohd image with its mounted config -> `swarm router` with that file,
    # its paths in the container mapped to the secrets folder
    router = services["router"]
    assert router["command"][:2] == ["-c", f"{SECRETS_IN_CONTAINER}/router.json5"]
    assert loc.mounts(router)[SECRETS_IN_CONTAINER] == secrets
    router_argv = loc.router_argv(router)
    conf = Path(router_argv[router_argv.index("--config") + 1])
    assert str(secrets / "credentials.txt") in conf.read_text()
    assert _router_listen_port(conf) == 7447  # the port every client's tcp/router:7447 uses
    start("router", router_argv, child_env()).wait_for_line("router listening", timeout=20)
    relay = start("relay", loc.argv("relay", services["relay"]),
                  loc.env("relay", services["relay"]))
    relay.wait_for_line(f"plan relay on 127.0.0.1:{lport}", timeout=20)

    def service(name: str) -> ManagedProcess:
        return start(name, loc.argv(name, services[name]), loc.env(name, services[name]))

    sim = service("sim")
    dash = service("dashboard")
    coord = service("coordinator")
    ids = sorted(IDS)
    sim.wait_for_line("sim ready: paper-4", timeout=30)
    agents = [service(f"agent-{a}") for a in ids]  # after the sim: its vehicle link
    dash.wait_for_line("dashboard listening on http://127.0.0.1:", timeout=30)
    for a, aid in zip(agents, ids, strict=True):
        a.wait_for_line(f"agent {aid} ready", timeout=60)

    # every health check passes against the running services
    for name in ("router", "relay", "sim", "coordinator", "dashboard", "agent-a0"):
        argv = loc.healthcheck(name, services[name])
        if name == "router":
            assert argv == ["nc", "-z", "127.0.0.1", str(rport)], argv
            if shutil.which("nc") is None:
                continue
        res = subprocess.run(argv, env=loc.env(name, services[name]), capture_output=True,
                             text=True, timeout=15)
        assert res.returncode == 0, (name, argv, res.stderr)

    rc = coord.wait(timeout=150)
    report_path = volumes["reports"] / "report.json"
    assert report_path.exists(), coord.lines()[-10:]
    report = json.loads(report_path.read_text())
    _report_ok(report)
    assert rc == 0
    # the plans went through the relay too, every datagram signed with the swarm's key; a
    # stopped relay fails its health check
    relay.send_signal(signal.SIGTERM, group=False)
    line = relay.wait_for_line(lambda x: x.startswith("plan relay stopped"), timeout=10)
    stats = dict(kv.split("=") for kv in line.split()[3:])
    print(line)
    assert int(stats["forwarded"]) > 100 and int(stats["unverified"]) == 0, line
    relay.wait(timeout=10)
    check = loc.healthcheck("relay", services["relay"])
    assert subprocess.run(check, env=loc.env("relay", services["relay"]),
                          timeout=15).returncode == 1


# --------------------------------------------------------------------------- (3) configs


@pytest.mark.parametrize("path", ZENOH_CONFIGS, ids=lambda p: p.name)
def test_zenoh_config_loads(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    assert mode == ("client" if path.name.startswith("client") else "router")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    connect = json.loads(conf.get_json("connect/endpoints"))
    if path.name in ("router-edge.json5", "client-agent.json5"):
        assert connect and all(e.startswith("tcp/") for e in connect)
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "agent-a0"


def test_zenoh_configs_are_all_tested() -> None:
    # the routers' configs are generated per swarm (swarm credentials), never shipped open
    names = {p.name for p in ZENOH_CONFIGS}
    assert names == {"client-agent.json5"}


def test_generated_acl_stops_a_non_agent_publishing_plans(tmp_path: Path) -> None:
    """The router config `swarm credentials` writes: agent a1 publishes a plan that a
    subscriber receives; the dashboard publishes on the same key and nothing arrives."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cred = auth.Credentials.generate("acl", ["a0", "a1"])
    bundle = auth.write_bundle(cred, tmp_path / "auth", [ep], [ep])
    conf = zenoh.Config.from_file(str(bundle.router))

    def client(user: str) -> zenoh.Config:
        return zenoh.Config.from_file(str(bundle.client(user)))

    key = "swarm/acl/agent/a1/plan"
    got: list[bytes] = []
    agent_seen = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with agent_seen:
            got.append(sample.payload.to_bytes())
            agent_seen.notify_all()

    def wait_for(payload: bytes) -> bool:
        with agent_seen:
            return agent_seen.wait_for(lambda: payload in got, timeout=5.0)

    with zenoh.open(conf), zenoh.open(client("sim")) as observer, \
            zenoh.open(client("dashboard")) as dash, \
            zenoh.open(client("agent-a1")) as agent:
        sub = observer.declare_subscriber(key, on_sample)
        pub = agent.declare_publisher(key)
        for _ in range(50):  # the subscription reached the agent (bounded wait)
            if pub.matching_status.matching:
                break
            threading.Event().wait(0.1)
        assert pub.matching_status.matching, "subscriber never matched the agent's publisher"
        for k in range(3):
            dash.put(key, f"dashboard-{k}".encode())  # dropped at the router's ingress
            pub.put(f"agent-{k}".encode())
            assert wait_for(f"agent-{k}".encode()), got
        sub.undeclare()
        pub.undeclare()
    assert got == [b"agent-0", b"agent-1", b"agent-2"], got


# --------------------------------------------------------------------------- (4) multi-host

_net_why = missing_requirements()

EDGE_SCRIPT = """
import signal, sys, threading, zenoh
stop = threading.Event()
for s in (signal.SIGINT, signal.SIGTERM):
    signal.signal(s, lambda *_: stop.set())
with zenoh.open(zenoh.Config.from_file(sys.argv[1])) as session:
    print("edge router open", flush=True)
    while not stop.wait(0.1):
        if list(session.info.routers_zid()):
            print("edge router linked", flush=True)
            break
    stop.wait()
"""


@pytest.mark.net
@pytest.mark.timeout(300)
@pytest.mark.skipif(_net_why is not None, reason=_net_why or "")
def test_multi_host_layout_flies_in_namespaces() -> None:
    """Ground router in one namespace, an edge router linked to it in another (both with
    the configs `swarm credentials --edge` writes: authentication and the ACL), sim +
    coordinator on the ground host, a0/a1's companion computers clients of the ground
    router, a2/a3's of the edge router, each agent with its own credentials, the plan relay
    beside the ground router and every agent's drone over the sim's vehicle link: paper-4
    completes with zero violations."""
    cleanup_stale("swd")
    names = ["groundrt", "edgert", "ground", "c0", "c1", "c2", "c3"]
    with Testbed(names, prefix="swd") as tb:
        ground_ip, edge_ip = tb.host("groundrt").ip, tb.host("edgert").ip
        swarm_id = f"m{uuid.uuid4().hex[:8]}"
        work = tb.tmpdir()
        secrets = work / "auth"
        assert auth.main(["paper-4", "--out", str(secrets), "--swarm-id", swarm_id,
                          "--listen", f"tcp/{ground_ip}:7447", "--connect",
                          f"tcp/{ground_ip}:7447", "--edge", f"tcp/{edge_ip}:7447"]) == 0
        cfg = compose_config({"SWARM_SCENARIO": "paper-4", "SWARM_ID": swarm_id,
                              "SWARM_SECRETS": str(secrets)})
        services = cfg["services"]
        reports = work / "reports"
        reports.mkdir()
        ground_conf, edge_conf = secrets / "router.json5", secrets / "router-edge.json5"
        assert _router_listen_port(ground_conf) == 7447
        tb.host("groundrt").popen(
            [*swarm_argv(), "router", "--config", str(ground_conf), "--listen",
             f"tcp/{ground_ip}:7447"], env=child_env(), name="ground-router",
        ).wait_for_line("router listening", timeout=20)
        edge = tb.host("edgert").popen([sys.executable, "-c", EDGE_SCRIPT, str(edge_conf)],
                                       env=child_env(), name="edge-router")
        edge.wait_for_line("edge router linked", timeout=30)

        sim_ip = tb.host("ground").ip
        near = {RELAY: f"{ground_ip}:7449", "sim:7450": f"{sim_ip}:7450"}
        on_ground = Localizer({"router:7447": f"{ground_ip}:7447", **near},
                              {"reports": reports}, work)
        on_edge = Localizer({"router:7447": f"{edge_ip}:7447", **near}, {"reports": reports},
                            work)
        relay_svc = services["relay"]
        tb.host("groundrt").popen(on_ground.argv("relay", relay_svc),
                                  env=on_ground.env("relay", relay_svc), name="relay",
                                  ).wait_for_line(f"plan relay on {ground_ip}:7449", timeout=20)
        g = tb.host("ground")
        sim = g.popen(on_ground.argv("sim", services["sim"]),
                      env=on_ground.env("sim", services["sim"]), name="sim", cwd=work)
        coord = g.popen(on_ground.argv("coordinator", services["coordinator"]),
                        env=on_ground.env("coordinator", services["coordinator"]),
                        name="coordinator", cwd=work)
        sim.wait_for_line("sim ready: paper-4", timeout=30)
        agents = []
        for k in range(4):
            loc = on_ground if k < 2 else on_edge
            argv = loc.argv("agent", services["agent"])
            argv[argv.index("auto")] = f"a{k}"  # this companion computer's id
            env = {**loc.env("agent", services["agent"]),
                   **auth.Bundle(secrets).env(auth.agent_user(f"a{k}"))}
            agents.append(tb.host(f"c{k}").popen(argv, env=env, name=f"agent-c{k}", cwd=work))
        for k, a in enumerate(agents):
            a.wait_for_line(f"agent a{k} ready", timeout=60)
        coord.wait_for_line("run started: 4 agents alive", timeout=90)
        rc = coord.wait(timeout=150)
        report = json.loads((reports / "report.json").read_text())
        _report_ok(report)
        assert rc == 0


# --------------------------------------------------------------------------- metrics profile
def _exported_metric_names() -> set[str]:
    """Every metric name the agent, sim and coordinator registries export (families and
    their samples: ``_total``, ``_bucket``, ``_sum``, ``_count``), from stand-ins holding
    the counters they read."""
    from types import SimpleNamespace

    import numpy as np
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from agent.metrics import AgentMetrics
    from coordinator.metrics import coordinator_registry
    from protocol.codec import DropCounter
    from protocol.messages import Phase
    from sim.metrics import sim_registry

    drops = DropCounter("t")
    drops.drop("seq")
    tel = SimpleNamespace(neighbours=3, conflicts=1, oldest_plan_age_s=0.1)
    rt = SimpleNamespace(periods=1, missed_periods=0, step_errors=0, fallbacks=0,
                         refused=drops, last=SimpleNamespace(telemetry=tel))
    agent = AgentMetrics(rt, SimpleNamespace(drops=drops, received_plans=2), "a0")
    agent.observe_step(SimpleNamespace(result=SimpleNamespace(qp_ms=0.2, step_ms=0.5),
                                       telemetry=tel))
    agent.observe_plan_latency(0.01)
    sim = SimpleNamespace(steps=1, late_steps=0, setpoints=0, trajectories=1, violations=0,
                          failsafe_entries=np.zeros(2), drops=drops, min_distance=0.5)
    rec = SimpleNamespace(agents={}, elapsed_s=1.0, ids=["a0"], violations=0, truth_count=1,
                          min_distance_m=0.5)
    machine = SimpleNamespace(lock=threading.Lock(), rec=rec, phase=Phase.FLYING, drops=drops)
    names: set[str] = set()
    for reg in (agent.registry, sim_registry(sim), coordinator_registry(machine)):
        for fam in text_string_to_metric_families(generate_latest(reg).decode()):
            names |= {fam.name, *(smp.name for smp in fam.samples)}
    return names


def test_metrics_profile_scrapes_every_service_and_its_dashboard_uses_real_metrics(
        tmp_path: Path) -> None:
    """The `metrics` profile: Prometheus scrapes sim, coordinator, relay, dashboard and each
    agent (the targets `swarm credentials --compose` writes, on the port the profile sets),
    and every metric the provisioned Grafana dashboard queries is one the services export."""
    import yaml

    prom = yaml.safe_load((DEPLOY / "metrics" / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert set(jobs) == {"sim", "coordinator", "relay", "dashboard", "agent"}
    for job in ("sim", "coordinator", "relay"):
        assert jobs[job]["static_configs"][0]["targets"] == [
            f"{job}:{auth.COMPOSE_METRICS_PORT}"]
    relay_env = compose_config({"SWARM_METRICS_PORT": str(auth.COMPOSE_METRICS_PORT)})[
        "services"]["relay"]["environment"]
    assert relay_env["SWARM_METRICS_PORT"] == str(auth.COMPOSE_METRICS_PORT)
    assert jobs["agent"]["file_sd_configs"][0]["files"] == ["/etc/prometheus/agents.json"]
    assert auth.main(["paper-4", "--out", str(tmp_path), "--compose"]) == 0
    sd = json.loads((tmp_path / "prometheus-agents.json").read_text())
    assert sd[0]["targets"] == [f"agent-{a}:{auth.COMPOSE_METRICS_PORT}" for a in sorted(IDS)]
    dash = json.loads((DEPLOY / "metrics" / "grafana" / "dashboards" / "swarm.json").read_text())
    used = {m for p in dash["panels"] for t in p["targets"]
            for m in re.findall(r"\bswarm_[a-z_]+", t["expr"])}
    assert len(used) >= 10 and used <= _exported_metric_names(), used - _exported_metric_names()
    ds = yaml.safe_load((DEPLOY / "metrics" / "grafana" / "provisioning" / "datasources" /
                         "prometheus.yml").read_text())["datasources"][0]
    assert ds["url"] == "http://prometheus:9090"
    assert {p["datasource"]["uid"] for p in dash["panels"]} == {ds["uid"]}
