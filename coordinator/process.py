"""`swarm coordinator`: runs one scenario over Zenoh and writes the run report.

1. Loads the scenario; publishes each agent's :class:`Mission` (goal, start, r_min, bounds)
   on ``mission/<id>`` every second before the start, every 5 s in flight from 5 s after
   it, and at once when an agent joins (late joiners pick it up). Agents take missions and
   controls from this sender id only.
2. Waits on liveliness tokens (``alive/sim/*`` and ``alive/agent/<id>`` of every expected
   agent; never on sleeps), then on each expected agent's telemetry showing it ready (three
   periods in a row, each on time, planning with a plan of every other, none older than
   ``ready_plan_age_s``; at most ``ready_timeout_s``), then publishes :class:`Control`
   ``start``, again about once a second while flying, unless the dashboard said ``stop``,
   ``hold`` or ``land`` (its buttons, ``swarm control``) until it says ``start``.
   A ``Mission`` for an agent from the dashboard (sender ``dashboard``) is adopted: its
   goal replaces the scenario's in what the coordinator republishes and in the arrival
   check (an arrival at the old goal is forgotten, arrival at the new one is counted).
3. Watches the sim's ground truth (:class:`Truth`: min distance, violations, failsafe,
   positions, from which arrival is computed against the scenario's goals) and the agents'
   telemetry; publishes :class:`RunStatus` at 2 Hz.
4. Ends when every agent arrived, is lost (liveliness gone for ``lost_grace_s``, or its
   telemetry says its vehicle is lost) or is blocked by a lost, grounded or landed drone
   on its goal (:func:`coordinator.report.blocker_of`), or when
   the scenario's duration runs out; publishes ``stop``, writes the report
   (:mod:`coordinator.report`) atomically and exits 0 only on success.

The run's state and transitions are a :class:`~coordinator.run_state.RunMachine`, which does
no I/O; :class:`Coordinator` is its Zenoh shell, and :func:`main` the command line.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from coordinator.run_state import NAME, RunMachine
from coordinator.vehicle_truth import VehicleTruth
from protocol import keys
from protocol.clock import to_ns
from protocol.codec import DropCounter, SampleDecoder, decode_from_key, drop_reason, encode
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.datagram import DatagramLink, relay_address, unpack
from protocol.errors import ProtocolError, SwarmError
from protocol.files import check_writable, write_json_atomic
from protocol.messages import (
    NO_PAIR_M,
    Command,
    Control,
    Mission,
    Plan,
    RunStatus,
    State,
    Telemetry,
    Truth,
)
from protocol.metrics import MetricsServer, add_metrics_arguments, metrics_endpoint
from protocol.plan_keys import load_member_key
from protocol.plausible import Plausible
from protocol.scenario import Scenario, resolve_scenario
from protocol.sequence import seq_plausible
from protocol.session import (
    ZenohConfig,
    add_zenoh_arguments,
    drain,
    open_session,
    zenoh_config_from_args,
)
from protocol.signals import stop_on_signals

__all__ = ["Coordinator", "CoordinatorConfig", "run"]

log = logging.getLogger("coordinator")
STEERING_SENDERS = frozenset({"dashboard"})  # whose missions for an agent are adopted
STATE_BUFFER = 1024  # vehicle states zenoh holds between two loop ticks (50 Hz per agent)
TRUTH_BUFFER = 16  # truth samples zenoh holds between two loop ticks (the newest is used)
TELEMETRY_BUFFER = 16384  # telemetry samples held between two ticks (64 agents: ~7 a tick)


@dataclass(frozen=True)
class CoordinatorConfig:
    scenario: str = "paper-8"
    swarm: str = "default"
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        mode="client", connect=["tcp/127.0.0.1:7447"]))
    json_path: str | None = None
    start_with: tuple[str, ...] | None = None  # start when these are alive (default: all)
    duration_s: float | None = None  # override the scenario's duration
    wait_timeout_s: float = 120.0  # give up if the run cannot start within this
    # Once every expected agent is alive, wait (on their telemetry) up to ready_timeout_s
    # for each to plan with fresh plans of all the others; then start anyway, saying who
    # was not ready. 0: start as soon as they are alive.
    ready_timeout_s: float = 20.0
    ready_plan_age_s: float = 1.0
    lost_grace_s: float = 5.0  # an agent lost this recently may still come back: wait
    quiet: bool = False
    plan_relay: tuple[str, int] | None = None  # also hear agents on the datagram path
    # "sim": the sim's ground truth; "vehicles": no sim, the figures from the agents' relayed
    # vehicle states (coordinator.vehicle_truth)
    truth_source: str = "sim"
    metrics_port: int | None = None  # serve Prometheus metrics here (None: off; 0: any)
    metrics_host: str = "127.0.0.1"


class Coordinator:
    """The coordinator's Zenoh shell around a :class:`~coordinator.run_state.RunMachine`:
    subscriptions decode what arrives and hand it to :attr:`machine`; :meth:`run` loops,
    publishing what the machine asks for, and returns the report."""

    def __init__(self, cfg: CoordinatorConfig, scenario: Scenario, session: zenoh.Session,
                 clock: Callable[[], float] = time.time,
                 out: Callable[[str], None] = print,
                 datagrams: DatagramLink | None = None) -> None:
        self.cfg = cfg
        self.datagrams = datagrams
        self.session = session
        self.clock = clock
        self.out = out
        self.drops = DropCounter(NAME)
        self._decode = SampleDecoder(cfg.swarm, self.drops)
        # what arrives must lie in the scenario's volume (with a margin; a goal set from
        # the dashboard inside it), move at a drone's speeds and carry a stamp near now
        self._plausible = Plausible(scenario.bounds_min, scenario.bounds_max, clock=clock)
        self._goal_volume = Plausible(scenario.bounds_min, scenario.bounds_max, margin_m=0.0,
                                      clock=clock)
        self.machine = RunMachine(cfg, scenario, clock, out, self.drops)
        self._truth: Truth | None = None
        self._seq = {"mission": 0, "control": 0, "status": 0}
        self._start_paused = False  # the dashboard said stop, hold or land: no start repeats
        sw = cfg.swarm
        lv = session.liveliness()
        # Truth (50 Hz) and telemetry (every agent, 5 Hz each) wait in ring buffers held by
        # zenoh until the loop drains them (:meth:`_poll`): a Python callback per sample
        # costs a thread hand-off each, most of this process's CPU at 64 agents.
        # the sim's truth, or (no sim) the agents' vehicle states to make it from
        self._vehicles = (VehicleTruth(self.machine.ids, scenario.r_min)
                          if cfg.truth_source == "vehicles" else None)
        self.machine.sim_alive = self._vehicles is not None  # no sim to wait for
        self._truth_sub = session.declare_subscriber(
            keys.truth_key(sw) if self._vehicles is None else keys.all_states_key(sw),
            zenoh.handlers.RingChannel(TRUTH_BUFFER if self._vehicles is None
                                       else STATE_BUFFER))
        self._telemetry_sub = session.declare_subscriber(
            keys.all_telemetry_key(sw), zenoh.handlers.RingChannel(TELEMETRY_BUFFER))
        self._decl: list[Any] = [
            self._truth_sub,
            self._telemetry_sub,
            session.declare_subscriber(keys.all_missions_key(sw), self._on_mission),
            session.declare_subscriber(keys.control_key(sw), self._on_control),
            lv.declare_subscriber(keys.all_alive_key(sw, keys.Role.AGENT), self._on_agent_alive,
                                  history=True),
            lv.declare_subscriber(keys.all_alive_key(sw, keys.Role.SIM), self._on_sim_alive,
                                  history=True),
        ]

    # ------------------------------------------------------------------ inputs
    def _admit(self, msg: Any, what: str) -> bool:
        """Whether ``msg`` is plausible (:class:`~protocol.plausible.Plausible`); a refused
        one is counted (reason ``implausible``) and logged with why."""
        why = self._plausible.check(msg)
        if why is not None:
            self.drops.drop("implausible", f"{what} from {msg.sender!r}: {why}")
        return why is None

    def _take(self, take: Callable[[Any], None], msg: Any, what: str) -> None:
        """``take(msg)``; an exception it raises is counted (reason ``failed``) and logged,
        never let out: no input ends the coordinator."""
        try:
            take(msg)
        except Exception as exc:
            self.drops.drop("failed", f"{what} from {msg.sender!r}: {type(exc).__name__}: "
                            f"{exc}")

    def _poll(self) -> None:
        """Take the telemetry that arrived since the last call, in order, and the newest
        valid truth (the machine uses only the newest; the sim's minimum distance and
        violation count are its own running figures)."""
        for sample in drain(self._telemetry_sub):
            msg: Telemetry | None = self._decode(sample, Telemetry)
            if msg is not None and self._admit(msg, "telemetry"):
                self._take_telemetry(msg, "telemetry")
        if self._vehicles is not None:
            self._poll_vehicles()
            return
        for sample in reversed(list(drain(self._truth_sub))):
            truth = self._decode(sample, Truth)
            if truth is not None and self._admit(truth, "truth"):
                self._truth = truth
                break
        if self._truth is not None:
            self._take(self.machine.take_truth, self._truth, "truth")

    def _poll_vehicles(self) -> None:
        """The agents' relayed vehicle states since the last call, as one truth sample."""
        assert self._vehicles is not None
        for sample in drain(self._truth_sub):
            msg = self._decode(sample, State)
            if msg is not None and self._admit(msg, "state"):
                self._vehicles.take(msg)
        truth = self._vehicles.truth(self.clock())
        if truth is not None:
            self._take(self.machine.take_truth, truth, "vehicle truth")

    def _on_mission(self, sample: zenoh.Sample) -> None:
        """Adopt a goal set from the dashboard (our own missions come back here too)."""
        msg: Mission | None = self._decode(sample, Mission)
        if msg is None or msg.sender not in STEERING_SENDERS or not self._admit(msg, "mission"):
            return
        why = self._goal_volume.positions(msg.goal_m, "goal")
        if why is not None:
            self.drops.drop("implausible", f"mission from {msg.sender!r}: {why}")
            return
        try:
            aid = keys.agent_id_from_key(str(sample.key_expr), self.cfg.swarm)
        except ProtocolError:
            return
        self._take(lambda m: self.machine.adopt_goal(aid, m), msg, "mission")

    def _on_control(self, sample: zenoh.Sample) -> None:
        """A stop, hold or land from the dashboard (its buttons, ``swarm control``) pauses
        the repeated ``start``, so the swarm stays as told; its ``start`` resumes it."""
        msg: Control | None = self._decode(sample, Control)
        if msg is None or msg.sender not in STEERING_SENDERS or not self._admit(msg, "control"):
            return
        paused = msg.command != Command.START
        if paused != self._start_paused:
            self.out(f"the dashboard said {msg.command}: start "
                     f"{'paused' if paused else 'resumed'}")
        self._start_paused = paused

    def _take_telemetry(self, msg: Telemetry, what: str) -> None:
        """Telemetry to the run machine unless its seq is one no agent can have yet
        (protocol.sequence: a forged one must not silence the agent's telemetry)."""
        if seq_plausible(msg.seq, self.clock()):
            self._take(self.machine.take_telemetry, msg, what)
        else:
            self.drops.drop("seq", f"{msg.sender}: implausible telemetry seq {msg.seq}")

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        try:
            aid = keys.agent_id_from_key(str(sample.key_expr), self.cfg.swarm)
        except ProtocolError as exc:
            self.drops.drop("invalid", str(exc))
            return
        self.machine.agent_alive(aid, sample.kind != zenoh.SampleKind.DELETE)

    def _on_sim_alive(self, sample: zenoh.Sample) -> None:
        self.machine.sim_alive = sample.kind == zenoh.SampleKind.PUT

    def _poll_datagrams(self) -> None:
        """Telemetry and plans that came on the datagram path (protocol.datagram).

        Telemetry counts like zenoh's (the sequence number drops a second copy). A plan made
        after an agent's liveliness vanished means that agent is alive, its zenoh session
        is what broke (on a lossy radio a lease expires while datagrams still pass): it is
        alive again until its liveliness vanishes again. A plan made before the loss (the
        last ones of a killed agent, still in flight) revives nothing."""
        if self.datagrams is None:
            return
        for data in self.datagrams.drain():
            try:
                frame = unpack(data)
                key = frame.key
                if key.endswith("/plan"):
                    if not self.machine.is_lost(keys.agent_id_from_key(key, self.cfg.swarm)):
                        continue  # only a lost agent's plans matter here: skip decoding
                elif not key.endswith("/telemetry"):
                    continue
                msg = decode_from_key(key, frame.payload, None, self.cfg.swarm)
            except ProtocolError as exc:
                self.drops.drop(drop_reason(exc), f"datagram: {exc}")
                continue
            if isinstance(msg, Telemetry) and self._admit(msg, "datagram telemetry"):
                self._take_telemetry(msg, "datagram telemetry")
            elif isinstance(msg, Plan) and self._admit(msg, "datagram plan"):
                self._take(self.machine.revive, msg, "datagram plan")

    # ------------------------------------------------------------------ publishing
    def _put(self, key: str, msg: Any) -> None:
        self.session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.DROP)

    def _publish_missions(self, now: float) -> None:
        self._seq["mission"] += 1
        stamp = to_ns(now)
        ids = self.machine.ids
        for aid, m in zip(ids, self.machine.missions(), strict=True):
            msg = Mission(sender=NAME, seq=self._seq["mission"], stamp_ns=stamp, goal_m=m.goal_m,
                          start_m=m.start_m, r_min_m=m.r_min_m, bounds_min_m=m.bounds_min_m,
                          bounds_max_m=m.bounds_max_m)
            self._put(keys.mission_key(self.cfg.swarm, aid), msg)

    def _publish_control(self, now: float, command: Command) -> None:
        self._seq["control"] += 1
        self._put(keys.control_key(self.cfg.swarm),
                  Control(sender=NAME, seq=self._seq["control"], stamp_ns=to_ns(now),
                          command=command))

    def _publish_status(self, now: float) -> None:
        rec = self.machine.rec
        self._seq["status"] += 1
        alive = sum(s.alive for s in rec.agents.values())
        arrived = sum(s.arrival_time_s is not None for s in rec.agents.values())
        dmin = rec.min_distance_m if np.isfinite(rec.min_distance_m) else NO_PAIR_M
        self._put(keys.status_key(self.cfg.swarm), RunStatus(
            sender=NAME, seq=self._seq["status"], stamp_ns=to_ns(now), phase=self.machine.phase,
            alive=alive, expected=len(self.machine.ids), arrived=arrived,
            min_distance_m=min(dmin, NO_PAIR_M), elapsed_s=max(0.0, rec.elapsed_s),
            message=self.machine.status_message()[:1024]))

    # ------------------------------------------------------------------ run
    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Wait for the swarm, fly, end; returns the report."""
        m = self.machine
        self._decl.append(self.session.liveliness().declare_token(
            keys.alive_key(self.cfg.swarm, keys.Role.COORDINATOR, NAME)))
        self.out(f"coordinator ready: {m.scenario.name}, waiting for the sim and "
                 f"{len(m.expected())} agents")
        m.begin(self.clock())
        while not stop.is_set():
            now = self.clock()
            if m.missions_due(now):
                self._publish_missions(now)
            self._poll()
            self._poll_datagrams()
            step = m.step(now)
            if step.control and not self._start_paused:
                self._publish_control(now, Command.START)
            if step.ended:
                break
            if step.status:
                self._publish_status(now)
            stop.wait(0.02)
        if stop.is_set():
            m.interrupt()
        return self._finish()

    def _finish(self) -> dict[str, Any]:
        """Take the last truth, stop the swarm, publish the final status and the report."""
        now = self.clock()
        self._poll()
        for _ in range(3):
            self._publish_control(now, Command.STOP)
        report = self.machine.report()
        report["truth_source"] = self.cfg.truth_source
        self._publish_status(now)
        self.session.put(keys.report_key(self.cfg.swarm), json.dumps(
            {k: v for k, v in report.items() if k != "trajectory_10hz"}).encode())
        return report

    def close(self) -> None:
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decl.clear()


def run(cfg: CoordinatorConfig) -> int:
    """Coordinate one run (main thread); exit code 0 only on success."""
    if cfg.json_path:
        check_writable(cfg.json_path)  # before anything flies, not after the flight
    scenario = resolve_scenario(cfg.scenario)
    if cfg.start_with:
        for a in cfg.start_with:
            scenario.agent(a)
    with stop_on_signals() as stop, open_session(cfg.zenoh) as session:
        datagrams = (None if cfg.plan_relay is None
                     else DatagramLink(cfg.plan_relay, copies=1,
                                       member=load_member_key(expect=keys.COORDINATOR_ID)))
        coord = Coordinator(cfg, scenario, session, out=lambda s: print(s, flush=True),
                            datagrams=datagrams)
        try:
            with _metrics(cfg, coord):
                report = coord.run(stop)
        finally:
            coord.close()
            if datagrams is not None:
                datagrams.close()
    if cfg.json_path:
        try:
            write_json_atomic(cfg.json_path, report)
        except OSError as exc:
            raise SwarmError(f"report path {cfg.json_path}: cannot write the report "
                             f"({exc.strerror or exc})") from None
    print(finished_line(report), flush=True)
    return 0 if report["success"] else 1


def _metrics(cfg: CoordinatorConfig, coord: Coordinator) -> contextlib.AbstractContextManager[
        Any]:
    """The coordinator's metrics served while it runs (``cfg.metrics_port``), or nothing."""
    if cfg.metrics_port is None:
        return contextlib.nullcontext()
    from coordinator.metrics import coordinator_registry

    return MetricsServer(coordinator_registry(coord.machine), cfg.metrics_port,
                         cfg.metrics_host)


def finished_line(report: dict[str, Any]) -> str:
    """The run's one-line verdict (``-`` for what a run did not measure: a one-agent run
    has no pair, so no minimum distance)."""
    term, dmin = report["termination_time_s"], report["min_distance_m"]
    return (f"run finished: {'SUCCESS' if report['success'] else 'FAILED'} "
            f"({report['message']}), arrived {report['arrived']}/{report['agents']}, "
            f"termination {'-' if term is None else f'{term:.2f} s'}, min distance "
            f"{'-' if dmin is None else f'{dmin:.3f} m'}, violations {report['violations']}")


def main(argv: list[str] | None = None) -> int:
    p = commandline_parser(
        prog="swarm coordinator",
        description="Hand every agent of a scenario its mission, start the run once the sim "
        "and every expected agent are alive (liveliness tokens) and ready (their telemetry: "
        "planning with fresh plans of all the others), stop it when all arrived "
        "or the duration ran out, and write the run report. Exit 0 only on success.")
    p.add_argument("scenario", nargs="?", default="paper-8")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--json", metavar="FILE", help="write the run report here (atomically)")
    p.add_argument("--start-with", metavar="IDS",
                   help="start once these agents (comma-separated) are alive; the others "
                   "join late (default: all of them)")
    p.add_argument("--duration", type=float, help="override the scenario's duration [s]")
    p.add_argument("--wait-timeout", type=float, default=120.0,
                   help="fail if the run cannot start within this [s]")
    p.add_argument("--ready-timeout", type=float, default=20.0, metavar="S",
                   help="once every expected agent is alive, wait up to this long [s] for "
                   "each one's telemetry to show it planning with a plan of every other, "
                   "none older than --ready-plan-age, then start anyway and name who was "
                   "not ready; 0: start as soon as they are alive (default 20)")
    p.add_argument("--ready-plan-age", type=float, default=1.0, metavar="S",
                   help="the oldest neighbour plan a ready agent may use [s] (default 1)")
    p.add_argument("--lost-grace", type=float, default=5.0, metavar="S",
                   help="an agent whose liveliness vanished counts as lost for the end of "
                   "the run only after this long [s]: a lease that expired on a lossy link "
                   "comes back when its session reconnects (default 5)")
    p.add_argument("--truth-source", choices=["sim", "vehicles"], default="sim",
                   help="vehicles: no sim; start once the agents are ready and take positions, "
                   "minimum distance and violations from their vehicles' relayed states "
                   "(default sim: the sim's ground truth)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--plan-relay", metavar="HOST:PORT", default=None,
                   help="also hear the agents on the datagram path (swarm router "
                   "--plan-relay): their telemetry, and their plans as a sign of life when "
                   "a lossy radio broke their zenoh session")
    add_zenoh_arguments(p)
    add_metrics_arguments(p)
    args = p.parse_args(argv)
    setup_logging(args)
    try:
        if not (math.isfinite(args.ready_timeout) and args.ready_timeout >= 0):
            raise SwarmError(f"--ready-timeout: {args.ready_timeout} must be >= 0")
        if not (math.isfinite(args.ready_plan_age) and args.ready_plan_age > 0):
            raise SwarmError(f"--ready-plan-age: {args.ready_plan_age} must be > 0")
        zc = zenoh_config_from_args(args)
        relay = relay_address(args.plan_relay)
        start_with = tuple(a for a in args.start_with.split(",") if a) if args.start_with \
            else None
        metrics_port, metrics_host = metrics_endpoint(args)
        cfg = CoordinatorConfig(scenario=args.scenario, swarm=args.swarm_id, zenoh=zc,
                                json_path=args.json, start_with=start_with,
                                duration_s=args.duration, wait_timeout_s=args.wait_timeout,
                                ready_timeout_s=args.ready_timeout,
                                ready_plan_age_s=args.ready_plan_age,
                                lost_grace_s=args.lost_grace, quiet=args.quiet,
                                plan_relay=relay, truth_source=args.truth_source,
                                metrics_port=metrics_port, metrics_host=metrics_host)
        return run(cfg)
    except SwarmError as exc:
        print(f"swarm coordinator: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
