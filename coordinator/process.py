"""`swarm coordinator`: runs one scenario over Zenoh and writes the run report.

1. Loads the scenario; publishes each agent's :class:`Mission` (goal, start, r_min, bounds)
   on ``mission/<id>`` every second before the start, every 5 s in flight from 5 s after
   it, and at once when an agent joins (late joiners pick it up; the
   sim places a drone that has not flown yet at the mission's start).
2. Waits on liveliness tokens (``alive/sim/*`` and ``alive/agent/<id>`` of every expected
   agent; never on sleeps), then on each expected agent's telemetry showing it ready (three
   periods in a row, each on time, planning with a plan of every other, none older than
   ``ready_plan_age_s``; at most ``ready_timeout_s``), then publishes :class:`Control`
   ``start``, again about once a second while flying.
   A ``Mission`` for an agent from the dashboard (sender ``dashboard``) is adopted: its
   goal replaces the scenario's in what the coordinator republishes and in the arrival
   check (an arrival at the old goal is forgotten, arrival at the new one is counted).
3. Watches the sim's ground truth (:class:`Truth`: min distance, violations, failsafe,
   positions, from which arrival is computed against the scenario's goals) and the agents'
   telemetry; publishes :class:`RunStatus` at 2 Hz.
4. Ends when every agent arrived, is lost (liveliness gone for ``lost_grace_s``, or its
   telemetry says its vehicle is lost) or is blocked by a lost drone on its goal, or when
   the scenario's duration runs out; publishes ``stop``, writes the report
   (:mod:`coordinator.report`) atomically and exits 0 only on success.
"""

from __future__ import annotations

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

from coordinator.report import AgentStats, RunRecord, build_report, done
from protocol import keys
from protocol.codec import DropCounter, decode_from_key, decode_sample, drop_reason, encode
from protocol.datagram import DatagramLink, relay_address, unpack
from protocol.errors import ProtocolError, SwarmError
from protocol.files import write_json_atomic
from protocol.messages import (
    Command,
    Control,
    Mission,
    Phase,
    Plan,
    RunStatus,
    Telemetry,
    Truth,
)
from protocol.scenario import Scenario, resolve_scenario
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
NAME = "coordinator"
STEERING_SENDERS = frozenset({"dashboard"})  # whose missions for an agent are adopted
# Every agent's mission is republished this often [s] while the coordinator waits for the
# swarm, and, once it flies, this much less often (the agents have theirs and plans replace
# the starts; every agent receives every mission, N^2 messages a period); a goal change or
# an agent (re)appearing publishes them at once, at most every MISSION_MIN_GAP_S.
TRUTH_BUFFER = 16  # truth samples zenoh holds between two loop ticks (the newest is used)
TELEMETRY_BUFFER = 16384  # telemetry samples held between two ticks (64 agents: ~7 a tick)
MISSION_PERIOD_S = 1.0
MISSION_PERIOD_FLYING_S = 5.0
MISSION_MIN_GAP_S = 0.2
# An agent is ready to fly once this many telemetries in a row (a period each) showed it
# planning with a plan of every other expected agent, none older than ready_plan_age_s,
# and keeping its period: each came within READY_GAP_S of the one before, with no period
# missed in between, and the last is at most READY_GAP_S old. Without the period rule a
# 64-agent run started while agents were still stalling in the launch storm: in two of
# three such runs a third and nearly half of the failsafe brakes came in the first second.
READY_STREAK = 3
READY_GAP_S = 0.35  # the period (0.2 s) and some jitter, well inside the failsafe's 0.5 s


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


class Coordinator:
    """The coordinator's state and Zenoh endpoints; :meth:`run` drives one run."""

    def __init__(self, cfg: CoordinatorConfig, scenario: Scenario, session: zenoh.Session,
                 clock: Callable[[], float] = time.time,
                 out: Callable[[str], None] = print,
                 datagrams: DatagramLink | None = None) -> None:
        self.cfg = cfg
        self.datagrams = datagrams
        self._lost_wall: dict[str, float] = {}  # agent -> when its liveliness vanished [s]
        self.scenario = scenario
        self.session = session
        self.clock = clock
        self.out = out
        self.ids = [a.id for a in scenario.agents]
        self.goals = np.array(scenario.goals(), dtype=float)
        self.goal_changes: list[tuple[str, list[float], str]] = []
        self.lock = threading.Lock()
        self._missions_due = threading.Event()  # publish the missions now (goal, join)
        self.drops = DropCounter(NAME)
        self.rec = RunRecord(
            scenario=scenario.name, ids=self.ids, goals=self.goals, r_min=scenario.r_min,
            agents={a: AgentStats(a) for a in self.ids},
            duration_s=cfg.duration_s if cfg.duration_s is not None else scenario.duration)
        self.sim_alive = False
        self.phase = Phase.WAITING
        # per agent, before the start: (ready telemetries in a row, when the last came, its
        # sequence number, its missed periods)
        self._ready: dict[str, tuple[int, float, int, int]] = {}
        self.ready_wait_s: float | None = None  # from all alive to the start [s]
        self.not_ready: list[str] = []  # expected agents not ready when the wait ran out
        self._truth: Truth | None = None
        self._truth_n = 0
        self._sim_restarts = 0  # the sim's truth sequence went back: a new sim process
        self._violations_before = 0  # violations counted by the sims before the current one
        self._violations_now = 0
        self._seq = {"mission": 0, "control": 0, "status": 0}
        sw = cfg.swarm
        lv = session.liveliness()
        # Truth (50 Hz) and telemetry (every agent, 5 Hz each) wait in ring buffers held by
        # zenoh until the loop drains them (:meth:`_poll`): a Python callback per sample
        # costs a thread hand-off each, which at 64 agents was most of this process's CPU.
        self._truth_sub = session.declare_subscriber(keys.truth_key(sw),
                                                     zenoh.handlers.RingChannel(TRUTH_BUFFER))
        self._telemetry_sub = session.declare_subscriber(
            keys.all_telemetry_key(sw), zenoh.handlers.RingChannel(TELEMETRY_BUFFER))
        self._decl: list[Any] = [
            self._truth_sub,
            self._telemetry_sub,
            session.declare_subscriber(keys.all_missions_key(sw), self._on_mission),
            lv.declare_subscriber(keys.all_alive_key(sw, keys.Role.AGENT), self._on_agent_alive,
                                  history=True),
            lv.declare_subscriber(keys.all_alive_key(sw, keys.Role.SIM), self._on_sim_alive,
                                  history=True),
        ]
        self._missions = [
            Mission(sender=NAME, seq=0, stamp_ns=0, goal_m=np.asarray(a.goal),
                    start_m=np.asarray(a.start), r_min_m=scenario.r_min,
                    bounds_min_m=np.asarray(scenario.bounds_min),
                    bounds_max_m=np.asarray(scenario.bounds_max))
            for a in scenario.agents
        ]

    # ------------------------------------------------------------------ callbacks
    def _decode(self, sample: zenoh.Sample, expected: type) -> Any:
        return decode_sample(sample, expected, self.cfg.swarm, self.drops)

    def _poll(self) -> None:
        """Take the telemetry that arrived since the last call, in order, and the newest
        valid truth (the loop uses only the newest; the sim's minimum distance and
        violation count are its own running figures)."""
        for sample in drain(self._telemetry_sub):
            self._on_telemetry(sample)
        for sample in reversed(list(drain(self._truth_sub))):
            msg = self._decode(sample, Truth)
            if msg is not None:
                self._truth = msg
                break

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        msg: Telemetry | None = self._decode(sample, Telemetry)
        if msg is not None:
            self._take_telemetry(msg)

    def _take_telemetry(self, msg: Telemetry) -> None:
        st = self.rec.agents.get(msg.sender)
        if st is None:
            self.drops.drop("unknown", f"telemetry from {msg.sender!r}, not in the scenario")
            return
        with self.lock:
            if self.phase == Phase.FLYING:
                st.add(msg)
            elif self.phase == Phase.WAITING:
                streak, last, seq, missed = self._ready.get(msg.sender, (0, -math.inf, -1, 0))
                if msg.seq <= seq:
                    return  # a copy (the datagram path) or older: one period counts once
                now = self.clock()
                ok = (msg.neighbours >= len(self.expected()) - 1
                      and msg.oldest_plan_age_s <= self.cfg.ready_plan_age_s)
                on_time = now - last <= READY_GAP_S and msg.missed_periods == missed
                streak = (streak + 1 if on_time else 1) if ok else 0
                self._ready[msg.sender] = (streak, now, msg.seq, msg.missed_periods)

    def _unready(self, now: float) -> list[str]:
        """Expected agents not (or no longer) ready to fly: their telemetry has not shown
        them planning with fresh plans of every other expected agent, period after period
        (:data:`READY_STREAK`, :data:`READY_GAP_S`)."""
        with self.lock:
            return [a for a in self.expected()
                    if (r := self._ready.get(a)) is None or r[0] < READY_STREAK
                    or now - r[1] > READY_GAP_S]

    def _on_mission(self, sample: zenoh.Sample) -> None:
        """Adopt a goal set from the dashboard (our own missions come back here too)."""
        msg: Mission | None = self._decode(sample, Mission)
        if msg is None or msg.sender not in STEERING_SENDERS:
            return
        try:
            aid = keys.agent_id_from_key(str(sample.key_expr), self.cfg.swarm)
        except ProtocolError:
            return
        if aid not in self.ids:
            self.drops.drop("unknown", f"mission for {aid!r}, not in the scenario")
            return
        n = self.ids.index(aid)
        goal = np.asarray(msg.goal_m, dtype=float)
        with self.lock:
            if np.allclose(self.goals[n], goal):
                return
            m = self._missions[n]
            self._missions[n] = Mission(sender=NAME, seq=m.seq, stamp_ns=m.stamp_ns,
                                        goal_m=goal, start_m=m.start_m, r_min_m=m.r_min_m,
                                        bounds_min_m=m.bounds_min_m,
                                        bounds_max_m=m.bounds_max_m)
            self.goals[n] = goal
            self.rec.goals[n] = goal
            self.rec.agents[aid].arrival_time_s = None
            self.goal_changes.append((aid, goal.round(3).tolist(), msg.sender))
        self._missions_due.set()
        self.out(f"goal of {aid} set to {goal.round(3).tolist()} by {msg.sender}")

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        try:
            aid = keys.agent_id_from_key(str(sample.key_expr), self.cfg.swarm)
        except ProtocolError as exc:
            self.drops.drop("invalid", str(exc))
            return
        st = self.rec.agents.get(aid)
        if st is None:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                st.alive = False
                self._lost_wall[aid] = self.clock()
                st.seen = True  # a token that vanished existed, even if its PUT was missed
                if self.rec.started_at is not None:
                    st.lost_at_s = self.clock() - self.rec.started_at
            else:
                if not st.seen:
                    t0 = self.rec.started_at
                    st.joined_at_s = 0.0 if t0 is None else self.clock() - t0
                st.alive = st.seen = True
                st.lost_at_s = None
                self._lost_wall.pop(aid, None)
        if sample.kind != zenoh.SampleKind.DELETE:
            self._missions_due.set()  # a joining agent gets its mission without waiting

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
                key, payload = unpack(data)
                if key.endswith("/plan"):
                    if keys.agent_id_from_key(key, self.cfg.swarm) not in self._lost_wall:
                        continue  # only a lost agent's plans matter here: skip decoding
                elif not key.endswith("/telemetry"):
                    continue
                msg = decode_from_key(key, payload, None, self.cfg.swarm)
            except ProtocolError as exc:
                self.drops.drop(drop_reason(exc), f"datagram: {exc}")
                continue
            if isinstance(msg, Telemetry):
                self._take_telemetry(msg)
            elif isinstance(msg, Plan):
                self._revive(msg)

    def _revive(self, plan: Plan) -> None:
        st = self.rec.agents.get(plan.sender)
        lost = self._lost_wall.get(plan.sender)
        if st is None or st.alive or lost is None or plan.t0_ns / 1e9 <= lost:
            return
        with self.lock:
            st.alive = True
            st.lost_at_s = None
            st.revived += 1
        self._lost_wall.pop(plan.sender, None)
        self.out(f"{plan.sender}: liveliness lost but its plans still come on the datagram "
                 "path: alive")

    def _on_sim_alive(self, sample: zenoh.Sample) -> None:
        self.sim_alive = sample.kind == zenoh.SampleKind.PUT

    # ------------------------------------------------------------------ publishing
    def _put(self, key: str, msg: Any) -> None:
        self.session.put(key, encode(msg), congestion_control=zenoh.CongestionControl.DROP)

    def _publish_missions(self, now: float) -> None:
        self._seq["mission"] += 1
        stamp = round(now * 1e9)
        with self.lock:
            missions = list(self._missions)
        for aid, m in zip(self.ids, missions, strict=True):
            msg = Mission(sender=NAME, seq=self._seq["mission"], stamp_ns=stamp, goal_m=m.goal_m,
                          start_m=m.start_m, r_min_m=m.r_min_m, bounds_min_m=m.bounds_min_m,
                          bounds_max_m=m.bounds_max_m)
            self._put(keys.mission_key(self.cfg.swarm, aid), msg)

    def _publish_control(self, now: float, command: Command) -> None:
        self._seq["control"] += 1
        self._put(keys.control_key(self.cfg.swarm),
                  Control(sender=NAME, seq=self._seq["control"], stamp_ns=round(now * 1e9),
                          command=command))

    def _publish_status(self, now: float) -> None:
        rec = self.rec
        self._seq["status"] += 1
        alive = sum(s.alive for s in rec.agents.values())
        arrived = sum(s.arrival_time_s is not None for s in rec.agents.values())
        dmin = rec.min_distance_m if np.isfinite(rec.min_distance_m) else 1e6
        self._put(keys.status_key(self.cfg.swarm), RunStatus(
            sender=NAME, seq=self._seq["status"], stamp_ns=round(now * 1e9), phase=self.phase,
            alive=alive, expected=len(self.ids), arrived=arrived, min_distance_m=min(dmin, 1e6),
            elapsed_s=max(0.0, rec.elapsed_s), message=rec.message[:1024]))

    # ------------------------------------------------------------------ ground truth
    def _process_truth(self) -> None:
        msg = self._truth
        if msg is None or msg.seq == self._truth_n:
            return
        if msg.seq < self._truth_n:  # a restarted sim counts from 0 again: keep the old counts
            self._sim_restarts += 1
            self._violations_before += self._violations_now
            self.out(f"sim restarted (truth seq {self._truth_n} -> {msg.seq}): min distance "
                     "and violations carry over")
        self._truth_n = msg.seq
        rec = self.rec
        rec.truth_count += 1
        d = msg.min_distance_m if msg.min_distance_m < 1e6 else np.inf
        rec.min_distance_m = min(rec.min_distance_m, d)  # a sim's own minimum only falls
        self._violations_now = msg.violations
        rec.violations = self._violations_before + msg.violations
        if rec.started_at is None:
            return
        t = msg.stamp_ns / 1e9 - rec.started_at
        index = {a: i for i, a in enumerate(msg.ids)}
        pos = np.asarray(msg.positions_m)
        found = [index.get(a) for a in self.ids]
        rows = [r for r in found if r is not None]
        if len(rows) != len(found):
            return
        p = pos[rows]
        if rec.truth_count % 2 == 0:
            rec.trajectory.append(p.round(4).tolist())
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        d[np.diag_indices(len(p))] = np.inf
        k = int(np.argmin(d))
        i, j = divmod(k, len(p))
        if rec.min_pair == ("", "") or d[i, j] <= rec.min_distance_m + 1e-3:
            rec.min_pair = (self.ids[min(i, j)], self.ids[max(i, j)])
        with self.lock:
            dist_goal = np.linalg.norm(p - self.goals, axis=1)
            for n, aid in enumerate(self.ids):
                st = rec.agents[aid]
                if st.arrival_time_s is None and dist_goal[n] <= self.scenario.goal_tolerance:
                    st.arrival_time_s = max(0.0, t)
                fs = bool(msg.failsafe[rows[n]])
                if fs and st.lost:  # the sim holds a dead agent's drone
                    rec.failsafe_seen.add(aid)
                st.note_failsafe(fs, t)

    # ------------------------------------------------------------------ run
    def expected(self) -> list[str]:
        return list(self.cfg.start_with) if self.cfg.start_with else self.ids

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Wait for the swarm, fly, end; returns the report."""
        cfg = self.cfg
        token = self.session.liveliness().declare_token(
            keys.alive_key(cfg.swarm, keys.Role.COORDINATOR, NAME))
        self._decl.append(token)
        self.out(f"coordinator ready: {self.scenario.name}, waiting for the sim and "
                 f"{len(self.expected())} agents")
        t_wait = self.clock()
        t_alive: float | None = None  # since when the sim and every expected agent are alive
        next_mission = next_control = next_status = next_line = 0.0
        last_mission = -math.inf
        rec = self.rec
        while not stop.is_set():
            now = self.clock()
            if now >= next_mission or (self._missions_due.is_set()
                                       and now - last_mission >= MISSION_MIN_GAP_S):
                self._missions_due.clear()
                self._publish_missions(now)
                last_mission = now
                next_mission = now + (MISSION_PERIOD_FLYING_S if self.phase == Phase.FLYING
                                      else MISSION_PERIOD_S)
            self._poll()
            self._process_truth()
            self._poll_datagrams()
            if self.phase == Phase.WAITING:
                alive = [a for a in self.expected() if rec.agents[a].alive]
                everyone = self.sim_alive and len(alive) == len(self.expected())
                if not everyone:
                    t_alive = None
                elif t_alive is None:
                    t_alive = now
                unready = self._unready(now) if everyone and cfg.ready_timeout_s > 0 else []
                if t_alive is not None and (not unready
                                            or now - t_alive >= cfg.ready_timeout_s):
                    self.phase = Phase.FLYING
                    rec.started_at = now
                    self.ready_wait_s = now - t_alive
                    self.not_ready = unready
                    # No mission burst as the flight starts: every agent has its mission
                    # (it is planning), and at 64 agents one round is 64 x 64 deliveries,
                    # CPU the agents need in the first seconds, when they all start at once.
                    next_mission = now + MISSION_PERIOD_FLYING_S
                    if unready:
                        self.out(f"run started: {len(alive)} agents alive; not ready after "
                                 f"{cfg.ready_timeout_s:.0f} s (no fresh plans of every "
                                 f"other agent): {_some(unready)}")
                    else:
                        self.out(f"run started: {len(alive)} agents alive, all planning "
                                 f"with fresh plans (waited {self.ready_wait_s:.1f} s)")
                elif now - t_wait > cfg.wait_timeout_s:
                    rec.message = (f"gave up after {cfg.wait_timeout_s:.0f} s: sim "
                                   f"{'up' if self.sim_alive else 'missing'}, "
                                   f"{len(alive)}/{len(self.expected())} agents alive")
                    self.phase = Phase.FAILED
                    break
            if self.phase == Phase.FLYING:
                assert rec.started_at is not None
                rec.elapsed_s = now - rec.started_at
                if now >= next_control:
                    self._publish_control(now, Command.START)
                    next_control = now + 1.0
                with self.lock:
                    finished = done(rec, rec.elapsed_s, cfg.lost_grace_s)
                if finished:
                    rec.termination_time_s = max(
                        s.arrival_time_s or 0.0 for s in rec.agents.values())
                    rec.message = "all live, unblocked agents arrived"
                    self.phase = Phase.DONE
                    break
                if rec.elapsed_s > rec.duration_s:
                    rec.message = f"duration of {rec.duration_s:.0f} s ran out"
                    self.phase = Phase.FAILED
                    break
                if now >= next_line and not cfg.quiet:
                    self._progress_line()
                    next_line = now + 1.0
            if now >= next_status:
                self._publish_status(now)
                next_status = now + 0.5
            stop.wait(0.02)
        if stop.is_set() and self.phase in (Phase.WAITING, Phase.FLYING):
            rec.message = "interrupted"
            self.phase = Phase.FAILED
        now = self.clock()
        self._poll()
        self._process_truth()
        for _ in range(3):
            self._publish_control(now, Command.STOP)
        report = build_report(rec)
        report["coordinator_dropped"] = self.drops.as_dict()
        report["ready_wait_s"] = self.ready_wait_s
        report["not_ready_at_start"] = list(self.not_ready)
        report["sim_restarts"] = self._sim_restarts
        report["goal_changes"] = [{"id": a, "goal_m": g, "sender": s}
                                  for a, g, s in self.goal_changes]
        if not report["success"] and self.phase == Phase.DONE:
            self.phase = Phase.FAILED
        self._publish_status(now)
        self.session.put(keys.report_key(cfg.swarm), json.dumps(
            {k: v for k, v in report.items() if k != "trajectory_10hz"}).encode())
        return report

    def _progress_line(self) -> None:
        rec = self.rec
        alive = sum(s.alive for s in rec.agents.values())
        arrived = sum(s.arrival_time_s is not None for s in rec.agents.values())
        self.out(f"  t={rec.elapsed_s:5.1f} s  alive {alive}/{len(self.ids)}  arrived "
                 f"{arrived}/{len(self.ids)}  min distance {rec.min_distance_m:.3f} m  "
                 f"violations {rec.violations}")

    def close(self) -> None:
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decl.clear()


def _some(ids: list[str], most: int = 8) -> str:
    return ", ".join(ids[:most]) + (f" and {len(ids) - most} more" if len(ids) > most else "")


def run(cfg: CoordinatorConfig) -> int:
    """Coordinate one run (main thread); exit code 0 only on success."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    scenario = resolve_scenario(cfg.scenario)
    if cfg.start_with:
        for a in cfg.start_with:
            scenario.agent(a)
    with stop_on_signals() as stop, open_session(cfg.zenoh) as session:
        datagrams = (None if cfg.plan_relay is None
                     else DatagramLink(cfg.plan_relay, copies=1))
        coord = Coordinator(cfg, scenario, session, out=lambda s: print(s, flush=True),
                            datagrams=datagrams)
        try:
            report = coord.run(stop)
        finally:
            coord.close()
            if datagrams is not None:
                datagrams.close()
    if cfg.json_path:
        write_json_atomic(cfg.json_path, report)
    term = report["termination_time_s"]
    print(f"run finished: {'SUCCESS' if report['success'] else 'FAILED'} "
          f"({report['message']}), arrived {report['arrived']}/{report['agents']}, "
          f"termination {'-' if term is None else f'{term:.2f} s'}, min distance "
          f"{report['min_distance_m']:.3f} m, violations {report['violations']}", flush=True)
    return 0 if report["success"] else 1


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(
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
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--plan-relay", metavar="HOST:PORT", default=None,
                   help="also hear the agents on the datagram path (swarm router "
                   "--plan-relay): their telemetry, and their plans as a sign of life when "
                   "a lossy radio broke their zenoh session")
    add_zenoh_arguments(p)
    args = p.parse_args(argv)
    try:
        if not (math.isfinite(args.ready_timeout) and args.ready_timeout >= 0):
            raise SwarmError(f"--ready-timeout: {args.ready_timeout} must be >= 0")
        if not (math.isfinite(args.ready_plan_age) and args.ready_plan_age > 0):
            raise SwarmError(f"--ready-plan-age: {args.ready_plan_age} must be > 0")
        zc = zenoh_config_from_args(args)
        relay = relay_address(args.plan_relay)
        start_with = tuple(a for a in args.start_with.split(",") if a) if args.start_with \
            else None
        cfg = CoordinatorConfig(scenario=args.scenario, swarm=args.swarm_id, zenoh=zc,
                                json_path=args.json, start_with=start_with,
                                duration_s=args.duration, wait_timeout_s=args.wait_timeout,
                                ready_timeout_s=args.ready_timeout,
                                ready_plan_age_s=args.ready_plan_age,
                                lost_grace_s=args.lost_grace, quiet=args.quiet,
                                plan_relay=relay)
        return run(cfg)
    except SwarmError as exc:
        print(f"swarm coordinator: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
