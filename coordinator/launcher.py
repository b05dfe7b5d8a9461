"""`swarm up`: the whole swarm on this machine, one OS process per service.

Starts a Zenoh router (``python -m protocol.router`` on ``tcp/127.0.0.1:<port>``), the sim,
the coordinator and one ``python -m agent`` process per drone, all Zenoh clients of that
router (a client/router star scales with N; a peer mesh would open N^2 links). With
``--vehicle mavsdk`` the sim also serves its drones as PX4-like MAVLink vehicles (UDP
``base + i``) and those agents fly them through MAVSDK (``--mavsdk-ids`` for a mixed swarm).
``--external`` (with ``--vehicle mavsdk``) starts no sim: the agents fly autopilots already
running (``swarm emulate``, PX4 SITL, real drones) and the coordinator takes its figures from
their vehicles' states (``truth_source: "vehicles"``).
``--dashboard`` starts the dashboard and prints its URL and its token file's path. A recorder
(:mod:`coordinator.recorder`, its own process and router user) writes every message of the run
to ``run.mcap`` in the log folder (``--record FILE`` elsewhere, ``--no-record`` none), and the
agents then publish their planner's inputs so that ``swarm replay --replan`` replans the flight
exactly. Readiness is
waited for on real signals: the router's ready line, then liveliness tokens (never fixed
sleeps). The router runs with authentication and an access control list made for the run
(:mod:`protocol.auth`): each child logs in as its own user (``agent-<id>`` per agent) with
the files of a 0700 folder ``auth/`` in the run's log folder, named in its environment
(``SWARM_ZENOH_CONFIG``, ``SWARM_PLAN_KEY_FILE``), never on its command line. The
coordinator's progress lines are echoed; at the end the run report is read,
extended with the agents' memory (RSS), rewritten atomically and summarised. Every child
runs in its own process group and is stopped on exit, Ctrl-C or SIGTERM (SIGTERM, bounded
wait, SIGKILL). Exit code 0 only when the run succeeded.

The processes themselves are started and stopped by :class:`coordinator.swarm.Swarm`.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from coordinator.swarm import AGENT_NICE, AGENT_SCHED, Swarm, mavsdk_agent_args
from coordinator.usage import cpu_s, flight_cpu, rss_mb
from protocol import keys
from protocol.batch import DEFAULT_BATCH_S
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.errors import SwarmError
from protocol.processes import ManagedProcess
from protocol.signals import stop_on_signals
from sim.plant_config import add_plant_arguments, plant_config_for, plant_overrides

__all__ = ["cpu_s", "flight_cpu", "main", "rss_mb"]

#: agents per CPU that ``swarm up`` expects to keep real time (no failsafe brake) in a dense
#: scenario (antipodal:N, all meeting in the middle): on 2 cores the bench's scale rows kept
#: 32 in real time in every run, 48 and 64 with plan batches only in some
#: (docs/benchmarks.md); ``swarm up`` warns above it
AGENTS_PER_CPU = 16

#: the recorder's CPU priority (nice): the lowest, so that on a loaded machine it gives way to
#: the agents, the sim and the router; a recorder that falls behind only loses samples (the
#: router drops what its link cannot take), never delays the swarm
RECORDER_NICE = 19


def _scenario_spec(scenario: str | None, agents: int | None) -> str:
    from protocol.scenario import ScenarioError, resolve_scenario

    if scenario is None:
        return "paper-8" if agents in (None, 8) else f"antipodal:{agents}"
    if agents is not None and resolve_scenario(scenario).n != agents:
        raise ScenarioError(f"--agents {agents}: scenario {scenario} has "
                            f"{resolve_scenario(scenario).n} agents")
    return scenario


# the router's plan batch interval when batches are on [s]: 0.1 s costs an agent less CPU a
# period than 0.05 s, with flights as long (docs/architecture.md, 'Scale')
BATCH_FROM_N = 24  # --plan-batches auto (the default): on from this many agents
AUTO_NEAR = False  # --plan-batches auto: personal batches (near) where batches are on


AGENT_STATE_HZ = 10.0  # --agent-state-hz auto with plan batches: states to agents [Hz]


def agent_state_rate(value: str, batches: bool, external_router: bool) -> float | None:
    """``--agent-state-hz``: ``all`` (None: every state the sim publishes), a rate in 5..50
    Hz, or ``auto``: :data:`AGENT_STATE_HZ` when plans go in batches (the large-swarm
    setting), else all. A rate needs the router swarm up starts (it downsamples)."""
    if value == "auto":
        return AGENT_STATE_HZ if batches and not external_router else None
    if value == "all":
        return None
    try:
        hz = float(value)
    except ValueError:
        hz = -1.0
    if not 5.0 <= hz <= 50.0:
        raise SwarmError(f"--agent-state-hz: {value!r} is not auto, all or a rate in 5..50 Hz")
    if external_router:
        raise SwarmError("--agent-state-hz needs the router swarm up starts (not --router): "
                         "that router downsamples the states")
    return hz


def batches_wanted(mode: str, n_agents: int, external_router: bool) -> bool:
    """``--plan-batches``: ``on`` or ``near`` (personal batches), ``off`` or ``auto`` (on
    from :data:`BATCH_FROM_N` agents, and only with a router the launcher starts itself,
    which is the one that batches)."""
    if mode in ("on", "near"):
        if external_router:
            raise SwarmError(f"--plan-batches {mode} needs the router swarm up starts "
                             "(not --router): that router makes the batches")
        return True
    if mode == "off":
        return False
    return n_agents >= BATCH_FROM_N and not external_router


def _warn_cpus(n_agents: int, out: Callable[..., None]) -> None:
    """Warn when ``n_agents`` exceed :data:`AGENTS_PER_CPU` times this process's CPUs."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if cpus and n_agents > AGENTS_PER_CPU * cpus:
        out(f"warning: {n_agents} agents on {cpus} CPUs: more than the {AGENTS_PER_CPU} "
            "per CPU that kept real time in a dense swarm where this was measured; an agent "
            "that falls behind lets its drone's failsafe brake it where its plan says it "
            "flies on, and separation is no longer assured (docs/architecture.md, 'Scale')",
            flush=True)


def _mavsdk_ids(args: argparse.Namespace, ids: list[str], scenario_name: str) -> list[str]:
    """The agents that fly through MAVSDK (``--vehicle mavsdk``, ``--mavsdk-ids``), in
    scenario order."""
    if args.vehicle != "mavsdk":
        if args.mavsdk_ids:
            raise SwarmError("--mavsdk-ids needs --vehicle mavsdk")
        return []
    wanted = [a for a in (args.mavsdk_ids or "").split(",") if a] or ids
    if args.external and set(wanted) != set(ids):
        raise SwarmError("--external flies every drone through MAVSDK (no sim for the rest)")
    unknown = sorted(set(wanted) - set(ids))
    if unknown:
        raise SwarmError(f"--mavsdk-ids: {unknown} not in {scenario_name}")
    return [a for a in ids if a in wanted]


class _Run:
    """One ``swarm up``: the parsed flags, the scenario and the swarm they start."""

    def __init__(self, args: argparse.Namespace, stop: threading.Event,
                 out: Callable[..., None] = print) -> None:
        from agent.config import planner_config_for
        from protocol.scenario import resolve_scenario

        self.args = args
        self.stop = stop
        self.out = out
        self.spec = _scenario_spec(args.scenario, args.agents)
        # the plant flags become the scenario's [plant] keys, so the agents derive their
        # margin from the vehicles the sim flies (every child reads the scenario file
        # :meth:`write_scenario` writes)
        self.scenario = resolve_scenario(self.spec).with_plant(**plant_overrides(args))
        plant_config_for(self.scenario)  # refuse a bad [plant] table or flag,
        planner_config_for(self.scenario)  # a bad [planner] table, a margin that cannot fit
        self.ids = [a.id for a in self.scenario.agents]
        base = args.metrics_base_port
        if base is not None and not 1024 <= base <= 65535 - 3 - self.scenario.n:
            raise SwarmError(f"--metrics-base-port: {base} leaves no room for "
                             f"{3 + self.scenario.n} ports below 65536 (1024.. only)")
        if not 0 <= args.agent_nice <= 19:
            raise SwarmError(f"--agent-nice: {args.agent_nice} outside 0..19")
        _warn_cpus(self.scenario.n, out)
        self.batches = batches_wanted(args.plan_batches, self.scenario.n,
                                      args.router is not None)
        self.near = self.batches and (args.plan_batches == "near"
                                      or (args.plan_batches == "auto" and AUTO_NEAR))
        self.state_hz = agent_state_rate(args.agent_state_hz, self.batches,
                                         args.router is not None)
        self.started: list[float] = []  # when the coordinator said the run started (monotonic)
        self.recording: Path | None = None  # the MCAP file the recorder writes

    def write_scenario(self, log_dir: Path) -> None:
        """Write the scenario the swarm flies (plant flags applied) to
        ``<log_dir>/scenario.toml``; the children read it by its absolute path, so a scenario
        file given relative to any folder works and every process flies the same one."""
        from protocol.files import write_atomic

        path = write_atomic(log_dir.resolve() / "scenario.toml",
                            self.scenario.to_toml().encode())
        self.spec = str(path)

    def metrics_args(self, offset: int) -> list[str]:
        """``--metrics-port`` for the child at ``offset`` from ``--metrics-base-port``
        (sim 0, coordinator 1, agent i 2 + i, the router 2 + N), or nothing without it."""
        base = self.args.metrics_base_port
        return [] if base is None else ["--metrics-port", str(base + offset)]

    def echo(self, line: str) -> None:
        """The coordinator's output: notes the run's start, shows its progress lines."""
        if line.startswith("run started"):
            self.started.append(time.monotonic())
        if line.startswith(("  t=", "run ", "coordinator ")):
            self.out(line, flush=True)

    def start_router(self, swarm: Swarm, mav_ids: list[str]) -> None:
        downsample = ({keys.state_key(self.args.swarm_id, aid): self.state_hz
                       for aid in self.ids} if self.state_hz is not None else None)
        swarm.start_router(batch_plans_s=DEFAULT_BATCH_S if self.batches else None,
                           downsample=downsample, agent_ids=self.ids, vehicle_state=mav_ids,
                           near_plans=self.near,
                           extra_args=self.metrics_args(2 + len(self.ids)))
        self.out(f"  router on {swarm.endpoint}"
                 + (f", plans in batches every {DEFAULT_BATCH_S:g} s" if self.batches else "")
                 + (" (personal: the plans near each agent)" if self.near else "")
                 + (f", each drone's state to its agent at {self.state_hz:g} Hz"
                    if self.state_hz else ""), flush=True)
        swarm.open_session()

    def recording_path(self, swarm: Swarm) -> Path | None:
        """Where the recording goes (None: ``--no-record``), checked writable (relative to
        the caller's folder: the children run in the project's)."""
        if self.args.no_record:
            return None
        from protocol.files import check_writable

        out = Path(self.args.record) if self.args.record else swarm.log_dir / "run.mcap"
        return check_writable(out.resolve(), "recording")

    def start_recorder(self, swarm: Swarm) -> None:
        """The recorder (unless ``--no-record``), subscribed before anything else flies."""
        if self.recording is None:
            return
        from protocol.auth import RECORDER

        rec = swarm.spawn("recorder", ["-m", "coordinator.recorder", self.spec,
                                       *swarm.zenoh_args(), "--out", str(self.recording)],
                          user=RECORDER, nice=RECORDER_NICE)
        rec.wait_for_line("recorder ready", 30.0)
        self.out(f"  recording to {self.recording}", flush=True)

    def start_sim(self, swarm: Swarm, mav_ids: list[str]) -> None:
        base = self.args.mavlink_base_port
        extra = (["--mavlink-ids", ",".join(mav_ids), "--mavlink-base-port", str(base),
                  "--ekf-origin-offset", str(self.args.ekf_origin_offset)] if mav_ids else [])
        swarm.start_sim(self.spec, [*extra, *self.metrics_args(0)])
        swarm.wait_alive("sim", ["sim"], 60.0, self.stop)
        if mav_ids:
            self.out(f"  MAVLink vehicles {', '.join(mav_ids)} on udp {base}+i, flown "
                     "through MAVSDK", flush=True)

    def start_coordinator(self, swarm: Swarm, json_path: Path) -> ManagedProcess:
        extra = ["--quiet"] if self.args.quiet else []
        if self.args.external:
            extra += ["--truth-source", "vehicles"]
        if self.args.duration is not None:
            extra += ["--duration", str(self.args.duration)]
        coord = swarm.start_coordinator(self.spec, json_path, [*extra, *self.metrics_args(1)],
                                        echo=self.echo)
        swarm.wait_alive("coordinator", ["coordinator"], 60.0, self.stop)
        return coord

    def start_dashboard(self, swarm: Swarm, report_dir: Path) -> None:
        if importlib.util.find_spec("dashboard") is None or \
                importlib.util.find_spec("dashboard.__main__") is None:
            self.out("  (no dashboard module installed; --dashboard ignored)", flush=True)
            return
        for line in swarm.start_dashboard(self.args.dashboard_port, report_dir):
            self.out(f"  {line}", flush=True)
        try:  # let the page connect before the run starts (bounded)
            swarm.wait_alive("dashboard", 1, 30.0, self.stop)
        except SwarmError as exc:
            self.out(f"  (dashboard not ready: {exc})", flush=True)

    def start_agents(self, swarm: Swarm, mav_ids: list[str]) -> None:
        for aid in self.ids:
            extra = (mavsdk_agent_args(self.scenario, aid, self.args.mavlink_base_port)
                     if aid in mav_ids else [])
            if self.batches:
                extra = [*extra, "--plan-batches", "near" if self.near else "on"]
            extra = [*extra, *self.metrics_args(2 + self.ids.index(aid))]
            if self.recording is not None:
                extra = [*extra, "--publish-inputs"]
            swarm.start_agent(aid, self.spec, extra, nice=self.args.agent_nice,
                              batch=self.args.agent_sched == "batch")
        swarm.wait_alive("agent", self.ids, 60.0 + 2.0 * len(self.ids), self.stop)
        self.out(f"  {len(self.ids)} agents alive", flush=True)

    def start(self, swarm: Swarm, json_path: Path) -> ManagedProcess:
        """Router, sim, coordinator, dashboard (``--dashboard``) and agents, each once the
        one before is alive; returns the coordinator."""
        self.out(f"swarm up: {self.scenario.name}, {self.scenario.n} agents, logs in "
                 f"{swarm.log_dir}", flush=True)
        mav_ids = _mavsdk_ids(self.args, self.ids, self.scenario.name)
        self.write_scenario(swarm.log_dir)
        if self.args.external and not mav_ids:
            raise SwarmError("--external needs --vehicle mavsdk")
        self.recording = self.recording_path(swarm)
        self.start_router(swarm, mav_ids)
        self.start_recorder(swarm)
        if not self.args.external:
            self.start_sim(swarm, mav_ids)
        coord = self.start_coordinator(swarm, json_path)
        if self.args.dashboard:
            self.start_dashboard(swarm, json_path.parent)
        self.start_agents(swarm, mav_ids)
        return coord


class _FlightWatch:
    """What the children use while the coordinator runs: each agent's peak RSS [MB] and the
    first and the latest CPU snapshot in flight (child name -> s, with their times)."""

    def __init__(self) -> None:
        self.rss: dict[str, float] = {}
        self.first_cpu: tuple[float, dict[str, float]] | None = None
        self.last_cpu: tuple[float, dict[str, float]] | None = None

    def sample(self, swarm: Swarm, in_flight: bool) -> None:
        for aid, pid in swarm.agent_pids().items():
            m = rss_mb(pid)
            if m is not None:
                self.rss[aid] = max(self.rss.get(aid, 0.0), m)
        if in_flight:
            snap_t = time.monotonic()
            snap = {n: v for n, c in swarm.children.items() if (v := cpu_s(c.pid)) is not None}
            if self.first_cpu is None:
                self.first_cpu = (snap_t, snap)
            else:
                self.last_cpu = (snap_t, snap)


def _watch_until_done(run: _Run, swarm: Swarm, coord: ManagedProcess) -> _FlightWatch:
    """Sample the children every 0.5 s until the coordinator exits, the launcher is stopped
    or the scenario's duration plus 180 s passed; then make sure the coordinator is gone."""
    watch = _FlightWatch()
    limit = time.monotonic() + run.scenario.duration + 180.0
    while coord.alive() and not run.stop.is_set() and time.monotonic() < limit:
        watch.sample(swarm, bool(run.started))
        run.stop.wait(0.5)
    if coord.alive():
        swarm.stop("coordinator", 10.0)
    try:
        coord.wait(10.0)
    except subprocess.TimeoutExpired:
        coord.kill()
    return watch


def _print_outcome(report: dict[str, Any], json_path: Path, out: Callable[..., None]) -> int:
    """Show the run's summary and warnings; the exit code (0: the run succeeded)."""
    from coordinator.summary import failsafe_times, summary_table

    out(summary_table(report), flush=True)
    if report.get("lost") or report.get("blocked"):
        by = report.get("blocked_by") or {a: "?" for a in report["blocked"]}
        out(f"lost: {', '.join(report['lost']) or '-'}; blocked by a drone nobody moves: "
            f"{', '.join(f'{a} by {b}' for a, b in by.items()) or '-'}", flush=True)
    if report.get("failsafe_brakes"):
        out(f"warning: the sim's failsafe braked live agents' drones {report['failsafe_brakes']} "
            f"times (no command for 0.5 s{failsafe_times(report)}): this machine did not keep "
            f"{report['agents']} agents in real time, and a drone that brakes where its plan "
            "says it flies on is a hazard its neighbours do not expect "
            "(docs/architecture.md, 'Scale')", flush=True)
    out(f"report written to {json_path}", flush=True)
    return 0 if report["success"] else 1


def up(args: argparse.Namespace, stop: threading.Event) -> int:
    """``swarm up``: start the swarm, fly the scenario, extend and summarise its report."""
    import json

    from protocol.files import check_writable, write_json_atomic

    run = _Run(args, stop)
    out = run.out
    scenario = run.scenario
    with Swarm(args.swarm_id, args.port, args.router, args.logs,
               credentials=args.credentials) as swarm:
        json_path = check_writable(Path(args.json) if args.json else swarm.log_dir / "report.json")
        coord = run.start(swarm, json_path)
        watch = _watch_until_done(run, swarm, coord)
        if not json_path.exists():
            out(f"swarm up: no run report (coordinator exited with {coord.returncode}; "
                f"logs in {swarm.log_dir})", flush=True)
            return 1
        report = json.loads(json_path.read_text())
        rss, first_cpu, last_cpu = watch.rss, watch.first_cpu, watch.last_cpu
        report["launcher"] = {
            "agent_rss_mb": rss,
            "agent_rss_mb_mean": sum(rss.values()) / len(rss) if rss else None,
            "log_dir": str(swarm.log_dir),
            "recording": None if run.recording is None else str(run.recording),
        }
        if first_cpu is not None and last_cpu is not None:
            from agent.config import planner_config_for

            report["launcher"]["cpu_in_flight"] = flight_cpu(
                first_cpu[1], last_cpu[1], last_cpu[0] - first_cpu[0],
                planner_config_for(scenario).h)
        write_json_atomic(json_path, report)
        # the run is over: the agents and the sim go first, so that the recorder, the
        # nicest process, has the CPU for its backlog and its footer
        swarm.stop_group(swarm.flight_names(), 10.0)
        if run.recording is not None:
            out(_stop_recorder(swarm, run.recording), flush=True)
        code = _print_outcome(report, json_path, out)
        if args.dashboard and "dashboard" in swarm.children:
            _keep_dashboard(run)
    return code


def _stop_recorder(swarm: Swarm, recording: Path) -> str:
    """Stop the recorder; what its file holds (:func:`coordinator.recorder.file_summary`),
    or that it is missing."""
    from coordinator.recorder import file_summary

    swarm.stop("recorder", 10.0)
    if not recording.is_file():
        return f"recording missing: {recording}"
    return f"recording written to {recording}: {file_summary(recording)}"


def _keep_dashboard(run: _Run) -> None:
    """After the run (the sim and the agents stopped): keep the router and the dashboard
    (the finished run, its report; the next run started from its page) until Ctrl-C."""
    run.out(f"the dashboard stays up on http://127.0.0.1:{run.args.dashboard_port}/ with "
            "this run and its report; fly the next one from its page; Ctrl-C ends it",
            flush=True)
    run.stop.wait()


def build_parser() -> argparse.ArgumentParser:
    p = commandline_parser(
        prog="swarm up",
        description="Fly a scenario with one OS process per agent over Zenoh on this machine: "
        "a router, the sim, the coordinator and the agents (all Zenoh clients of the router, "
        "loopback only). Prints progress and the summary; stops every process on exit. "
        "Exit 0 only when every live, unblocked agent arrived with zero violations.")
    p.add_argument("scenario", nargs="?", help="preset, antipodal:N, random:N:SEED or a "
                   ".toml file (default: paper-8, or antipodal:N with --agents N)")
    p.add_argument("--agents", type=int, help="number of agents (antipodal:N without SCENARIO)")
    p.add_argument("--dashboard", action="store_true",
                   help="also start the dashboard (if the dashboard package is installed); it "
                   "stays up after the run, with the router, until Ctrl-C: the next run can "
                   "be started from its page")
    p.add_argument("--dashboard-port", type=int, default=8000)
    p.add_argument("--vehicle", choices=["sim", "mavsdk"], default="sim",
                   help="mavsdk: the sim serves its drones as PX4-like MAVLink vehicles and "
                   "the agents fly them through MAVSDK (default sim: setpoints over Zenoh)")
    p.add_argument("--mavsdk-ids", metavar="IDS",
                   help="with --vehicle mavsdk: only these agents (comma-separated) fly "
                   "through MAVSDK, the others over Zenoh (a mixed swarm)")
    p.add_argument("--mavlink-base-port", type=int, default=14540, metavar="BASE",
                   help="UDP port of drone 0's MAVLink endpoint (drone i: BASE+i)")
    p.add_argument("--external", action="store_true",
                   help="with --vehicle mavsdk: start no sim; fly the autopilots already "
                   "sending to udp BASE+i (swarm emulate, PX4 SITL, real drones) and report "
                   "from their telemetry")
    p.add_argument("--ekf-origin-offset", type=float, default=0.0, metavar="M",
                   help="with --vehicle mavsdk: each MAVLink vehicle's local NED origin lies M "
                   "metres from where it sits (the agents find it from GPS; default 0)")
    p.add_argument("--router", metavar="ENDPOINT",
                   help="use this running router instead of starting one")
    p.add_argument("--credentials", metavar="DIR",
                   help="with --router: that router's credentials folder (swarm credentials); "
                   "each process logs in with its own client file from it")
    p.add_argument("--port", type=int, help="port of the started router (default: a free one)")
    p.add_argument("--json", metavar="FILE", help="write the run report here (atomically)")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    p.add_argument("--logs", metavar="DIR", help="folder for the processes' logs")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    rec = p.add_mutually_exclusive_group()
    rec.add_argument("--record", metavar="FILE",
                     help="write the flight recording (MCAP: every message, the scenario, "
                     "the events, Foxglove scenes) here (default: run.mcap in the log folder)")
    rec.add_argument("--no-record", action="store_true",
                     help="no flight recording (and the agents do not publish their "
                     "planner's inputs)")
    p.add_argument("--plan-batches", choices=["auto", "on", "near", "off"], default="auto",
                   help=f"on: the router sends the plans on in one batch every {DEFAULT_BATCH_S:g} s "
                   "and the agents read those instead of one message per plan (far fewer "
                   f"messages, plans up to {DEFAULT_BATCH_S:g} s older); near: each agent gets its "
                   "own batch, with only the plans that can constrain it (its cost stays "
                   "flat in the swarm's size); auto (default): on from "
                   f"{BATCH_FROM_N} agents with the router swarm up starts, where one "
                   "machine's CPU is the limit (docs/benchmarks.md: the largest swarm "
                   "that kept real time, with and without batches)")
    p.add_argument("--agent-state-hz", default="auto", metavar="HZ",
                   help="rate at which the router forwards each drone's state to its agent "
                   "(the sim publishes it at 50 Hz; an agent reads one per 0.2 s period): "
                   f"5..50, all, or auto: {AGENT_STATE_HZ:g} Hz with plan batches, else all. "
                   "Each state is a zenoh message the agent's receive threads wake for "
                   "(docs/architecture.md, 'Scale')")
    p.add_argument("--agent-nice", type=int, default=AGENT_NICE, metavar="N",
                   help=f"run the agents N nicer (lower CPU priority, 0..19) than the router, "
                   f"sim and coordinator (default {AGENT_NICE}): on one machine the simulated "
                   "world and network keep real time when the agents need more CPU than "
                   "there is; 0: all equal")
    p.add_argument("--agent-sched", choices=("batch", "normal"), default=AGENT_SCHED,
                   help=f"the agents' Linux scheduling policy (default {AGENT_SCHED}): batch "
                   "(SCHED_BATCH, through chrt) lets each agent run its period through "
                   "instead of being preempted by every agent that wakes, which costs "
                   "less CPU when there are many; normal: like any process")
    p.add_argument("--metrics-base-port", type=int, metavar="BASE",
                   help="serve each process's Prometheus metrics on loopback: the sim on "
                   "BASE, the coordinator on BASE+1, agent i on BASE+2+i, the router after "
                   "the N agents on BASE+2+N (default: off)")
    add_plant_arguments(p)  # set the scenario's [plant] keys for every process
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args)
    for name in ("json", "logs", "credentials", "record"):  # the children run in the project's
        if getattr(args, name):
            setattr(args, name, str(Path(getattr(args, name)).absolute()))
    with stop_on_signals() as stop:
        try:
            return up(args, stop)
        except SwarmError as exc:
            print(f"swarm up: error: {exc}", file=sys.stderr, flush=True)
            return 130 if stop.is_set() else 2


if __name__ == "__main__":
    sys.exit(main())
