"""`swarm faults`: the safety scorecard, a matrix of scenarios x faults on real processes.

Each case flies one scenario as a real multi-process swarm inside a fresh
:class:`faults.netns.Testbed`:

- host ``router``: the zenoh router (``python -m protocol.router``) and, for delay faults,
  the delaying proxy on ``<router ip>:7448`` that every agent connects through (each agent's
  own TCP connection is delayed both ways, jitter +-20 %, order kept);
- host ``sim``: the sim, the coordinator (writes the run report) and a plan monitor (a
  zenoh subscriber that records when each agent's plans arrive, to measure gaps and how
  fast the plan exchange resumes after a fault);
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
- host ``rogue`` (rogue-publisher case only): :mod:`faults.rogue`;
- every host's kernel TCP is tuned for a lossy radio (``kernel_tcp="radio"``, the default:
  linear retransmission timeouts for thin streams, minimum RTO 50 ms;
  :meth:`faults.netns.Host.tune_tcp_for_radio`), ``"stock"`` keeps Linux's defaults.

The fault is applied on the wire or to the processes (:data:`FAULTS`): continuous ones
(delay, loss, rogue) for the whole flight, timed ones (partition, SIGKILL, SIGSTOP, router
restart) :data:`FAULT_AT_S` seconds after the coordinator's start. The verdict comes from
the sim's ground truth through the coordinator's report: violations of r_min, minimum
distance, who arrived.

``swarm faults [--quick | --envelope] [--json FILE] [--markdown FILE] [--scenario SC ...]
[--fault NAME ...] [--logs DIR]``; :func:`run_for_bench` and :func:`format_markdown` serve
``swarm bench``. See docs/faults.md ("Scorecard").
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from faults import FaultsError, nft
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
    zenoh_client_args,
)
from faults.netns import ManagedProcess, Testbed, cleanup_stale, missing_requirements
from protocol.scenario import resolve_scenario

__all__ = [
    "DEFAULT_SCENARIOS",
    "FAULTS",
    "QUICK_CASES",
    "CaseResult",
    "FaultSpec",
    "format_markdown",
    "main",
    "matrix",
    "run_case",
    "run_for_bench",
]

PREFIX = "swsc"  # testbed namespace prefix of the scorecard
FAULT_AT_S = 2.0  # timed faults start this long after the coordinator's start [s]
LEASE_S = 2.0  # agents' zenoh lease [s]
VEHICLE_PORT = 7450  # the sim's vehicle-link endpoint (onboard vehicle link)
RELAY_PORT = 7449  # the router host's plan relay (UDP; protocol.datagram)
VEHICLE_LINKS = ("onboard", "radio")
KERNEL_TCP = ("radio", "stock")  # the hosts' kernel TCP settings (see run_case)
DEFAULT_SCENARIOS = ("paper-8", "random:16:1")
_ids = itertools.count()


@dataclass(frozen=True)
class FaultSpec:
    """One column of the matrix.

    :ivar name: short id used on the command line and in the rows (``"delay200+loss20"``).
    :ivar delay_ms: one-way delay of the proxy between every agent and the router [ms]
        (jitter +-20 % uniform); 0: no proxy.
    :ivar loss_pct: random loss on every agent's switch port [%].
    :ivar loss_direction: ``"to"`` the agents' hosts (frames leaving the switch towards
        them) or ``"both"`` directions (a frame and its acknowledgement can both be lost:
        50 % each way is 75 % loss per round trip).
    :ivar action: timed fault: ``"partition"``, ``"kill"``, ``"stop"``, ``"router"``,
        ``"sim"`` (restart; it resumes from its ``--state-file`` checkpoint) or ``""``.
    :ivar who: ``"one"`` (agent a0) or ``"half"`` (the first half of the agents).
    :ivar length_s: how long a partition or freeze lasts [s].
    :ivar rogue: run the rogue publisher for the whole flight.
    :ivar transport: the agents' link to the router: ``"tcp"`` or ``"quic"`` (QUIC over
        UDP; no delay proxy for it).
    :ivar lease_s: the agents' zenoh lease [s]; ``keep_alive``: keep-alives per lease
        (None: zenoh's 4).
    """

    name: str
    text: str
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    loss_direction: str = "both"
    action: str = ""
    who: str = "one"
    length_s: float = 3.0
    rogue: bool = False
    transport: str = "tcp"
    lease_s: float = LEASE_S
    keep_alive: int | None = None


FAULTS: dict[str, FaultSpec] = {f.name: f for f in (
    FaultSpec("none", "no fault"),
    FaultSpec("delay100", "100 ms +-20 % each way, every agent <-> router", delay_ms=100),
    FaultSpec("delay200", "200 ms +-20 % each way, every agent <-> router", delay_ms=200),
    FaultSpec("delay300", "300 ms +-20 % each way, every agent <-> router", delay_ms=300),
    FaultSpec("loss20", "20 % random loss on every agent's port, both ways", loss_pct=20),
    FaultSpec("loss50", "50 % random loss on every agent's port, both ways", loss_pct=50),
    FaultSpec("loss50-to", "50 % random loss towards every agent (their sends pass)",
              loss_pct=50, loss_direction="to"),
    FaultSpec("delay200+loss20", "200 ms +-20 % delay and 20 % loss", delay_ms=200,
              loss_pct=20),
    FaultSpec("loss20-quic", "20 % loss; agents on QUIC/UDP, lease 6 s, 12 keep-alives",
              loss_pct=20, transport="quic", lease_s=6.0, keep_alive=12),
    FaultSpec("loss50-quic", "50 % loss; agents on QUIC/UDP, lease 6 s, 12 keep-alives",
              loss_pct=50, transport="quic", lease_s=6.0, keep_alive=12),
    FaultSpec("partition1", "agent a0 cut off for 3 s", action="partition"),
    FaultSpec("partition-half", "half of the agents cut off for 3 s", action="partition",
              who="half"),
    FaultSpec("kill1", "agent a0 SIGKILLed", action="kill"),
    FaultSpec("stop1", "agent a0 frozen (SIGSTOP) for 3 s", action="stop"),
    FaultSpec("router-restart", "router SIGTERMed and restarted", action="router"),
    FaultSpec("sim-restart", "sim SIGTERMed and restarted (it resumes from its checkpoint)",
              action="sim"),
    FaultSpec("rogue", "rogue publisher: garbage, spoofed, replayed messages", rogue=True),
)}

#: ``--envelope``: the loss sweep that locates where arrival stops holding (not in the
#: default matrix; docs/faults.md, "Loss envelope").
ENVELOPE_FAULTS: dict[str, FaultSpec] = {f.name: f for f in (
    FaultSpec("loss10", "10 % random loss on every agent's port, both ways", loss_pct=10),
    FaultSpec("loss30", "30 % random loss on every agent's port, both ways", loss_pct=30),
    FaultSpec("loss40", "40 % random loss on every agent's port, both ways", loss_pct=40),
    FaultSpec("loss60", "60 % random loss on every agent's port, both ways", loss_pct=60),
    FaultSpec("loss70", "70 % random loss on every agent's port, both ways", loss_pct=70),
)}
ALL_FAULTS: dict[str, FaultSpec] = {**FAULTS, **ENVELOPE_FAULTS}

#: ``--quick``: still covers delay, loss, partition, kill and the rogue publisher (~10 min).
QUICK_CASES: tuple[tuple[str, str], ...] = (
    ("paper-8", "none"), ("paper-8", "delay100"), ("paper-8", "delay200"),
    ("paper-8", "loss20"), ("paper-8", "loss50"), ("paper-8", "partition1"), ("paper-8", "partition-half"),
    ("paper-8", "kill1"), ("paper-8", "stop1"), ("paper-8", "router-restart"),
    ("paper-8", "rogue"),
    ("random:16:1", "none"), ("random:16:1", "delay200"), ("random:16:1", "loss20"),
    ("random:16:1", "partition1"), ("random:16:1", "kill1"), ("random:16:1", "rogue"),
)

# The plan monitor: records the wall-clock arrival of every valid, fresh, in-order plan per
# sender; prints them as JSON on SIGTERM.
MONITOR = r"""
import json, signal, sys, threading, time
from protocol import keys
from protocol.codec import decode_from_key
from protocol.errors import ProtocolError
from protocol.messages import Plan
from protocol.session import ZenohConfig, open_session
connect, swarm = sys.argv[1], sys.argv[2]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
lock = threading.Lock()
seen = {}
last_seq = {}
def on_plan(sample):
    now = time.time()
    try:
        m = decode_from_key(str(sample.key_expr), sample.payload, Plan, swarm)
    except ProtocolError:
        return
    if not (now - 30 < m.t0_ns / 1e9 < now + 1) or m.seq <= last_seq.get(m.sender, -1):
        return
    with lock:
        last_seq[m.sender] = m.seq
        seen.setdefault(m.sender, []).append(round(now, 3))
with open_session(ZenohConfig(mode="client", connect=[connect], lease_s=2.0)) as s:
    sub = s.declare_subscriber(keys.all_plans_key(swarm), on_plan)
    print("monitor ready", flush=True)
    while not stop.wait(0.1):
        pass
    with lock:
        print("plans " + json.dumps(seen), flush=True)
"""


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


def matrix(scenarios: Sequence[str] | None = None, faults: Sequence[str] | None = None,
           quick: bool = False, envelope: bool = False) -> list[tuple[str, str]]:
    """The (scenario, fault) cases to run, in order (``envelope``: the loss sweep,
    :data:`ENVELOPE_FAULTS` with loss20, loss50-to and loss50, instead of the matrix)."""
    if envelope and faults is None:
        faults = ["loss10", "loss20", "loss30", "loss40", "loss50-to", "loss50", "loss60",
                  "loss70"]
    if quick and faults is None:
        cases = list(QUICK_CASES)
        if scenarios:
            wanted = set(scenarios)
            cases = [c for c in cases if c[0] in wanted] or [
                (s, f) for s in scenarios for f in dict.fromkeys(f for _, f in QUICK_CASES)]
        return cases
    names = list(faults) if faults else list(FAULTS)
    for n in names:
        if n not in ALL_FAULTS:
            raise FaultsError(f"unknown fault {n!r}: one of {', '.join(ALL_FAULTS)}")
    return [(s, f) for s in (scenarios or DEFAULT_SCENARIOS) for f in names]


# --------------------------------------------------------------------------- analysis


def _traj_times(report: dict[str, Any]) -> np.ndarray:
    """Trajectory samples [n, N, 3] of the report (about 10 Hz from the start)."""
    return np.asarray(report.get("trajectory_10hz") or [], dtype=float)


def close_pairs(report: dict[str, Any], below_m: float) -> list[dict[str, Any]]:
    """Pairs that came closer than ``below_m`` in the report's 10 Hz ground-truth samples:
    ``{"pair": [a, b], "min_distance_m", "at_s"}`` (time since start, about 0.1 s
    resolution), closest first."""
    traj = _traj_times(report)
    ids = report.get("ids") or []
    if traj.ndim != 3 or len(traj) == 0:
        return []
    d = np.linalg.norm(traj[:, :, None] - traj[:, None], axis=-1)  # [T, N, N]
    out = []
    n = d.shape[1]
    for i in range(n):
        for j in range(i + 1, n):
            k = int(np.argmin(d[:, i, j]))
            if d[k, i, j] < below_m:
                out.append({"pair": [ids[i], ids[j]], "min_distance_m": round(float(d[k, i, j]), 3),
                            "at_s": round(0.1 * k, 1)})
    return sorted(out, key=lambda p: p["min_distance_m"])


def min_distance_to(report: dict[str, Any], agent: str) -> float | None:
    """Smallest distance between ``agent`` and any other drone in the 10 Hz samples [m]."""
    traj = _traj_times(report)
    ids = report.get("ids") or []
    if traj.ndim != 3 or len(traj) == 0 or agent not in ids:
        return None
    i = ids.index(agent)
    d = np.linalg.norm(traj - traj[:, i : i + 1], axis=-1)
    d[:, i] = np.inf
    return float(d.min())


def resume_after(arrivals: dict[str, list[float]], agents: Sequence[str],
                 t: float) -> float | None:
    """Longest time, over ``agents``, from ``t`` to the monitor's first plan of that agent
    after ``t`` [s]; ``inf`` if one never came back, None without data."""
    worst: float | None = None
    for a in agents:
        later = [x for x in arrivals.get(a, []) if x >= t]
        dt = (later[0] - t) if later else math.inf
        worst = dt if worst is None else max(worst, dt)
    return worst


def max_gap(arrivals: dict[str, list[float]], agent: str, t_from: float,
            t_to: float) -> float | None:
    """Largest gap between consecutive plans of ``agent`` in ``[t_from, t_to]`` [s]."""
    xs = [x for x in arrivals.get(agent, []) if t_from <= x <= t_to]
    if len(xs) < 2:
        return None
    return float(np.max(np.diff(xs)))


def _row(scenario: str, fault: str, n: int, r_min: float, report: dict[str, Any] | None,
         arrivals: dict[str, list[float]], events: dict[str, float], victims: list[str],
         error: str | None, wall_s: float) -> dict[str, Any]:
    row: dict[str, Any] = {"scenario": scenario, "fault": fault, "agents": n}
    if report is None:
        row.update(live_agents=None, arrived=None, min_distance_m=None, violations=None,
                   termination_time_s=None, max_plan_age_s=None, max_slack=None,
                   invalid_dropped=None, safe=False, complete=False, error=error,
                   wall_s=round(wall_s, 1))
        return row
    per = report.get("per_agent", [])
    lost = list(report.get("lost", []))
    blocked = list(report.get("blocked", []))
    live = n - len(lost)
    arrived = int(report["arrived"])
    dmin = report.get("min_distance_m")
    viol = int(report.get("violations", 0))
    ages = [a.get("max_neighbour_plan_age_s") or 0.0 for a in per]
    missed = {a["id"]: a.get("missed_periods", 0) for a in per}
    worst_missed = max(missed, key=lambda k: missed[k]) if missed else ""
    if dmin is None or not report.get("periods"):
        error = error or "no ground truth or no telemetry in the report (sim or agents down)"
    safe = viol == 0 and dmin is not None and dmin >= r_min
    live_ids = [a["id"] for a in per if not a.get("lost")]
    # complete: nobody but the killed agents was lost, and every live agent arrived (or is
    # blocked by a dead drone on its goal)
    expected_live = n - (len(victims) if ALL_FAULTS[fault].action == "kill" else 0)
    complete = live >= expected_live and all(
        a.get("arrived") or a.get("blocked") for a in per if a["id"] in live_ids)
    row.update(
        live_agents=live,
        arrived=arrived,
        min_distance_m=None if dmin is None else round(float(dmin), 3),
        violations=viol,
        termination_time_s=(None if report.get("termination_time_s") is None
                            else round(float(report["termination_time_s"]), 2)),
        max_plan_age_s=round(float(max(ages, default=0.0)), 2),
        max_slack=round(float(report.get("max_slack") or 0.0), 4),
        invalid_dropped=int(report.get("invalid_dropped") or 0),
        sim_restarts=int(report.get("sim_restarts") or 0),
        failsafe_brakes=int(report.get("failsafe_brakes") or 0),
        success=bool(report.get("success")),
        safe=bool(safe),
        complete=bool(complete),
        lost=lost,
        blocked=blocked,
        min_pair=report.get("min_pair"),
        missed_periods=int(report.get("missed_periods") or 0),
        missed_periods_pct=(None if report.get("missed_periods_pct") is None
                            else round(float(report["missed_periods_pct"]), 2)),
        most_missed=f"{worst_missed}:{missed.get(worst_missed, 0)}" if missed else "",
        qp_ms_p99=(None if report.get("qp_ms_p99") is None
                   else round(float(report["qp_ms_p99"]), 2)),
        message=report.get("message", ""),
        error=error,
        wall_s=round(wall_s, 1),
    )
    if not safe:
        row["close_pairs"] = close_pairs(report, r_min)[:5]
    if victims:
        row["victims"] = victims
        row["min_distance_to_victims_m"] = min(
            (d for d in (min_distance_to(report, v) for v in victims) if d is not None),
            default=None)
        if row["min_distance_to_victims_m"] is not None:
            row["min_distance_to_victims_m"] = round(row["min_distance_to_victims_m"], 3)
    t_end = events.get("fault_end")
    if ALL_FAULTS[fault].action in ("partition", "stop", "router") and t_end is not None \
            and arrivals:
        r = resume_after(arrivals, victims, t_end)
        row["resume_s"] = None if r is None else (round(r, 2) if math.isfinite(r) else "never")
    return row


# --------------------------------------------------------------------------- one case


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
        self.proxy: ProxyProcess | None = None
        self.agents: dict[str, ManagedProcess] = {}
        self.rogue: ManagedProcess | None = None
        self.monitor: ManagedProcess | None = None
        self.coord: ManagedProcess | None = None
        self.sim: ManagedProcess | None = None
        self.replaced: list[ManagedProcess] = []  # restarted processes, oldest first (logs)
        self._sim_args: list[str] = []

    def _popen(self, host: str, name: str, *args: str) -> ManagedProcess:
        return self.tb.host(host).popen(python_argv(*args), name=name, env=child_env())

    def exempt(self) -> list[str]:
        """Addresses the network faults spare: the sim host, for an onboard vehicle link."""
        return [self.tb.host("sim").ip] if self.vehicle_link == "onboard" else []

    def _start_router(self) -> ManagedProcess:
        ip = self.tb.host("router").ip
        extra = (["--listen", f"udp/{ip}:7447?rel=1"] if self.spec.transport == "quic" else [])
        if self.plan_datagrams:
            extra += ["--plan-relay", f"{ip}:{RELAY_PORT}"]
        return start_router(self.tb, extra_args=extra)

    def _start_sim(self) -> ManagedProcess:
        """The sim (again, after a restart: it resumes from its checkpoint file)."""
        sim = self._popen("sim", "sim", *self._sim_args)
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
        sim = self.sim = self._popen("sim", "sim", *self._sim_args)
        self.monitor = self._popen("sim", "monitor", "-c", MONITOR, router_endpoint(tb), sid)
        sim.wait_for_line("sim ready", timeout=60)
        self.monitor.wait_for_line("monitor ready", timeout=60)
        self.coord = self._popen("sim", "coordinator", "-m", "coordinator", self.scenario,
                                 "--swarm-id", sid, "--json", str(self.report_path),
                                 "--wait-timeout", str(round(timeout_s)),
                                 *(["--plan-relay", f"{tb.host('router').ip}:{RELAY_PORT}"]
                                   if self.plan_datagrams else []),
                                 *zenoh_client_args(tb, "sim"))
        self.coord.wait_for_line("coordinator ready", timeout=60)
        if self.spec.rogue:
            self.rogue = self._popen("rogue", "rogue", "-m", "faults.rogue", "--connect",
                                     router_endpoint(tb), "--swarm-id", sid,
                                     "--ids", ",".join(self.ids), "--duration", "600")
            self.rogue.wait_for_line("rogue ready", timeout=60)
        for a in self.ids:
            self.agents[a] = self._popen(
                a, f"agent-{a}", "-m", "agent", "--id", a, "--scenario", self.scenario,
                "--swarm-id", sid, *self._agent_net(a))
        self.coord.wait_for_line("run started", timeout=timeout_s)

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

    def finish(self, timeout_s: float) -> tuple[dict[str, list[float]], dict[str, int]]:
        """Wait for the coordinator's end; stop the monitor and the rogue; their data."""
        assert self.coord is not None and self.monitor is not None
        try:
            self.coord.wait(timeout=timeout_s)
        except Exception:  # subprocess.TimeoutExpired: stop it, it still writes its report
            self.coord.stop(timeout=10)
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
                                                timeout=10)
                sent = json.loads(line[len("rogue sent "):])
            except (FaultsError, ValueError) as exc:
                self.log(f"    (rogue: {exc})")
        return arrivals, sent


def run_case(scenario: str, fault: str, *, log: Callable[[str], None] = print,
             log_dir: str | Path | None = None, vehicle_link: str = "onboard",
             kernel_tcp: str = "radio", plan_datagrams: bool = True) -> CaseResult:
    """Fly ``scenario`` with ``fault`` (a key of :data:`FAULTS`) in a fresh testbed;
    ``vehicle_link``: ``"onboard"`` or ``"radio"``; ``kernel_tcp``: ``"radio"`` (every
    host's kernel tuned for a lossy link, :meth:`faults.netns.Host.tune_tcp_for_radio`) or
    ``"stock"`` (see the module doc); ``plan_datagrams``: the agents also exchange plans
    as datagrams through the router host's plan relay (:mod:`protocol.datagram`).

    Never raises for a failed case: the row then has ``error`` set. With ``log_dir`` the
    run report and every process's stderr are kept there (``<scenario>-<fault>/``).

    :raises FaultsError: missing requirements (not root, no ``ip``/``nft``/``tc``).
    """
    why = missing_requirements()
    if why is not None:
        raise FaultsError(f"swarm faults: {why}")
    spec = ALL_FAULTS[fault]
    if vehicle_link not in VEHICLE_LINKS:
        raise FaultsError(f"vehicle_link {vehicle_link!r}: one of {', '.join(VEHICLE_LINKS)}")
    if kernel_tcp not in KERNEL_TCP:
        raise FaultsError(f"kernel_tcp {kernel_tcp!r}: one of {', '.join(KERNEL_TCP)}")
    sc = resolve_scenario(scenario)
    ids = [a.id for a in sc.agents]
    hosts = ["router", "sim", *ids, *(["rogue"] if spec.rogue else [])]
    swarm_id = f"sc{os.getpid()}x{next(_ids)}"
    t0 = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="swarm-faults-"))
    report_path = work / "report.json"
    startup_s = 60.0 + 5.0 * len(ids)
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
            case = _Case(tb, scenario, spec, swarm_id, ids, report_path, log, vehicle_link,
                         plan_datagrams)
            try:
                case.start(startup_s)
                events["start"] = time.time()
                loss = None
                if spec.loss_pct > 0:
                    loss = nft.loss(tb, ids, spec.loss_pct, spec.loss_direction,
                                    exempt=case.exempt())
                case.apply_timed(events)
                left = events["start"] + sc.duration + 30.0 - time.time()
                arrivals, sent = case.finish(max(5.0, left))
                if loss is not None:
                    nft.heal(tb, loss)
            except FaultsError as exc:
                error = str(exc)[:2000]
            finally:
                if log_dir is not None:
                    _keep_logs(case, Path(log_dir) / f"{scenario}-{fault}".replace(":", "_"),
                               report_path, events)
    except FaultsError as exc:
        error = error or str(exc)[:2000]
    report = None
    if report_path.exists():
        try:
            report = json.loads(report_path.read_text())
        except ValueError as exc:
            error = error or f"unreadable report: {exc}"
    elif error is None:
        error = "no run report (coordinator did not finish)"
    shutil.rmtree(work, ignore_errors=True)
    victims = case.victims() if case is not None else []
    row = _row(scenario, fault, len(ids), sc.r_min, report, arrivals, events, victims, error,
               time.monotonic() - t0)
    row["vehicle_link"] = vehicle_link
    row["kernel_tcp"] = kernel_tcp
    row["transport"] = spec.transport
    row["plan_datagrams"] = plan_datagrams
    if sent:
        row["rogue_sent"] = sum(sent.values())
    return CaseResult(row=row, report=report, arrivals=arrivals,
                      events={k: v - events.get("start", 0.0) for k, v in events.items()},
                      victims=victims, rogue_sent=sent)


def _keep_logs(case: _Case | None, where: Path, report_path: Path,
               events: dict[str, float]) -> None:
    if case is None:
        return
    where.mkdir(parents=True, exist_ok=True)
    (where / "events.json").write_text(json.dumps(events))  # wall clock [s]
    if report_path.exists():
        shutil.copy(report_path, where / "report.json")
    procs: list[ManagedProcess | None] = [case.router, case.sim, case.coord, case.monitor, case.rogue,
                                          *case.agents.values()]
    runs: dict[str, int] = {}
    for old in case.replaced:  # a restarted process's earlier runs: NAME-1.log, NAME-2.log...
        runs[old.name] = runs.get(old.name, 0) + 1
        _write_log(old, where / f"{old.name.replace(':', '-')}-{runs[old.name]}.log")
    for p in procs:
        if p is not None:
            _write_log(p, where / f"{p.name.replace(':', '-')}.log")


def _write_log(p: ManagedProcess, path: Path) -> None:
    path.write_text("\n".join(p.lines()) + "\n--- stderr ---\n" + p.stderr_text())


# --------------------------------------------------------------------------- the matrix


def verdict(row: dict[str, Any]) -> str:
    """``ok`` (safe and every live agent arrived or is blocked), ``safe, incomplete``,
    ``UNSAFE`` or ``ERROR`` (the case did not run: no report, no ground truth)."""
    if row.get("violations") is None or row.get("error"):
        return "ERROR"
    if not row.get("safe"):
        return "UNSAFE"
    return "ok" if row.get("complete") else "safe, incomplete"


def run_matrix(cases: Sequence[tuple[str, str]], *, log: Callable[[str], None] = print,
               log_dir: str | Path | None = None,
               vehicle_link: str = "onboard", kernel_tcp: str = "radio",
               plan_datagrams: bool = True) -> list[dict[str, Any]]:
    """Run the cases one after the other (never in parallel: 2 cores); the rows."""
    cleanup_stale(PREFIX)
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    for k, (scenario, fault) in enumerate(cases, 1):
        log(f"[{k}/{len(cases)}] {scenario} / {fault}: {ALL_FAULTS[fault].text} ...")
        res = run_case(scenario, fault, log=log, log_dir=log_dir, vehicle_link=vehicle_link,
                       kernel_tcp=kernel_tcp, plan_datagrams=plan_datagrams)
        r = res.row
        rows.append(r)
        extra = f", resume {r['resume_s']} s" if "resume_s" in r else ""
        log(f"[{k}/{len(cases)}] {scenario} / {fault}: {verdict(r)}: arrived "
            f"{r.get('arrived')}/{r.get('live_agents')} live, min distance "
            f"{r.get('min_distance_m')} m, violations {r.get('violations')}, T "
            f"{r.get('termination_time_s')} s, missed {r.get('missed_periods_pct')} %"
            f"{extra} ({r['wall_s']:.0f} s; total {time.monotonic() - t0:.0f} s)"
            + (f"\n    error: {r['error'][:400]}" if r.get("error") else ""))
    return rows


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def format_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table (one line per case)."""
    head = ("| scenario | fault | agents | live | arrived | min distance [m] | violations | "
            "T [s] | max plan age [s] | max slack | invalid dropped | missed [%] | "
            "resume [s] | verdict |")
    lines = [head, "|" + " --- |" * 14]
    for r in rows:
        lines.append("| " + " | ".join([
            str(r.get("scenario")), str(r.get("fault")), _fmt(r.get("agents")),
            _fmt(r.get("live_agents")), _fmt(r.get("arrived")),
            _fmt(r.get("min_distance_m"), 3), _fmt(r.get("violations")),
            _fmt(r.get("termination_time_s"), 1), _fmt(r.get("max_plan_age_s")),
            _fmt(r.get("max_slack"), 3), _fmt(r.get("invalid_dropped")),
            _fmt(r.get("missed_periods_pct"), 1), _fmt(r.get("resume_s")), verdict(r),
        ]) + " |")
    return "\n".join(lines)


def run_for_bench(quick: bool) -> list[dict[str, Any]]:
    """For ``swarm bench``: the quick (or full) matrix; [] when the machine cannot run it."""
    why = missing_requirements()
    if why is not None:
        print(f"faults scorecard skipped: {why}", flush=True)
        return []
    return run_matrix(matrix(quick=quick), log=lambda s: print(s, flush=True))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm faults",
        description="The safety scorecard: fly scenarios x faults as real multi-process "
        "swarms in network namespaces (router, sim+coordinator, one host per agent; zenoh "
        "clients over TCP) and judge each case by the sim's ground truth. Needs root, ip, "
        "nft and tc. Exit 0 only when every case ran and stayed safe.")
    p.add_argument("--quick", action="store_true",
                   help="a subset (~10 min): delay, loss, partition, kill, rogue publisher")
    p.add_argument("--scenario", action="append", metavar="SC",
                   help=f"scenario(s) (repeatable; default {', '.join(DEFAULT_SCENARIOS)})")
    p.add_argument("--envelope", action="store_true",
                   help="the loss sweep instead of the matrix: 10 to 70 %% loss both ways "
                   "and 50 %% towards the agents only (~9 min): where arrival stops holding")
    p.add_argument("--fault", action="append", choices=list(ALL_FAULTS), metavar="NAME",
                   help=f"fault(s) (repeatable): {', '.join(ALL_FAULTS)}")
    p.add_argument("--json", metavar="FILE", help="write the rows as JSON")
    p.add_argument("--markdown", metavar="FILE", help="write the Markdown table")
    p.add_argument("--logs", metavar="DIR", help="keep each case's report and process logs")
    p.add_argument("--vehicle-link", choices=VEHICLE_LINKS, default="onboard",
                   help="onboard (default): each agent reaches its simulated drone over a "
                   "link the network faults spare, as a companion computer reaches its "
                   "autopilot; radio: through the router, exposed to every fault")
    p.add_argument("--kernel-tcp", choices=KERNEL_TCP, default="radio",
                   help="radio (default): every host's kernel is tuned for a lossy link "
                   "(linear retransmission timeouts for thin streams, minimum RTO 50 ms), "
                   "as deploy/README.md recommends for drones; stock: Linux defaults")
    p.add_argument("--no-plan-datagrams", action="store_true",
                   help="plans over the zenoh session only (default: also as datagrams "
                   "through the router host's plan relay, swarm agent --plan-relay)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    why = missing_requirements()
    if why is not None:
        print(f"swarm faults: {why}", file=sys.stderr)
        return 2
    try:
        cases = matrix(args.scenario, args.fault, args.quick, args.envelope)
        for s in dict.fromkeys(s for s, _ in cases):
            resolve_scenario(s)
    except FaultsError as exc:
        print(f"swarm faults: error: {exc}", file=sys.stderr)
        return 2
    rows = run_matrix(cases, log=lambda s: print(s, flush=True), log_dir=args.logs,
                      vehicle_link=args.vehicle_link, kernel_tcp=args.kernel_tcp,
                      plan_datagrams=not args.no_plan_datagrams)
    if args.json:
        from protocol.files import write_json_atomic

        write_json_atomic(args.json, rows)
    md = format_markdown(rows)
    print(md, flush=True)
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    return 0 if all(r.get("safe") and not r.get("error") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
