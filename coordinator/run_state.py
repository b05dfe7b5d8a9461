"""The state of one coordinated run and its transitions, without any I/O.

:class:`RunMachine` is what :class:`coordinator.process.Coordinator` (its Zenoh shell) feeds
with decoded messages and liveliness changes, and asks on every loop tick what to publish.
Its phases: ``WAITING`` (for the sim and every expected agent to be alive, then ready) ->
``FLYING`` (from the start until every live, unblocked agent arrived or the duration ran
out) -> ``DONE`` or ``FAILED``. Time comes from the clock it is given; the callbacks of
Zenoh's threads and the shell's loop share it under :attr:`RunMachine.lock`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agent.config import margin_choice_for, planner_config_for
from coordinator.report import (
    MAX_EVENTS,
    AgentStats,
    RunRecord,
    blocked_note,
    blocking_radius,
    build_report,
    done,
    fixed_near,
    keep,
)
from protocol.clock import from_ns
from protocol.codec import DropCounter
from protocol.messages import NO_PAIR_M, Mission, Phase, Plan, Telemetry, Truth
from protocol.progress import StuckWatch, stuck_status, stuck_text
from protocol.scenario import Scenario

if TYPE_CHECKING:
    from coordinator.process import CoordinatorConfig

__all__ = ["MISSION_MIN_GAP_S", "MISSION_PERIOD_FLYING_S", "MISSION_PERIOD_S", "NAME",
           "READY_GAP_S", "READY_STREAK", "RunMachine", "Step"]

NAME = "coordinator"
# Every agent's mission is republished this often [s] while the coordinator waits for the
# swarm, and, once it flies, this much less often (the agents have theirs and plans replace
# the starts; every agent receives every mission, N^2 messages a period); a goal change or
# an agent (re)appearing publishes them at once, at most every MISSION_MIN_GAP_S.
MISSION_PERIOD_S = 1.0
MISSION_PERIOD_FLYING_S = 5.0
MISSION_MIN_GAP_S = 0.2
# An agent is ready to fly once this many telemetries in a row (a period each) showed it
# planning with a plan of every other expected agent, none older than ready_plan_age_s,
# and keeping its period: each came within READY_GAP_S of the one before, with no period
# missed in between, and the last is at most READY_GAP_S old. The period rule keeps a large
# swarm from starting while its agents still stall in the launch storm, when their drones'
# failsafes would brake them in the first second of the flight.
READY_STREAK = 3
READY_GAP_S = 0.35  # the period (0.2 s) and some jitter, well inside the failsafe's 0.5 s
CONTROL_PERIOD_S = 1.0  # ``start`` is repeated this often in flight [s]
STATUS_PERIOD_S = 0.5  # RunStatus period [s]
LINE_PERIOD_S = 1.0  # progress line period [s]


@dataclass(frozen=True)
class Step:
    """What one loop tick of :meth:`RunMachine.step` asks the shell to do."""

    control: bool = False  # publish Control ``start``
    status: bool = False  # publish RunStatus
    ended: bool = False  # the run is over: leave the loop


def _some(ids: list[str], most: int = 8) -> str:
    return ", ".join(ids[:most]) + (f" and {len(ids) - most} more" if len(ids) > most else "")


class RunMachine:
    """One run's record, phase, readiness and timers; every input is a plain message or
    value, every output a :class:`Step`, a line to ``out`` or the report."""

    def __init__(self, cfg: CoordinatorConfig, scenario: Scenario,
                 clock: Callable[[], float], out: Callable[[str], None],
                 drops: DropCounter) -> None:
        self.cfg = cfg
        self.scenario = scenario
        self.clock = clock
        self.out = out
        self.drops = drops
        self.ids = [a.id for a in scenario.agents]
        self.goals = np.array(scenario.goals(), dtype=float)
        # the first MAX_EVENTS goal changes (agent, goal, sender), and how many there were
        self.goal_changes: list[tuple[str, list[float], str]] = []
        self.goal_change_count = 0
        self.lock = threading.Lock()
        self.missions_wanted = threading.Event()  # publish the missions now (goal, join)
        planner = planner_config_for(scenario)
        self.rec = RunRecord(
            scenario=scenario.name, ids=self.ids, goals=self.goals, r_min=scenario.r_min,
            agents={a: AgentStats(a) for a in self.ids},
            duration_s=cfg.duration_s if cfg.duration_s is not None else scenario.duration,
            margin_m=planner.margin, margin_why=margin_choice_for(scenario).why,
            starts=np.array(scenario.starts(), dtype=float),
            floor_z_m=float(scenario.bounds_min[2]),
            block_radius_m=blocking_radius(planner.r_plan, planner.margin, planner.tilt_deg,
                                           scenario.goal_tolerance),
            stuck=StuckWatch(self.ids, scenario.goal_tolerance, 2.0 * planner.r_plan,
                             (scenario.bounds_min, scenario.bounds_max)))
        self.sim_alive = False
        self.phase = Phase.WAITING
        self.lost_wall: dict[str, float] = {}  # agent -> when its liveliness vanished [s]
        # per agent, before the start: (ready telemetries in a row, when the last came, its
        # sequence number, its missed periods)
        self._ready: dict[str, tuple[int, float, int, int]] = {}
        self.ready_wait_s: float | None = None  # from all alive to the start [s]
        self.not_ready: list[str] = []  # expected agents not ready when the wait ran out
        self._truth_n = 0
        self.sim_restarts = 0  # the sim's truth sequence went back: a new sim process
        self._violations_before = 0  # violations counted by the sims before the current one
        self._violations_now = 0
        self._errors_before: dict[str, np.ndarray] = {}  # error figures of the sims before
        self._missions = [
            Mission(sender=NAME, seq=0, stamp_ns=0, goal_m=np.asarray(a.goal),
                    start_m=np.asarray(a.start), r_min_m=scenario.r_min,
                    bounds_min_m=np.asarray(scenario.bounds_min),
                    bounds_max_m=np.asarray(scenario.bounds_max))
            for a in scenario.agents
        ]
        self._t_wait = 0.0  # when the wait for the swarm began [s]
        self._t_alive: float | None = None  # since when the sim and every expected agent live
        self._next_mission = self._next_control = self._next_status = self._next_line = 0.0
        self._last_mission = -math.inf

    def expected(self) -> list[str]:
        return list(self.cfg.start_with) if self.cfg.start_with else self.ids

    def missions(self) -> list[Mission]:
        """Each agent's current mission (scenario order; goals as last adopted)."""
        with self.lock:
            return list(self._missions)

    # ------------------------------------------------------------------ inputs
    def take_telemetry(self, msg: Telemetry) -> None:
        """An agent's telemetry: counted in flight, a step of its ready streak before."""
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

    def unready(self, now: float) -> list[str]:
        """Expected agents not (or no longer) ready to fly: their telemetry has not shown
        them planning with fresh plans of every other expected agent, period after period
        (:data:`READY_STREAK`, :data:`READY_GAP_S`)."""
        with self.lock:
            return [a for a in self.expected()
                    if (r := self._ready.get(a)) is None or r[0] < READY_STREAK
                    or now - r[1] > READY_GAP_S]

    def adopt_goal(self, aid: str, msg: Mission) -> None:
        """A steering sender's mission for agent ``aid``: its goal replaces the current one
        (in the missions and the arrival check; an arrival at the old goal is forgotten)."""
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
            self.goal_change_count += 1
            count = self.goal_change_count
            keep(self.goal_changes, (aid, goal.round(3).tolist(), msg.sender), MAX_EVENTS)
        self.missions_wanted.set()
        self._say(count, f"goal of {aid} set to {goal.round(3).tolist()} by {msg.sender}",
                  "goal changes")

    def _say(self, count: int, line: str, what: str) -> None:
        """Print ``line``, the ``count``-th of its kind, if it is one of the first
        :data:`MAX_EVENTS`; after those, one line says the next ones are only counted (a
        sender repeating an input writes a bounded log)."""
        if count <= MAX_EVENTS:
            self.out(line)
        elif count == MAX_EVENTS + 1:
            self.out(f"more than {MAX_EVENTS} {what}: the next ones are counted, not listed")

    def ended(self) -> bool:
        """Whether the run ended (done or failed): its roll call of live and lost agents is
        the one its verdict was made on, and no liveliness change after that alters it."""
        return self.phase in (Phase.DONE, Phase.FAILED)

    def agent_alive(self, aid: str, alive: bool) -> None:
        """Agent ``aid``'s liveliness token appeared (``alive``) or vanished (ignored once
        the run :meth:`ended`)."""
        st = self.rec.agents.get(aid)
        if st is None:
            return
        with self.lock:
            if self.ended():
                return
            if not alive:
                st.alive = False
                self.lost_wall[aid] = self.clock()
                st.seen = True  # a token that vanished existed, even if its PUT was missed
                if self.rec.started_at is not None:
                    st.lost_at_s = self.clock() - self.rec.started_at
            else:
                if not st.seen:
                    t0 = self.rec.started_at
                    st.joined_at_s = 0.0 if t0 is None else self.clock() - t0
                st.alive = st.seen = True
                st.lost_at_s = None
                self.lost_wall.pop(aid, None)
        if alive:
            self.missions_wanted.set()  # a joining agent gets its mission without waiting

    def is_lost(self, aid: str) -> bool:
        """Whether agent ``aid``'s liveliness vanished (and it was not revived since)."""
        return aid in self.lost_wall

    def revive(self, plan: Plan) -> None:
        """A plan from a lost agent made after its liveliness vanished: it is alive again."""
        st = self.rec.agents.get(plan.sender)
        lost = self.lost_wall.get(plan.sender)
        if st is None or st.alive or lost is None or from_ns(plan.t0_ns) <= lost:
            return
        with self.lock:
            if self.ended():
                return
            st.alive = True
            st.lost_at_s = None
            st.revived += 1
            count = st.revived
        self.lost_wall.pop(plan.sender, None)
        self._say(count, f"{plan.sender}: liveliness lost but its plans still come on the "
                  "datagram path: alive", f"revivals of {plan.sender}")

    def take_truth(self, msg: Truth | None) -> None:
        """The newest ground truth (a repeat of the last one is ignored): minimum distance,
        violations (carried over a sim restart), trajectory, closest pair, arrivals and
        failsafe brakes."""
        if msg is None or msg.seq == self._truth_n:
            return
        if msg.seq < self._truth_n:  # a restarted sim counts from 0 again: keep the old counts
            self.sim_restarts += 1
            self._violations_before += self._violations_now
            for name in ("tracking_error_m", "estimate_error_m"):
                if getattr(self.rec, name) is not None:
                    self._errors_before[name] = getattr(self.rec, name)
            self._say(self.sim_restarts, f"sim restarted (truth seq {self._truth_n} -> "
                      f"{msg.seq}): min distance and violations carry over", "sim restarts")
        self._truth_n = msg.seq
        rec = self.rec
        rec.truth_count += 1
        self._take_errors(msg)
        d = msg.min_distance_m if msg.min_distance_m < NO_PAIR_M else np.inf
        rec.min_distance_m = min(rec.min_distance_m, d)  # a sim's own minimum only falls
        self._violations_now = msg.violations
        rec.violations = self._violations_before + msg.violations
        if rec.started_at is not None:
            self._take_positions(msg, from_ns(msg.stamp_ns) - rec.started_at)

    def _take_errors(self, msg: Truth) -> None:
        """The sim's per-drone error figures, in scenario order (those of a sim before a
        restart kept as a floor)."""
        index = {a: i for i, a in enumerate(msg.ids)}
        if len(msg.tracking_error_m) != len(msg.ids) or any(a not in index for a in self.ids):
            return
        rows = [index[a] for a in self.ids]
        rec = self.rec
        for name in ("tracking_error_m", "estimate_error_m"):
            new = np.asarray(getattr(msg, name))[rows]
            floor = self._errors_before.get(name)
            setattr(rec, name, new if floor is None else np.maximum(floor, new))

    def _take_positions(self, msg: Truth, t: float) -> None:
        """The flight part of a truth at flight time ``t`` [s]."""
        rec = self.rec
        index = {a: i for i, a in enumerate(msg.ids)}
        found = [index.get(a) for a in self.ids]
        rows = [r for r in found if r is not None]
        if len(rows) != len(found):
            return
        p = np.asarray(msg.positions_m)[rows]
        speed = np.linalg.norm(np.asarray(msg.velocities_m_s)[rows], axis=1)
        if rec.truth_count % 2 == 0:
            rec.trajectory.append(p.round(4).tolist())
        if len(p) > 1:  # a one-agent run has no pair
            d = np.linalg.norm(p[:, None] - p[None], axis=-1)
            d[np.diag_indices(len(p))] = np.inf
            i, j = divmod(int(np.argmin(d)), len(p))
            if rec.min_pair == ("", "") or d[i, j] <= rec.min_distance_m + 1e-3:
                rec.min_pair = (self.ids[min(i, j)], self.ids[max(i, j)])
        starts = rec.starts if rec.starts is not None else p
        with self.lock:
            rec.positions = p
            dist_goal = np.linalg.norm(p - self.goals, axis=1)
            for n, aid in enumerate(self.ids):
                st = rec.agents[aid]
                if st.arrival_time_s is None and dist_goal[n] <= self.scenario.goal_tolerance:
                    st.arrival_time_s = max(0.0, t)
                fs = bool(msg.failsafe[rows[n]])
                if fs and st.lost:  # the sim holds a dead agent's drone
                    rec.failsafe_seen.add(aid)
                st.note_failsafe(fs, t)
                st.note_truth(p[n], float(speed[n]), rec.floor_z_m, starts[n])
            began = self._watch_progress(t, p)
        for ep in began:
            self.out(stuck_text(ep))

    def _watch_progress(self, t: float, p: np.ndarray) -> list[dict[str, Any]]:
        """Feed the truth at flight time ``t`` [s] to the stuck drones' watch (the live
        agents' drones); the episodes that began now, with what each agent last said."""
        rec, agents, watch = self.rec, [self.rec.agents[a] for a in self.ids], self.rec.stuck
        assert watch is not None
        near_m = watch.near_m

        def said(i: int) -> dict[str, Any]:
            st = agents[i]
            return {"status": st.status, "conflicts": st.conflicts, "blocked_by": st.blocked_by,
                    "held": fixed_near(rec, self.ids[i], p[i], near_m)}

        return watch.update(t, p, self.goals, [not st.lost for st in agents], said)

    def status_message(self) -> str:
        """The run status's message: the run's own once it has one, else the drones stuck
        now (:func:`protocol.progress.stuck_status`)."""
        with self.lock:
            if self.rec.message or self.rec.stuck is None:
                return self.rec.message
            return stuck_status(self.rec.stuck.stuck_now())

    # ------------------------------------------------------------------ ticks
    def begin(self, now: float) -> None:
        """The wait for the swarm starts now (:attr:`CoordinatorConfig.wait_timeout_s`)."""
        self._t_wait = now

    def missions_due(self, now: float) -> bool:
        """Whether to publish the missions now (their period, or a goal change or join at
        least :data:`MISSION_MIN_GAP_S` after the last round); if so, the round is counted."""
        if not (now >= self._next_mission or (self.missions_wanted.is_set()
                                              and now - self._last_mission >= MISSION_MIN_GAP_S)):
            return False
        self.missions_wanted.clear()
        self._last_mission = now
        self._next_mission = now + (MISSION_PERIOD_FLYING_S if self.phase == Phase.FLYING
                                    else MISSION_PERIOD_S)
        return True

    def step(self, now: float) -> Step:
        """One loop tick at ``now``, after this tick's messages were taken: the phase's
        transitions, and what to publish."""
        if self.phase == Phase.WAITING and self._wait(now):
            return Step(ended=True)
        control = False
        if self.phase == Phase.FLYING:
            control = now >= self._next_control
            if control:
                self._next_control = now + CONTROL_PERIOD_S
            if self._fly(now):
                return Step(control=control, ended=True)
        status = now >= self._next_status
        if status:
            self._next_status = now + STATUS_PERIOD_S
        return Step(control=control, status=status)

    def _wait(self, now: float) -> bool:
        """The waiting phase's tick: start the flight once everyone is alive and ready (or
        the ready wait ran out); True when the wait for the swarm ran out (run failed)."""
        cfg, rec = self.cfg, self.rec
        alive = [a for a in self.expected() if rec.agents[a].alive]
        everyone = self.sim_alive and len(alive) == len(self.expected())
        if not everyone:
            self._t_alive = None
        elif self._t_alive is None:
            self._t_alive = now
        unready = self.unready(now) if everyone and cfg.ready_timeout_s > 0 else []
        if self._t_alive is not None and (not unready
                                          or now - self._t_alive >= cfg.ready_timeout_s):
            self._start(now, self._t_alive, len(alive), unready)
        elif now - self._t_wait > cfg.wait_timeout_s:
            rec.message = (f"gave up after {cfg.wait_timeout_s:.0f} s: sim "
                           f"{'up' if self.sim_alive else 'missing'}, "
                           f"{len(alive)}/{len(self.expected())} agents alive")
            self.phase = Phase.FAILED
            return True
        return False

    def _start(self, now: float, t_alive: float, n_alive: int, unready: list[str]) -> None:
        self.phase = Phase.FLYING
        self.rec.started_at = now
        self.ready_wait_s = now - t_alive
        self.not_ready = unready
        # No mission burst as the flight starts: every agent has its mission (it is
        # planning), and at 64 agents one round is 64 x 64 deliveries, CPU the agents need
        # in the first seconds, when they all start at once.
        self._next_mission = now + MISSION_PERIOD_FLYING_S
        if unready:
            self.out(f"run started: {n_alive} agents alive; not ready after "
                     f"{self.cfg.ready_timeout_s:.0f} s (no fresh plans of every "
                     f"other agent): {_some(unready)}")
        else:
            self.out(f"run started: {n_alive} agents alive, all planning "
                     f"with fresh plans (waited {self.ready_wait_s:.1f} s)")

    def _fly(self, now: float) -> bool:
        """The flying phase's tick; True when the run ended (done, or out of time)."""
        rec = self.rec
        assert rec.started_at is not None
        rec.elapsed_s = now - rec.started_at
        with self.lock:
            finished = done(rec, rec.elapsed_s, self.cfg.lost_grace_s)
            ended = finished or rec.elapsed_s > rec.duration_s
            note = blocked_note(rec) if ended else ""
            if ended and not finished and rec.stuck is not None and rec.stuck.stuck_now():
                note += "; " + stuck_status(rec.stuck.stuck_now())
        if finished:
            rec.termination_time_s = max(s.arrival_time_s or 0.0 for s in rec.agents.values())
            rec.message = "all live, unblocked agents arrived" + note
            self.phase = Phase.DONE
            return True
        if ended:
            rec.message = f"duration of {rec.duration_s:.0f} s ran out" + note
            self.phase = Phase.FAILED
            return True
        if now >= self._next_line and not self.cfg.quiet:
            self.out(self.progress_line())
            self._next_line = now + LINE_PERIOD_S
        return False

    def progress_line(self) -> str:
        rec = self.rec
        alive = sum(s.alive for s in rec.agents.values())
        arrived = sum(s.arrival_time_s is not None for s in rec.agents.values())
        return (f"  t={rec.elapsed_s:5.1f} s  alive {alive}/{len(self.ids)}  arrived "
                f"{arrived}/{len(self.ids)}  min distance {rec.min_distance_m:.3f} m  "
                f"violations {rec.violations}")

    # ------------------------------------------------------------------ end
    def interrupt(self) -> None:
        """The coordinator was stopped: a run not yet ended failed."""
        if self.phase in (Phase.WAITING, Phase.FLYING):
            self.rec.message = "interrupted"
            self.phase = Phase.FAILED

    def report(self) -> dict[str, Any]:
        """The run report (:func:`coordinator.report.build_report` and the coordinator's
        own keys); a run that ended without success is FAILED."""
        report = build_report(self.rec)
        if report["margin_warning"]:
            self.out(f"coordinator {report['margin_warning']}")
        report["coordinator_dropped"] = self.drops.as_dict()
        report["ready_wait_s"] = self.ready_wait_s
        report["not_ready_at_start"] = list(self.not_ready)
        report["sim_restarts"] = self.sim_restarts
        report["goal_changes"] = [{"id": a, "goal_m": g, "sender": s}
                                  for a, g, s in self.goal_changes]
        report["goal_changes_total"] = self.goal_change_count
        if not report["success"] and self.phase == Phase.DONE:
            self.phase = Phase.FAILED
        return report
