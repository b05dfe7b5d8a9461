"""The run report of a distributed run (same keys as `swarm simulate --json`, plus
per-agent figures and trajectory samples), built from what the coordinator collected."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from protocol.efficiency import efficiency, per_agent_efficiency, swarm_efficiency
from protocol.error_figures import margin_warning, per_agent_errors, swarm_errors
from protocol.progress import StuckWatch
from protocol.sequence import new_epoch

MAX_FAILSAFE_TIMES = 100  # failsafe brake times kept per agent (the count goes on)
MAX_EVENTS = 100  # goal changes kept per run (the count goes on)
GROUND_M = 0.1  # a drone at most this high [m] above the box's floor ...
GROUND_SPEED_MPS = 0.1  # ... and slower than this is on the ground (ground truth)
FLOWN_M = 0.1  # a drone this far [m] from where the flight found it has flown

__all__ = ["AgentStats", "RunRecord", "Samples", "blocker_of", "blocking_radius", "build_report",
           "done", "fixed_near", "keep"]

T = TypeVar("T")


def keep(items: list[T], item: T, most: int) -> bool:
    """Append ``item`` to ``items`` unless ``items`` holds ``most`` already: a list of events
    one per message stays bounded (the caller's count goes on). True if it was kept."""
    if len(items) >= most:
        return False
    items.append(item)
    return True


class Samples:
    """The mean and a percentile of a stream of non-negative samples (a solve time [ms] per
    telemetry message) in bounded memory, however many samples come.

    The mean is that of a running sum. The percentile comes from a histogram of log-spaced bins (:data:`RATIO` apart from
    :data:`LOW` up, one bin below it; a sparse dict, at most ``BINS + 1`` entries) and the
    exact minimum and maximum: it is the linear interpolation of the order statistics
    ``numpy.percentile`` uses, each taken as the geometric middle of its bin, clamped to
    the extremes. Its error against ``numpy.percentile`` of all the samples is at most
    ``sqrt(RATIO) - 1`` (0.5 %) relative for samples from :data:`LOW` to
    ``LOW * RATIO**BINS`` (about 2e7 ms), and at most :data:`LOW` absolute below it; the
    percentile of samples that are all equal is exact.
    """

    LOW = 1e-3  # lower edge of the first log bin [ms]
    RATIO = 1.01  # ratio of a bin's upper edge to its lower edge
    BINS = 2400  # log bins above LOW (a larger sample counts in the last one)

    def __init__(self) -> None:
        self.count = 0
        self.min = math.inf
        self.max = -math.inf
        self._sum = 0.0
        self._bins: dict[int, int] = {}

    def add(self, x: float) -> None:
        """Account one sample (a NaN or an infinity is not one: ignored)."""
        if not math.isfinite(x):
            return
        self.count += 1
        self.min, self.max = min(self.min, x), max(self.max, x)
        self._sum += x
        k = self._bin(x)
        self._bins[k] = self._bins.get(k, 0) + 1

    def merge(self, other: Samples) -> None:
        """Account every sample ``other`` accounted."""
        self.count += other.count
        self.min, self.max = min(self.min, other.min), max(self.max, other.max)
        self._sum += other._sum
        for k, n in other._bins.items():
            self._bins[k] = self._bins.get(k, 0) + n

    def mean(self) -> float | None:
        """The mean of every sample (None: none yet)."""
        return self._sum / self.count if self.count else None

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) of the samples, to the error bound above."""
        if not self.count:
            return None
        h = q / 100.0 * (self.count - 1)
        lo = math.floor(h)
        a, b = self._order_stat(lo), self._order_stat(min(lo + 1, self.count - 1))
        return min(self.max, max(self.min, a + (h - lo) * (b - a)))

    def _bin(self, x: float) -> int:
        if x < self.LOW:
            return 0
        return min(self.BINS, 1 + int(math.log(x / self.LOW) / math.log(self.RATIO)))

    def _order_stat(self, i: int) -> float:
        """The ``i``-th smallest sample (0-based), as the middle of its bin."""
        seen = 0
        for k in sorted(self._bins):
            seen += self._bins[k]
            if seen > i:
                return self.LOW / 2 if k == 0 else self.LOW * self.RATIO ** (k - 0.5)
        return self.max


@dataclass
class AgentStats:
    """What the coordinator learned of one agent from its telemetry and liveliness."""

    id: str
    qp_ms: Samples = field(default_factory=Samples)  # QP solve times [ms] of the flight
    slack_max: float = 0.0
    missed_periods: int = 0  # periods missed during the flight (from the agent's own count)
    periods: int = 0  # periods planned during the flight (from telemetry sequence numbers)
    telemetry_seen: int = 0  # telemetry messages received (some may be lost on the way)
    last_seq: int = -1
    first_seq: int | None = None  # the first telemetry of the flight: its seq
    first_missed: int = 0  # and the agent's missed-period count then
    first_deadlocks: int = 0  # and its count of detected stalls then
    deadlocks: int = 0  # stalls its planner detected during the flight
    max_plan_age_s: float = 0.0
    invalid_dropped: int = 0
    fallbacks: int = 0
    brakes: int = 0
    blocked_by: str = ""  # the fixed obstacle its telemetry names (its belief, not a verdict)
    reported_arrived: bool = False
    # ground truth: its drone on the floor at rest in the last sample, and whether it ever
    # moved FLOWN_M from where the flight's first sample found it (from there, its start)
    grounded: bool = False
    flown: bool = False
    first_m: np.ndarray | None = None
    # where the swarm holds it since it was lost: where the truth had it when the coordinator
    # saw it lost (the agents hold a lost neighbour where its last plan put it then), or
    # its start if it never flew (the agents hold one that never planned at its start)
    held_m: np.ndarray | None = None
    status: str = ""  # its last telemetry's status
    conflicts: int = 0  # and the neighbours whose safety constraint was active then
    seen: bool = False  # liveliness token ever seen
    alive: bool = False
    lost_at_s: float | None = None  # liveliness vanished at [s since start]
    joined_at_s: float | None = None  # liveliness first seen [s since start; 0: before]
    arrival_time_s: float | None = None  # ground truth: first time within tolerance
    vehicle_lost: bool = False  # its telemetry said "lost": its vehicle link is gone
    revived: int = 0  # liveliness lost, then its plans came on the datagram path
    # the sim's failsafe braked its drone this often while its agent was live: its commands
    # stopped for the failsafe time (an agent that did not get the CPU, or a lossy link)
    failsafe_brakes: int = 0
    failsafe_at_s: list[float] = field(default_factory=list)  # when each began [s of flight]
    in_failsafe: bool | None = None  # in the last ground-truth sample (None: none seen yet)
    _carried: tuple[int, int, int] = (0, 0, 0)  # periods, misses, stalls of earlier epochs
    # plans received, plans used, messages and stamp [ns]: at the flight's first telemetry
    # (of this epoch) and at the last
    traffic_first: tuple[int, int, int, int] = (0, 0, 0, 0)
    traffic_last: tuple[int, int, int, int] = (0, 0, 0, 0)

    def add(self, tel: Any) -> None:
        """Account one :class:`protocol.messages.Telemetry`."""
        if tel.seq <= self.last_seq:
            return
        if self.first_seq is not None and new_epoch(self.last_seq, tel.seq):
            # the agent restarted (protocol.sequence): its own counts start again here
            self._carried = (self.periods, self.missed_periods, self.deadlocks)
            self.first_seq = None
        if self.first_seq is None:  # counts run from here: misses before the start don't count
            self.first_seq, self.first_missed = int(tel.seq), int(tel.missed_periods)
            self.first_deadlocks = int(tel.deadlocks)
            self.traffic_first = _traffic(tel)
        self.traffic_last = _traffic(tel)
        periods, missed, deadlocks = self._carried
        self.telemetry_seen += 1
        self.periods = periods + int(tel.seq) - self.first_seq + 1  # one telemetry a period
        self.last_seq = tel.seq
        self.qp_ms.add(float(tel.qp_ms))
        self.slack_max = max(self.slack_max, float(tel.slack_max))
        self.missed_periods = missed + int(tel.missed_periods) - self.first_missed
        self.deadlocks = deadlocks + int(tel.deadlocks) - self.first_deadlocks
        self.max_plan_age_s = max(self.max_plan_age_s, float(tel.oldest_plan_age_s))
        self.invalid_dropped = int(tel.invalid_dropped)
        self.fallbacks += tel.status == "fallback"
        self.brakes += tel.status == "brake"
        self.blocked_by = str(tel.blocked_by)
        self.reported_arrived = bool(tel.arrived)
        self.status, self.conflicts = str(tel.status), int(tel.conflicts)
        if tel.status == "lost":
            self.vehicle_lost = True

    def traffic(self) -> dict[str, Any]:
        """Plans received and used, and messages, during the flight: totals, per second
        and per period (None before two telemetry messages)."""
        (r0, u0, m0, t0), (r1, u1, m1, t1) = self.traffic_first, self.traffic_last
        span_s, periods = (t1 - t0) / 1e9, self.periods - 1
        return {"plans_received": r1 - r0, "plans_used": u1 - u0,
                "plans_received_per_s": (r1 - r0) / span_s if span_s > 0 else None,
                "messages_per_s": (m1 - m0) / span_s if span_s > 0 else None,
                "plans_used_per_period": (u1 - u0) / periods if periods > 0 else None}

    def note_failsafe(self, failsafe: bool, t: float) -> None:
        """The sim's failsafe flag for this drone in one ground-truth sample of the flight
        (at ``t`` s of flight): a dead or lost agent's drone is held by it
        (``failsafe_seen``, not counted here); a live agent's drone entering it counts as a
        failsafe brake (not one that was never commanded yet: its first sample already
        shows it braking)."""
        if failsafe and self.in_failsafe is False and self.alive and not self.lost:
            self.failsafe_brakes += 1
            keep(self.failsafe_at_s, round(max(0.0, t), 2), MAX_FAILSAFE_TIMES)
        self.in_failsafe = failsafe

    def note_truth(self, position: np.ndarray, speed: float, floor_z: float,
                   start: np.ndarray) -> None:
        """Its drone's ground truth in one sample of the flight: on the ground or not,
        flown or not, and, lost, where the swarm holds it (:attr:`held_m`)."""
        if self.first_m is None:
            self.first_m = np.array(position, dtype=float)
        self.flown = self.flown or bool(np.linalg.norm(position - self.first_m) >= FLOWN_M)
        self.grounded = bool(position[2] - floor_z <= GROUND_M and speed < GROUND_SPEED_MPS)
        if self.lost and self.held_m is None:
            self.held_m = np.array(position if self.flown else start, dtype=float)
        elif not self.lost:
            self.held_m = None

    @property
    def lost(self) -> bool:
        """Liveliness gone, or alive but its vehicle is lost (the vehicle's failsafe holds
        it; its agent publishes status ``lost``)."""
        return (self.seen and not self.alive) or self.vehicle_lost

    @property
    def reports_blocked(self) -> bool:
        """Live, not arrived (ground truth), and its telemetry names a blocker: a claim the
        coordinator checks against its own view (:func:`blocker_of`)."""
        return self.alive and self.arrival_time_s is None and bool(self.blocked_by)


def _traffic(tel: Any) -> tuple[int, int, int, int]:
    """What a telemetry message says of the traffic so far (0 for a figure it lacks)."""
    return tuple(int(getattr(tel, name, 0))  # type: ignore[return-value]
                 for name in ("plans_received", "plans_used", "messages", "stamp_ns"))


@dataclass
class RunRecord:
    """The coordinator's view of a run, filled while it flies."""

    scenario: str
    ids: list[str]
    goals: np.ndarray
    r_min: float
    agents: dict[str, AgentStats]
    duration_s: float
    started_at: float | None = None  # wall clock [s]
    termination_time_s: float | None = None
    min_distance_m: float = math.inf
    min_pair: tuple[str, str] = ("", "")
    violations: int = 0
    truth_count: int = 0
    trajectory: list[list[list[float]]] = field(default_factory=list)
    failsafe_seen: set[str] = field(default_factory=set)
    elapsed_s: float = 0.0
    message: str = ""
    # the sim's per-drone error figures (rows in ``ids`` order; columns p50, p99, max [m]):
    # true position vs its setpoint, and estimate vs truth; None until a truth carried them
    tracking_error_m: np.ndarray | None = None
    estimate_error_m: np.ndarray | None = None
    margin_m: float = 0.15  # the planner's margin the tracking errors are compared with
    margin_why: str = ""  # how the agents derived it (agent.config.margin_choice_for)
    positions: np.ndarray | None = None  # the last ground-truth positions (``ids`` order)
    starts: np.ndarray | None = None  # the scenario's starts (None: the first sample's)
    floor_z_m: float = 0.0  # the box's floor (a drone on it, at rest, is on the ground)
    # a fixed drone closer than this to an agent's goal (where the truth has it, or where
    # the swarm holds it) keeps it from there
    block_radius_m: float = 0.75
    stuck: StuckWatch | None = None  # drones without progress (protocol.progress)

    def margin_warning(self) -> str | None:
        """The warning line when the realised tracking errors exceed the planner's margin
        (:func:`protocol.error_figures.margin_warning` at p99), else None."""
        if self.tracking_error_m is None or self.estimate_error_m is None:
            return None
        return margin_warning(self.tracking_error_m, self.estimate_error_m, self.margin_m,
                              self.ids)


def blocking_radius(r_plan: float, margin: float, tilt_deg: float, tolerance: float) -> float:
    """How close [m] to an agent's goal a fixed drone (ground truth) may keep the agent from
    it: the planner's radius ``r_plan`` plus one ``margin`` (the gap between the truth and
    the position the agent holds the obstacle at), widened by the faces' tilt, plus the
    arrival ``tolerance``."""
    return (r_plan + margin) / math.cos(math.radians(tilt_deg)) + tolerance


def blocker_state(rec: RunRecord, aid: str) -> str:
    """Agent ``aid`` by the coordinator's own view: ``"grounded"`` (its drone on the floor at
    rest by the ground truth, never flown: it never took off), ``"landed"`` (the same after
    it flew; not a live agent's drone that arrived at a goal on the floor: it may still
    make room), ``"lost"`` (its liveliness gone, or its vehicle lost), else ``""`` (it is
    flying, its agent live). What its agent says of itself plays no part."""
    st = rec.agents.get(aid)
    if st is None:
        return ""
    if st.grounded and not (st.flown and st.arrival_time_s is not None and not st.lost):
        return "landed" if st.flown else "grounded"
    return "lost" if st.lost else ""


def blocker_distances(rec: RunRecord, aid: str) -> tuple[float | None, float | None]:
    """The distances [m] from agent ``aid``'s goal of the blocker it names: where the ground
    truth has it now, and where the swarm holds it (:attr:`AgentStats.held_m`, a lost
    blocker only); None for what is not known (no blocker named, no truth yet)."""
    blocker = rec.agents[aid].blocked_by
    if not blocker or blocker not in rec.ids:
        return None, None
    goal = np.asarray(rec.goals)[rec.ids.index(aid)]
    truth = None
    if rec.positions is not None:
        truth = float(np.linalg.norm(np.asarray(rec.positions)[rec.ids.index(blocker)] - goal))
    held_m = rec.agents[blocker].held_m
    held = None if held_m is None else float(np.linalg.norm(held_m - goal))
    return truth, held


def blocker_of(rec: RunRecord, aid: str) -> str:
    """The drone that keeps live agent ``aid`` from its goal by the coordinator's view, or
    ``""``: the agent reports it (:attr:`AgentStats.reports_blocked`), the coordinator holds
    it lost, grounded or landed (:func:`blocker_state`), and its true position, or the
    position the swarm holds it at since it was lost, is within
    :attr:`RunRecord.block_radius_m` of the goal. What the agent believes of a neighbour
    alone is never enough: a flying blocker, or one far from the goal, blocks nothing."""
    st = rec.agents[aid]
    if not st.reports_blocked or not blocker_state(rec, st.blocked_by):
        return ""
    near = [d for d in blocker_distances(rec, aid) if d is not None]
    return st.blocked_by if near and min(near) <= rec.block_radius_m else ""


def settled(rec: RunRecord, aid: str) -> bool:
    """Agent ``aid`` arrived (ground truth), is lost, or is blocked (:func:`blocker_of`)."""
    st = rec.agents[aid]
    return st.arrival_time_s is not None or st.lost or bool(blocker_of(rec, aid))


def fixed_near(rec: RunRecord, aid: str, position: Any, within: float) -> list[dict[str, Any]]:
    """The drones other than ``aid`` that nobody moves by the coordinator's view (lost,
    grounded or landed: :func:`blocker_state`) within ``within`` [m] of ``position``, where
    the swarm holds each (:attr:`AgentStats.held_m`, else its truth), closest first:
    ``{"id", "distance_m", "state"}``."""
    out = []
    for j, other in enumerate(rec.ids):
        state = blocker_state(rec, other) if other != aid else ""
        held = rec.agents[other].held_m
        if not state or (held is None and rec.positions is None):
            continue
        where = held if held is not None else np.asarray(rec.positions)[j]
        d = float(np.linalg.norm(np.asarray(where) - np.asarray(position)))
        if d < within:
            out.append({"id": other, "distance_m": round(d, 3), "state": state})
    return sorted(out, key=lambda e: e["distance_m"])


def _where(truth: float | None, held: float | None) -> str:
    """``"0.21 m from its goal"``, ``"1.00 m from its goal, held 0.58 m from it"``."""
    text = "no truth" if truth is None else f"{truth:.2f} m from its goal"
    return text if held is None else f"{text}, held {held:.2f} m from it"


def blocked_note(rec: RunRecord) -> str:
    """``"; a2 blocked by a0 (lost, 1.00 m from its goal, held 0.58 m from it)"`` for every
    blocked agent, and ``"; a3 not arrived (reports blocked by a5: flying, 1.40 m from its
    goal)"`` for every live agent whose claim the coordinator does not share; ``""`` when
    there are none."""
    parts = []
    for aid in rec.ids:
        st = rec.agents[aid]
        if not st.reports_blocked:
            continue
        where = _where(*blocker_distances(rec, aid))
        state = blocker_state(rec, st.blocked_by) or "flying"
        if blocker_of(rec, aid):
            parts.append(f"{aid} blocked by {st.blocked_by} ({state}, {where})")
        else:
            parts.append(f"{aid} not arrived (reports blocked by {st.blocked_by}: {state}, "
                         f"{where})")
    return "".join(f"; {p}" for p in parts)


def _stats(xs: Samples) -> tuple[float | None, float | None]:
    """The mean and the 99th percentile (None, None: no sample)."""
    return xs.mean(), xs.percentile(99)


def flight_efficiency(rec: RunRecord) -> dict[str, Any]:
    """:func:`protocol.efficiency.efficiency` of the run's ground-truth trajectory."""
    traj = np.asarray(rec.trajectory, dtype=float).reshape(-1, len(rec.ids), 3)
    starts = rec.starts if rec.starts is not None else (traj[0] if len(traj) else rec.goals)
    return efficiency(traj, starts, rec.goals, rec.ids)


def _agent_row(rec: RunRecord, i: int, aid: str, eff: dict[str, Any]) -> dict[str, Any]:
    """One agent's entry in the report (``per_agent``)."""
    st = rec.agents[aid]
    mean, p99 = _stats(st.qp_ms)
    blocker = blocker_of(rec, aid)
    d_truth, d_held = blocker_distances(rec, aid) if st.reports_blocked else (None, None)
    return {
        "id": aid,
        "arrived": st.arrival_time_s is not None,
        "arrival_time_s": st.arrival_time_s,
        "lost": st.lost,
        "lost_at_s": st.lost_at_s,
        "revived_by_datagrams": st.revived,
        "joined_at_s": st.joined_at_s,
        "blocked": bool(blocker),
        "blocked_by": blocker,  # by the coordinator's view (blocker_of)
        "blocker_state": blocker_state(rec, blocker) if blocker else "",
        # what its telemetry claimed (not arrived), and that blocker's distances [m] from
        # its goal: where the truth has it, where the swarm holds it (blocker_distances)
        "reported_blocked_by": st.blocked_by if st.reports_blocked else "",
        "blocker_goal_distance_m": None if d_truth is None else round(d_truth, 3),
        "blocker_held_goal_distance_m": None if d_held is None else round(d_held, 3),
        "grounded": st.grounded,  # ground truth: on the floor at rest at the end
        "qp_ms_mean": mean,
        "qp_ms_p99": p99,
        "periods": st.periods + st.missed_periods,
        "missed_periods": st.missed_periods,
        "telemetry_seen": st.telemetry_seen,
        "max_neighbour_plan_age_s": st.max_plan_age_s,
        "invalid_dropped": st.invalid_dropped,
        "fallbacks": st.fallbacks,
        "brakes": st.brakes,
        "deadlocks": st.deadlocks,
        "failsafe": aid in rec.failsafe_seen,
        "failsafe_brakes": st.failsafe_brakes,
        "failsafe_at_s": list(st.failsafe_at_s),
        **per_agent_efficiency(eff, i),
        **st.traffic(),
        **(per_agent_errors(rec.tracking_error_m, rec.estimate_error_m, i)
           if rec.tracking_error_m is not None and rec.estimate_error_m is not None
           else {}),
    }


def build_report(rec: RunRecord) -> dict[str, Any]:
    """The JSON run report. ``success``: the run ended before its duration with every agent
    arrived (ground truth), lost, or blocked by a lost, grounded or landed drone on its goal
    by the coordinator's view (:func:`blocker_of`), and zero violations of r_min."""
    eff = flight_efficiency(rec)
    per_agent = [_agent_row(rec, i, aid, eff) for i, aid in enumerate(rec.ids)]
    all_qp = Samples()
    for aid in rec.ids:
        all_qp.merge(rec.agents[aid].qp_ms)
    arrived = sum(p["arrived"] for p in per_agent)
    lost = [p["id"] for p in per_agent if p["lost"]]
    blocked = [p["id"] for p in per_agent if p["blocked"]]
    qp_mean, qp_p99 = _stats(all_qp)
    periods = sum(p["periods"] for p in per_agent)
    missed = sum(p["missed_periods"] for p in per_agent)
    success = (rec.termination_time_s is not None and rec.violations == 0
               and rec.truth_count > 0 and arrived > 0
               and all(settled(rec, aid) for aid in rec.ids))
    return {
        "scenario": rec.scenario,
        "success": bool(success),
        "arrived": arrived,
        "agents": len(rec.ids),
        "termination_time_s": rec.termination_time_s,
        "min_distance_m": rec.min_distance_m if math.isfinite(rec.min_distance_m) else None,
        "min_pair": list(rec.min_pair),
        "r_min_m": rec.r_min,
        "violations": rec.violations,
        "qp_ms_mean": qp_mean,
        "qp_ms_p99": qp_p99,
        "max_slack": max((rec.agents[a].slack_max for a in rec.ids), default=0.0),
        "fallbacks": sum(p["fallbacks"] for p in per_agent),
        "brakes": sum(p["brakes"] for p in per_agent),
        "deadlocks_resolved": sum(p["deadlocks"] for p in per_agent),
        "lost": lost,
        "blocked": blocked,
        "blocked_by": {p["id"]: p["blocked_by"] for p in per_agent if p["blocked"]},
        "stuck": [] if rec.stuck is None else [dict(e) for e in rec.stuck.episodes],
        "periods": periods,
        "missed_periods": missed,
        "missed_periods_pct": 100.0 * missed / periods if periods else None,
        "invalid_dropped": sum(p["invalid_dropped"] for p in per_agent),
        "failsafe_brakes": sum(p["failsafe_brakes"] for p in per_agent),
        "duration_s": rec.duration_s,
        "elapsed_s": rec.elapsed_s,
        "message": rec.message,
        "per_agent": per_agent,
        **(swarm_errors(rec.tracking_error_m, rec.estimate_error_m)
           if rec.tracking_error_m is not None and rec.estimate_error_m is not None
           else {"tracking_error_m": None, "estimate_error_m": None}),
        "margin_m": rec.margin_m,
        "margin_why": rec.margin_why,
        "margin_warning": rec.margin_warning(),
        **swarm_efficiency(eff),
        "ids": list(rec.ids),
        "goals": np.asarray(rec.goals).round(6).tolist(),
        "trajectory_10hz": rec.trajectory,
    }


def done(rec: RunRecord, now_s: float | None = None, lost_grace_s: float = 0.0) -> bool:
    """Every agent has arrived, or is lost, or is blocked by a lost, grounded or landed drone
    on its goal by the coordinator's view (:func:`settled`), and at least one agent arrived.

    An agent whose liveliness vanished less than ``lost_grace_s`` before ``now_s`` [s since
    the start] is not settled yet: a lease that expired in a stall of a lossy link comes back
    when the session reconnects (about 1 s), and the agents it blocked move on then.
    """
    sts = [rec.agents[a] for a in rec.ids]
    if now_s is not None and any(
            s.lost and not s.vehicle_lost and s.lost_at_s is not None
            and now_s - s.lost_at_s < lost_grace_s for s in sts):
        return False
    return any(s.arrival_time_s is not None for s in sts) and all(
        settled(rec, a) for a in rec.ids)
