"""One scorecard case: a scenario flown as a real multi-process swarm through one fault.

Each case runs in a fresh :class:`faults.netns.Testbed`:

- every process logs in as its own user of the case's credentials
  (:func:`faults.harness.write_credentials`: the swarm's ACL on the router, the vehicle
  link's on the sim's ``--vehicle-listen``), the rogue with every user's;
- host ``router``: the zenoh router (``python -m protocol.router``) and, for delay faults,
  the delaying proxy on ``<router ip>:7448`` that every agent connects through (each agent's
  own TCP connection is delayed both ways, jitter +-20 %, order kept);
- host ``sim``: the sim, the coordinator (writes the run report) and the plan monitor
  (:mod:`faults.planmonitor`: when each agent's plans arrive, to measure gaps and how fast
  the plan exchange resumes after a fault);
- one host per agent (``a0``, ``a1``, ...): ``python -m agent --lease 2``, zenoh client of
  the router over TCP with an explicit endpoint (the ``-quic`` faults: QUIC over UDP,
  ``udp/<router>:7447?rel=1``, with the lossy-radio lease of 6 s and 12 keep-alives);
- the vehicle link: with ``vehicle_link="onboard"`` (the default) each agent reaches its
  drone in the sim over a second zenoh session straight to the sim host
  (``--vehicle-connect tcp/<sim>:7450``, the sim's ``--vehicle-listen``), and the network
  faults spare that traffic: it stands for the drone's onboard link (companion computer to
  autopilot), which no radio fault touches. ``"radio"``: through the router like the rest;
- the plan datagram path (``plan_datagrams=True``, the default): the router host also
  runs the plan relay (``--plan-relay <router>:7449``, UDP) and every agent sends its plans
  there as datagrams beside zenoh (``--plan-relay``; through the proxy, which delays UDP
  too, in delay cases);
- host ``rogue`` (rogue-publisher case only): :mod:`faults.rogue`, which also floods the
  dashboard with fake senders and watches its frames; the dashboard (``python -m
  dashboard``, as ``swarm up --dashboard`` starts it) then runs on host ``sim``, on
  ``<sim ip>:8000``;
- every host's kernel TCP is tuned for a lossy radio (``kernel_tcp="radio"``, the default:
  linear retransmission timeouts for thin streams, minimum RTO 50 ms;
  :meth:`faults.netns.Host.tune_tcp_for_radio`), ``"stock"`` keeps Linux's defaults.

The fault (:data:`faults.catalogue.FAULTS`) is applied on the wire or to the processes:
continuous ones (delay, loss, rogue) for the whole flight, timed ones (partition, SIGKILL,
SIGSTOP, SIGKILL and a start again under the same id, router or sim restart)
:data:`FAULT_AT_S` seconds after the coordinator's start.
"""

from __future__ import annotations

import itertools
import json
import os
import shlex
import shutil
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from faults import nft
from faults.catalogue import ALL_FAULTS, FaultSpec
from faults.errors import FaultsError
from faults.harness import (
    ProxyProcess,
    child_env,
    python_argv,
    restart,
    router_endpoint,
    sigkill,
    sigstop,
    start_proxy,
    start_router,
    write_credentials,
    zenoh_client_args,
)
from faults.netns import ManagedProcess, Testbed, missing_requirements
from faults.rogue import GHOST_IDS
from faults.rows import build_row, dashboard_columns
from protocol.auth import CREDENTIALS_ENV, OBSERVER, PLAN_KEY_ENV, Bundle, agent_user
from protocol.scenario import resolve_scenario

__all__ = ["FAULT_AT_S", "KERNEL_TCP", "PREFIX", "VEHICLE_LINKS", "CaseResult", "run_case"]

PREFIX = "swsc"  # testbed namespace prefix of the scorecard
FAULT_AT_S = 2.0  # timed faults start this long after the coordinator's start [s]
RESTART_AFTER_S = 3.0  # a killed agent starts again this long after (RestartSec of
# deploy/companion/swarm-agent@.service)
VEHICLE_PORT = 7450  # the sim's vehicle-link endpoint (onboard vehicle link)
RELAY_PORT = 7449  # the router host's plan relay (UDP; protocol.datagram)
DASHBOARD_PORT = 8000  # the rogue case's dashboard, on the sim host (HTTP and /ws)
ROGUE_NICE = ("nice", "-n", "10")  # the rogue's CPU priority (nice(1) execs: same pid)
VEHICLE_LINKS = ("onboard", "radio")
KERNEL_TCP = ("radio", "stock")  # the hosts' kernel TCP settings (see run_case)
_ids = itertools.count()


@dataclass
class CaseResult:
    """One case: the scorecard row, the coordinator's report, the plan monitor's arrival
    times per agent (wall clock [s]) and the fault's timeline (wall clock [s])."""

    row: dict[str, Any]
    report: dict[str, Any] | None = None
    arrivals: dict[str, list[float]] = field(default_factory=dict)
    events: dict[str, float] = field(default_factory=dict)
    victims: list[str] = field(default_factory=list)
    rogue_sent: dict[str, int] = field(default_factory=dict)
    dashboard: dict[str, Any] = field(default_factory=dict)


class _Case:
    """The processes of one case inside one testbed (all stopped by the testbed)."""

    def __init__(self, tb: Testbed, scenario: str, spec: FaultSpec, swarm_id: str,
                 ids: list[str], report_path: Path, log: Callable[[str], None],
                 vehicle_link: str = "onboard", plan_datagrams: bool = True) -> None:
        self.tb = tb
        self.plan_datagrams = plan_datagrams
        self.vehicle_link = vehicle_link
        self.scenario = scenario
        self.spec = spec
        self.swarm_id = swarm_id
        self.ids = ids
        self.report_path = report_path
        self.log = log
        self.router: ManagedProcess | None = None
        self.relay: ManagedProcess | None = None  # a relay process of its own (compose)
        self.relay_stats: dict[str, int] = {}  # its counters at the end
        self.proxy: ProxyProcess | None = None
        self.agents: dict[str, ManagedProcess] = {}
        self.rogue: ManagedProcess | None = None
        self.dashboard: ManagedProcess | None = None
        self.dashboard_seen: dict[str, Any] = {}  # the rogue's flood result (faults.rogue)
        self.agent_exits: list[str] | None = None  # agents whose process had ended when
        # the flight did
        self.monitor: ManagedProcess | None = None
        self.coord: ManagedProcess | None = None
        self.sim: ManagedProcess | None = None
        self.replaced: list[ManagedProcess] = []  # restarted processes, oldest first (logs)
        self._sim_args: list[str] = []
        # the swarm's users and ACL (protocol.auth): each process logs in as its own user;
        # the rogue's made-up senders are users too, so its layout flood gets in as well
        self.auth = self._credentials([*ids, *(GHOST_IDS if spec.rogue else ())])
        self.env = child_env({PLAN_KEY_ENV: str(self.auth.plan_key)})  # the plan relay's

    def _credentials(self, ids: list[str]) -> Bundle:
        """The case's credentials bundle (:func:`faults.harness.write_credentials`)."""
        return write_credentials(self.tb, self.swarm_id, ids)

    def _popen(self, host: str, name: str, *args: str, user: str) -> ManagedProcess:
        """``python *args`` in ``host``, logged in to the routers as ``user``."""
        return self.tb.host(host).popen(python_argv(*args), name=name,
                                        env={**self.env, **self.auth.env(user)})

    def exempt(self) -> list[str]:
        """Addresses the network faults spare: the sim host, for an onboard vehicle link."""
        return [self.tb.host("sim").ip] if self.vehicle_link == "onboard" else []

    def _start_router(self) -> ManagedProcess:
        ip = self.tb.host("router").ip
        extra = (["--listen", f"udp/{ip}:7447?rel=1"] if self.spec.transport == "quic" else [])
        if self.plan_datagrams:
            extra += ["--plan-relay", f"{ip}:{RELAY_PORT}"]
        return start_router(self.tb, auth=self.auth, extra_args=extra, env=self.env)

    def _start_sim(self) -> ManagedProcess:
        """The sim (again, after a restart: it resumes from its checkpoint file)."""
        sim = self._popen("sim", "sim", *self._sim_args, user="sim")
        sim.wait_for_line("sim ready", timeout=60)
        return sim

    def _relay_address(self) -> str:
        """Where agents send plan datagrams: the relay, or the delaying proxy in front of
        it (which forwards UDP to it with the same delay as the zenoh link)."""
        if self.proxy is not None:
            return f"{self.proxy.listen[0]}:{self.proxy.listen[1]}"
        return f"{self.tb.host('router').ip}:{RELAY_PORT}"

    def _agent_net(self, a: str) -> list[str]:
        spec, tb = self.spec, self.tb
        if spec.transport == "quic":
            net = ["--zenoh-mode", "client", "--zenoh-connect",
                   f"udp/{tb.host('router').ip}:7447?rel=1"]
        else:
            net = zenoh_client_args(tb, a, via_proxy=self.proxy or False)
        net += ["--lease", str(spec.lease_s)]
        if spec.keep_alive is not None:
            net += ["--keep-alive", str(spec.keep_alive)]
        if self.vehicle_link == "onboard":
            net += ["--vehicle-connect", f"tcp/{tb.host('sim').ip}:{VEHICLE_PORT}"]
        if self.plan_datagrams:
            net += ["--plan-relay", self._relay_address()]
        return net

    def start(self, timeout_s: float) -> None:
        tb, sid = self.tb, self.swarm_id
        self.router = self._start_router()
        if self.spec.delay_ms > 0:
            self.proxy = start_proxy(tb, "router", delay_ms=self.spec.delay_ms,
                                     jitter_ms=0.2 * self.spec.delay_ms,
                                     udp_target=((tb.host("router").ip, RELAY_PORT)
                                                 if self.plan_datagrams else None))
        vehicle = (["--vehicle-listen", f"tcp/{tb.host('sim').ip}:{VEHICLE_PORT}"]
                   if self.vehicle_link == "onboard" else [])
        self._sim_args = ["-m", "sim", self.scenario, "--swarm-id", sid, *vehicle,
                          "--state-file", str(self.report_path.parent / "sim-state.json"),
                          *zenoh_client_args(tb, "sim")]
        sim = self.sim = self._popen("sim", "sim", *self._sim_args, user="sim")
        self.monitor = self._start_monitor()
        sim.wait_for_line("sim ready", timeout=60)
        self.monitor.wait_for_line("monitor ready", timeout=60)
        self.coord = self._popen("sim", "coordinator", "-m", "coordinator", self.scenario,
                                 "--swarm-id", sid, "--json", str(self.report_path),
                                 "--wait-timeout", str(round(timeout_s)),
                                 *(["--plan-relay", f"{tb.host('router').ip}:{RELAY_PORT}"]
                                   if self.plan_datagrams else []),
                                 *zenoh_client_args(tb, "sim"), user="coordinator")
        self.coord.wait_for_line("coordinator ready", timeout=60)
        if self.spec.rogue:  # an insider: every user's credentials (faults.rogue), at a
            # lower CPU priority than the swarm (on a real swarm it has a machine of its own)
            url = self._start_dashboard()
            self.rogue = tb.host("rogue").popen(
                [*ROGUE_NICE, *python_argv(
                    "-m", "faults.rogue", "--connect", router_endpoint(tb), "--swarm-id",
                    sid, "--ids", ",".join(self.ids), "--duration", "600", "--dashboard", url)],
                name="rogue", env={**self.env, CREDENTIALS_ENV: str(self.auth.folder)})
            self.rogue.wait_for_line("rogue ready", timeout=60)
        for a in self.ids:
            self.agents[a] = self._start_agent(a)
        self.coord.wait_for_line("run started", timeout=timeout_s)

    def _start_monitor(self) -> ManagedProcess:
        """The plan monitor on the sim host (wait for its ``monitor ready``)."""
        return self._popen("sim", "monitor", "-m", "faults.planmonitor",
                           router_endpoint(self.tb), self.swarm_id, user=OBSERVER)

    def _start_dashboard(self) -> str:
        """The dashboard on the sim host, as ``swarm up --dashboard`` starts it (its token
        in a file beside the report); returns its URL."""
        ip = self.tb.host("sim").ip
        self.dashboard = self._popen(
            "sim", "dashboard", "-m", "dashboard", "--swarm-id", self.swarm_id, "--host", ip,
            "--port", str(DASHBOARD_PORT),
            "--token-file", str(self.report_path.parent / "dashboard.token"),
            *zenoh_client_args(self.tb, "sim"), user="dashboard")
        self.dashboard.wait_for_line("dashboard listening", timeout=60)
        return f"http://{ip}:{DASHBOARD_PORT}"

    def _start_agent(self, a: str) -> ManagedProcess:
        return self._popen(a, f"agent-{a}", "-m", "agent", "--id", a, "--scenario",
                           self.scenario, "--swarm-id", self.swarm_id, *self._agent_net(a),
                           user=agent_user(a))

    def _restart_agents(self, victims: list[str], events: dict[str, float]) -> None:
        """SIGKILL each victim and, :data:`RESTART_AFTER_S` later, start it again with the
        same command line (systemd's ``Restart=on-failure``); ``events["restarted"]``: when
        the last one said it flies (its first plan follows at once)."""
        for v in victims:
            self.replaced.append(self.agents[v])
            sigkill(self.agents[v])
        time.sleep(RESTART_AFTER_S)
        for v in victims:
            self.agents[v] = self._start_agent(v)
        for v in victims:
            self.agents[v].wait_for_line(f"agent {v} flying", timeout=60)
        events["restarted"] = time.time()

    def victims(self) -> list[str]:
        if self.spec.action == "router":
            return list(self.ids)
        if self.spec.action in ("", "sim"):
            return []  # a sim restart hits the plant, not one agent
        return self.ids[: max(1, len(self.ids) // 2)] if self.spec.who == "half" \
            else self.ids[:1]

    def apply_timed(self, events: dict[str, float]) -> None:
        """The timed fault, FAULT_AT_S after the start (blocks for its length)."""
        spec, tb = self.spec, self.tb
        if not spec.action:
            return
        assert self.coord is not None
        wait = events["start"] + FAULT_AT_S - time.time()
        if wait > 0:
            time.sleep(wait)
        victims = self.victims()
        events["fault_start"] = time.time()
        if spec.action == "partition":
            cut = nft.partition(tb, victims, keep_internal=len(victims) > 1,
                                exempt=self.exempt())
            time.sleep(spec.length_s)
            nft.heal(tb, cut)
        elif spec.action == "kill":
            for v in victims:
                sigkill(self.agents[v])
        elif spec.action == "stop":
            for v in victims:
                sigstop(self.agents[v], spec.length_s)
        elif spec.action == "restart":
            self._restart_agents(victims, events)
        elif spec.action == "router":
            assert self.router is not None
            self.replaced.append(self.router)
            self.router = restart(self._start_router, self.router)
        elif spec.action == "sim":
            assert self.sim is not None
            self.replaced.append(self.sim)
            self.sim = restart(self._start_sim, self.sim)
        events["fault_end"] = time.time()
        self.log(f"    {spec.name} applied to {','.join(victims)} at "
                 f"t={events['fault_start'] - events['start']:.1f} s, over at "
                 f"t={events['fault_end'] - events['start']:.1f} s")

    def fly(self, startup_s: float, duration_s: float,
            events: dict[str, float]) -> tuple[dict[str, list[float]], dict[str, int]]:
        """Start every process, apply the fault, wait for the end of the run (the
        scenario's ``duration_s`` plus 30 s); the monitor's and the rogue's data."""
        self.start(startup_s)
        events["start"] = time.time()
        loss = None
        if self.spec.loss_pct > 0:
            loss = nft.loss(self.tb, self.ids, self.spec.loss_pct, self.spec.loss_direction,
                            exempt=self.exempt())
        self.apply_timed(events)
        left = events["start"] + duration_s + 30.0 - time.time()
        out = self.finish(max(5.0, left))
        if loss is not None:
            nft.heal(self.tb, loss)
        return out

    def finish(self, timeout_s: float) -> tuple[dict[str, list[float]], dict[str, int]]:
        """Wait for the coordinator's end; stop the monitor and the rogue; their data."""
        assert self.coord is not None and self.monitor is not None
        try:
            self.coord.wait(timeout=timeout_s)
        except Exception:  # subprocess.TimeoutExpired: stop it, it still writes its report
            self.coord.stop(timeout=10)
        self.agent_exits = sorted(a for a, p in self.agents.items() if not p.alive())
        arrivals: dict[str, list[float]] = {}
        sent: dict[str, int] = {}
        start = self.monitor.line_count()
        self.monitor.send_signal(signal.SIGTERM, group=False)
        try:
            line = self.monitor.wait_for_line(lambda s: s.startswith("plans "), timeout=10,
                                              start=start)
            arrivals = json.loads(line[len("plans "):])
        except (FaultsError, ValueError) as exc:
            self.log(f"    (plan monitor: {exc})")
        if self.rogue is not None:
            self.rogue.send_signal(signal.SIGTERM, group=False)
            try:
                line = self.rogue.wait_for_line(lambda s: s.startswith("rogue sent"),
                                                timeout=30)
                sent = json.loads(line[len("rogue sent "):])
            except (FaultsError, ValueError) as exc:
                self.log(f"    (rogue: {exc})")
            self.dashboard_seen = self._dashboard_seen()
        return arrivals, sent

    def _dashboard_seen(self) -> dict[str, Any]:
        """The rogue's ``rogue dashboard`` line, and whether the dashboard process lives."""
        if self.dashboard is None or self.rogue is None:
            return {}
        found = [x for x in self.rogue.lines() if x.startswith("rogue dashboard ")]
        try:
            seen = json.loads(found[-1][len("rogue dashboard "):]) if found else {}
        except ValueError:
            seen = {}
        seen["process_alive"] = self.dashboard.alive()
        return dict(seen)


def run_case(scenario: str, fault: str, *, log: Callable[[str], None] = print,
             log_dir: str | Path | None = None, vehicle_link: str = "onboard",
             kernel_tcp: str = "radio", plan_datagrams: bool = True) -> CaseResult:
    """Fly ``scenario`` with ``fault`` (a key of :data:`faults.catalogue.ALL_FAULTS`) in a
    fresh testbed; ``vehicle_link``: ``"onboard"`` or ``"radio"``; ``kernel_tcp``:
    ``"radio"`` (every host's kernel tuned for a lossy link,
    :meth:`faults.netns.Host.tune_tcp_for_radio`) or ``"stock"`` (see the module doc);
    ``plan_datagrams``: the agents also exchange plans as datagrams through the router
    host's plan relay (:mod:`protocol.datagram`).

    Never raises for a failed case: the row then has ``error`` set. With ``log_dir`` the
    run report and every process's stderr are kept there (``<scenario>-<fault>/``).

    :raises FaultsError: missing requirements (not root, no ``ip``/``nft``/``tc``).
    """
    spec = _check_options(fault, vehicle_link, kernel_tcp)
    sc = resolve_scenario(scenario)
    ids = [a.id for a in sc.agents]
    hosts = ["router", "sim", *ids, *(["rogue"] if spec.rogue else [])]
    swarm_id = f"sc{os.getpid()}x{next(_ids)}"
    t0 = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="swarm-faults-"))
    report_path = work / "report.json"
    events: dict[str, float] = {}
    error: str | None = None
    arrivals: dict[str, list[float]] = {}
    sent: dict[str, int] = {}
    case: _Case | None = None
    try:
        with Testbed(hosts, prefix=PREFIX) as tb:
            if kernel_tcp == "radio":
                for h in tb.hosts.values():
                    h.tune_tcp_for_radio()
            if spec.compose:  # (a subclass of _Case: imported here, not at the top)
                from faults.compose_case import ComposeCase
                case = ComposeCase(tb, scenario, spec, swarm_id, ids, report_path, log)
            else:
                case = _Case(tb, scenario, spec, swarm_id, ids, report_path, log,
                             vehicle_link, plan_datagrams)
            try:
                arrivals, sent = case.fly(60.0 + 5.0 * len(ids), sc.duration, events)
            except FaultsError as exc:
                error = str(exc)[:2000]
            finally:
                if log_dir is not None:
                    _keep_logs(case, Path(log_dir) / f"{scenario}-{fault}".replace(":", "_"),
                               report_path, events)
    except FaultsError as exc:
        error = error or str(exc)[:2000]
    report, error = _read_report(report_path, error)
    shutil.rmtree(work, ignore_errors=True)
    victims = case.victims() if case is not None else []
    row = build_row(scenario, fault, len(ids), sc.r_min, report, arrivals, events, victims,
                    error, time.monotonic() - t0)
    if case is not None:  # a compose case takes these from the compose file
        vehicle_link, plan_datagrams = case.vehicle_link, case.plan_datagrams
    row.update(vehicle_link=vehicle_link, kernel_tcp=kernel_tcp, transport=spec.transport,
               plan_datagrams=plan_datagrams, layout="compose" if spec.compose else "case")
    if case is not None and case.relay_stats:
        row.update({f"relay_{k}": v for k, v in case.relay_stats.items()})
    if case is not None and case.agent_exits is not None:
        row["agent_exits"] = len(case.agent_exits)
    if sent:
        row["rogue_sent"] = sum(sent.values())
    seen = case.dashboard_seen if case is not None else {}
    if spec.rogue:
        row.update(dashboard_columns(seen))
    return CaseResult(row=row, report=report, arrivals=arrivals,
                      events={k: v - events.get("start", 0.0) for k, v in events.items()},
                      victims=victims, rogue_sent=sent, dashboard=seen)


def _check_options(fault: str, vehicle_link: str, kernel_tcp: str) -> FaultSpec:
    """The fault's spec, once the machine and the options are known to be fit."""
    why = missing_requirements()
    if why is not None:
        raise FaultsError(f"swarm faults: {why}")
    spec = ALL_FAULTS[fault]
    if vehicle_link not in VEHICLE_LINKS:
        raise FaultsError(f"vehicle_link {vehicle_link!r}: one of {', '.join(VEHICLE_LINKS)}")
    if kernel_tcp not in KERNEL_TCP:
        raise FaultsError(f"kernel_tcp {kernel_tcp!r}: one of {', '.join(KERNEL_TCP)}")
    return spec


def _read_report(path: Path, error: str | None) -> tuple[dict[str, Any] | None, str | None]:
    """The coordinator's run report (None if missing or unreadable) and the case's error."""
    if not path.exists():
        return None, error or "no run report (coordinator did not finish)"
    try:
        return json.loads(path.read_text()), error
    except ValueError as exc:
        return None, error or f"unreadable report: {exc}"


def _keep_logs(case: _Case | None, where: Path, report_path: Path,
               events: dict[str, float]) -> None:
    if case is None:
        return
    where.mkdir(parents=True, exist_ok=True)
    (where / "events.json").write_text(json.dumps(events))  # wall clock [s]
    if report_path.exists():
        shutil.copy(report_path, where / "report.json")
    procs: list[ManagedProcess | None] = [case.router, case.relay, case.sim, case.coord,
                                          case.monitor, case.rogue, case.dashboard,
                                          *case.agents.values()]
    runs: dict[str, int] = {}
    for old in case.replaced:  # a restarted process's earlier runs: NAME-1.log, NAME-2.log...
        runs[old.name] = runs.get(old.name, 0) + 1
        _write_log(old, where / f"{old.name.replace(':', '-')}-{runs[old.name]}.log")
    for p in procs:
        if p is not None:
            _write_log(p, where / f"{p.name.replace(':', '-')}.log")


def _write_log(p: ManagedProcess, path: Path) -> None:
    path.write_text(f"$ {shlex.join(p.argv)}\n" + "\n".join(p.lines()) + "\n--- stderr ---\n"
                    + p.stderr_text())
