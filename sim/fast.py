"""The fast in-process simulator: every agent's own runtime, a simulated network, the
plant, in virtual time.

Each agent is the :class:`agent.runtime.AgentRuntime` that `swarm agent` runs, configured
from the scenario the same way (:func:`agent.runtime.runtime_config_for`), on a
:class:`sim.network.SimTransport` (the other agents' plans through :class:`SimNetwork`:
delay, jitter, loss, hence reordering; seeded; the coordinator's mission and ``start``), a
:class:`sim.plant_vehicle.PlantVehicle` (a drone of the plant) and a virtual clock. This
module keeps only what the real swarm does outside the agents: the plant loop, the
scheduling of the agents' periods, and the ground truth (minimum pair distance, violations,
arrival) from the plant at every plant step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from agent.bspline import SplineBasis
from agent.config import margin_choice_for
from agent.neighbours import NeighbourPlan
from agent.planner_config import PlannerConfig
from agent.qp import QpTemplates
from agent.runtime import AgentRuntime, StepReport, runtime_config_for
from protocol.efficiency import efficiency, per_agent_efficiency, swarm_efficiency
from protocol.error_figures import ErrorStats, margin_warning, per_agent_errors, swarm_errors
from protocol.messages import PlanStatus
from protocol.progress import StuckWatch
from protocol.scenario import Scenario
from protocol.separation import CloseApproaches
from sim.network import SimNetwork, SimTransport, mission_for
from sim.plant import Plant, PlantConfig, tracking_errors
from sim.plant_config import plant_config_for
from sim.plant_vehicle import PlanTracker, PlantVehicle, VirtualClock

__all__ = ["SimNetwork", "SimResult", "simulate"]

FLUSH_STEPS = 100  # plant steps the ground truth keeps at most before it measures them


@dataclass
class SimResult:
    scenario: str
    agents: int
    success: bool
    arrived: int
    termination_time_s: float | None
    min_distance_m: float
    min_pair: tuple[str, str]
    violations: int
    qp_ms_mean: float
    qp_ms_p99: float
    step_ms_mean: float
    step_ms_p99: float
    max_slack: float
    fallbacks: int
    brakes: int  # periods with a braking plan (a too-uncertain neighbour, or a silent swarm)
    deadlocks: int
    sim_time_s: float
    wall_time_s: float
    messages_sent: int
    messages_lost: int
    trajectories: np.ndarray = field(repr=False)  # (samples, n, 3) at 10 Hz
    goals: np.ndarray = field(repr=False)
    r_min: float = 0.3
    ids: tuple[str, ...] = ()
    per_agent: list[dict[str, Any]] = field(default_factory=list)
    failsafe_brakes: int = 0  # times the plant braked a drone whose plans stopped (stalls)
    stalls: dict[str, tuple[float, float]] = field(default_factory=dict)
    # (n, 3) [m] per drone: p50, p99, max of the true position against its setpoint, and of
    # the estimate the agent got against the truth (protocol.error_figures)
    tracking_error_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    estimate_error_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    margin_m: float = 0.15  # the planner's margin the errors are compared with
    margin_why: str = ""  # how the agents derived it (agent.config.margin_choice_for)
    # path ratio, altitude excursion, squared jerk (protocol.efficiency.efficiency)
    efficiency: dict[str, Any] = field(default_factory=dict, repr=False)
    # drones that made no progress toward their goals (protocol.progress.StuckWatch)
    stuck: list[dict[str, Any]] = field(default_factory=list)

    def margin_warning(self) -> str | None:
        """The warning line when the realised tracking errors exceed the planner's margin
        (:func:`protocol.error_figures.margin_warning` at p99), else None."""
        return margin_warning(self.tracking_error_m, self.estimate_error_m, self.margin_m,
                              self.ids)

    def report(self) -> dict[str, Any]:
        """The JSON run report (keys shared with the coordinator's report)."""
        return {
            "scenario": self.scenario,
            "success": self.success,
            "arrived": self.arrived,
            "agents": self.agents,
            "termination_time_s": self.termination_time_s,
            "min_distance_m": self.min_distance_m,
            "min_pair": list(self.min_pair),
            "r_min_m": self.r_min,
            "violations": self.violations,
            "qp_ms_mean": self.qp_ms_mean,
            "qp_ms_p99": self.qp_ms_p99,
            "step_ms_mean": self.step_ms_mean,
            "step_ms_p99": self.step_ms_p99,
            "max_slack": self.max_slack,
            "fallbacks": self.fallbacks,
            "brakes": self.brakes,
            "deadlocks_resolved": self.deadlocks,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "messages_sent": self.messages_sent,
            "messages_lost": self.messages_lost,
            "per_agent": self.per_agent,
            **swarm_errors(self.tracking_error_m, self.estimate_error_m),
            "margin_m": self.margin_m,
            "margin_why": self.margin_why,
            **swarm_efficiency(self.efficiency),
            "stuck": [dict(e) for e in self.stuck],
            **({"failsafe_brakes": self.failsafe_brakes,
                "stalls": {k: list(v) for k, v in self.stalls.items()}} if self.stalls else {}),
        }


def simulate(
    scenario: Scenario,
    *,
    plant_dt: float = 0.01,
    plant_config: PlantConfig | None = None,
    planner_overrides: dict[str, Any] | None = None,
    stale_after_s: float = 0.5,
    settle_s: float = 0.0,
    stagger: bool = True,
    progress: Callable[[float, int, float], None] | None = None,
    stalls: dict[str, tuple[float, float]] | None = None,
) -> SimResult:
    """Fly ``scenario`` in virtual time and return the ground-truth outcome.

    ``plant_dt`` [s]: the plant's step, which must divide the control period.
    ``stagger``: spread the agents' planning instants over the period (as independent
    processes are); False plans all agents at the same instants (the paper's setting).
    ``plant_config``: the vehicles (default: the scenario's [plant] table,
    :func:`sim.plant_config.plant_config_for`); agents plan from their drones' estimates,
    the outcome is measured on the truth.
    ``stalls``: agent id -> (from, to) [s]: that agent does not plan in between (a frozen
    or starved companion computer, the fault ``stop1``). Its drone flies on along its last
    plan, and ``plant_config.failsafe_s`` after that plan the plant brakes it to a hover,
    as the sim (and PX4 on offboard loss) does.
    """
    wall0 = time.perf_counter()
    stalled = _stall_intervals(scenario, stalls or {})
    clock = VirtualClock()
    plant = Plant(scenario.starts(), plant_config or plant_config_for(scenario))
    if plant_config is not None:  # the agents derive their margin from the plant flown
        scenario = scenario.with_plant(**asdict(plant_config))
    net: SimNetwork[NeighbourPlan] = SimNetwork(scenario.network, scenario.n)
    fleet = _Fleet(scenario, plant, net, clock, plant_dt,
                   planner_overrides=planner_overrides or {}, stale_after_s=stale_after_s)
    schedule = _Schedule(scenario.n, fleet.sub, stagger, stalled)
    stats = _AgentStats(scenario.n)
    truth = _GroundTruth(scenario, plant_dt, settle_s,
                         StuckWatch(fleet.ids, scenario.goal_tolerance,
                                    2.0 * fleet.runtimes[0].config.planner.r_plan,
                                    (scenario.bounds_min, scenario.bounds_max)), stats.said,
                         ideal_estimate=plant.config.ideal_estimate)
    ts = 0.0
    for m in range(int(np.ceil(scenario.duration / plant_dt))):
        ts = clock.now = m * plant_dt
        fleet.deliver(ts)
        for i in schedule.due(m, ts):
            stats.add(i, fleet.runtimes[i].step(ts))
        fleet.plant_step(ts)
        truth.measure(m, ts, plant)
        if progress is not None and m % (25 * fleet.sub) == 0:
            truth.flush()
            progress(ts, truth.n_arrived(), truth.min_d)
        if truth.end_step is not None and m >= truth.end_step:
            break
    truth.flush()
    return _result(scenario, fleet, truth, stats, stalled, sim_time=ts + plant_dt,
                   wall_time=time.perf_counter() - wall0)


def _stall_intervals(scenario: Scenario,
                     stalls: dict[str, tuple[float, float]]) -> dict[int, tuple[float, float]]:
    """``stalls`` by agent index; ValueError for an unknown agent or a bad interval."""
    ids = [a.id for a in scenario.agents]
    stalled: dict[int, tuple[float, float]] = {}  # agent index -> (from, to) [s]
    for aid, (t_from, t_to) in stalls.items():
        if aid not in ids:
            raise ValueError(f"stalls: {aid!r} is not an agent of {scenario.name}")
        if not 0.0 <= t_from <= t_to:
            raise ValueError(f"stalls: {aid}: ({t_from}, {t_to}) is not a time interval")
        stalled[ids.index(aid)] = (t_from, t_to)
    return stalled


class _Fleet:
    """The agents (each an :class:`AgentRuntime` on its :class:`SimTransport` and
    :class:`PlantVehicle`), the network between them, and the plant their drones are."""

    def __init__(self, scenario: Scenario, plant: Plant, net: SimNetwork[NeighbourPlan],
                 clock: VirtualClock, plant_dt: float, *, planner_overrides: dict[str, Any],
                 stale_after_s: float) -> None:
        self.plant, self.net, self.plant_dt = plant, net, plant_dt
        self.margin = margin_choice_for(scenario, **planner_overrides)
        self.ids = [a.id for a in scenario.agents]
        starts = scenario.starts()
        self.transports: list[SimTransport] = []
        self.runtimes: list[AgentRuntime] = []
        tracker: PlanTracker | None = None
        templates = QpTemplates()  # one QP-structure cache for every agent of the run
        cfg: PlannerConfig | None = None  # every agent's planner settings (made once)
        for i, spec in enumerate(scenario.agents):
            config = runtime_config_for(scenario, spec.id, planner_overrides=planner_overrides,
                                        planner=cfg, stale_after_s=stale_after_s,
                                        telemetry=False)
            cfg = config.planner
            transport = SimTransport(i, self.ids, starts, net, clock, mission_for(spec, cfg), cfg)
            if tracker is None:
                self.sub = round(cfg.h / plant_dt)
                if self.sub < 1 or abs(self.sub * plant_dt - cfg.h) > 1e-9:
                    raise ValueError(f"plant_dt {plant_dt} must divide the control period "
                                     f"{cfg.h}")
                tracker = PlanTracker(SplineBasis(cfg.degree, cfg.n_ctrl, cfg.horizon_s), plant_dt,
                                      np.repeat(starts[:, None, :], cfg.n_ctrl, 1))
            runtime = AgentRuntime(config, PlantVehicle(i, plant, tracker, clock), transport,
                                   clock, templates=templates)
            runtime.start_transport()
            self.transports.append(transport)
            self.runtimes.append(runtime)
        assert tracker is not None
        self.tracker = tracker

    def deliver(self, now: float) -> None:
        """Hand the plans due by ``now`` [s] to their receivers' transports."""
        transports = self.transports
        if self.net.due(now):
            for r, msg in self.net.deliver(now):
                transports[r].receive(msg)

    def plant_step(self, now: float) -> None:
        """The drones track their plans over one plant step from ``now`` [s]."""
        tracker = self.tracker
        self.plant.take_setpoints(tracker.pva(), tracker.commanded)
        tracker.advance()
        self.plant.step(self.plant_dt, now)


class _Schedule:
    """When each of ``n`` agents plans: agent i at plant steps ``phase[i] + k * sub`` (spread
    over the period with ``stagger``, as independent processes are, so a delay shorter than
    a period still changes what each one sees), except within its stall interval [s]."""

    def __init__(self, n: int, sub: int, stagger: bool,
                 stalled: dict[int, tuple[float, float]]) -> None:
        self.sub = sub
        self.stalled = stalled
        self._at: list[list[int]] = [[] for _ in range(sub)]  # by plant step modulo sub
        for i in range(n):
            self._at[(i * sub) // n if stagger else 0].append(i)

    def due(self, m: int, ts: float) -> list[int]:
        """The agents that plan at plant step ``m`` (time ``ts`` [s]), in index order."""
        due = self._at[m % self.sub]
        if not self.stalled:
            return due
        return [i for i in due
                if not (i in self.stalled and self.stalled[i][0] <= ts < self.stalled[i][1])]


class _AgentStats:
    """What each agent's periods reported: QP and step times [ms], largest slack [m],
    fallbacks and brakes."""

    def __init__(self, n: int) -> None:
        self.qp_ms: list[list[float]] = [[] for _ in range(n)]
        self.step_ms: list[list[float]] = [[] for _ in range(n)]
        self.max_slack = 0.0
        self.fallbacks = [0] * n
        self.brakes = [0] * n
        self.status = [""] * n  # each agent's last status, and its conflicts then
        self.conflicts = [0] * n

    def add(self, i: int, report: StepReport | None) -> None:
        if report is None:
            return
        res = report.result
        self.status[i], self.conflicts[i] = str(res.status), int(res.conflicts)
        self.qp_ms[i].append(res.qp_ms)
        self.step_ms[i].append(res.step_ms)
        self.max_slack = max(self.max_slack, res.slack_max)
        self.fallbacks[i] += res.status is PlanStatus.FALLBACK
        self.brakes[i] += res.status is PlanStatus.BRAKE

    def said(self, i: int) -> dict[str, Any]:
        """Agent ``i``'s last status and conflicts (for a stuck episode)."""
        return {"status": self.status[i], "conflicts": self.conflicts[i]}


class _GroundTruth:
    """The outcome measured on the plant at every plant step of ``plant_dt`` [s]: the
    closest pair, steps closer than ``r_min``, arrivals, termination, the failsafe's brakes
    and the positions at 10 Hz (fed to ``stuck``, with the agents' own words from
    ``said``); the run ends ``settle_s`` [s] after termination.

    Arrivals, termination and the 10 Hz samples are taken at every step (the run's end and
    the stuck episodes depend on them); the closest pair, the failsafe's brakes and the
    tracking errors only feed the outcome, so each step keeps the plant's arrays (which a
    plant step replaces, never changes) and :meth:`flush` measures the steps since the last
    flush at once (every :data:`FLUSH_STEPS` steps, and before a progress report), with the
    same sums as one step at a time."""

    def __init__(self, scenario: Scenario, plant_dt: float, settle_s: float,
                 stuck: StuckWatch, said: Callable[[int], dict[str, Any]], *,
                 ideal_estimate: bool = True) -> None:
        self.stuck, self.said = stuck, said
        n = scenario.n
        self.goals = scenario.goals()
        self.r_min, self.tolerance = scenario.r_min, scenario.goal_tolerance
        self.plant_dt, self.settle_s = plant_dt, settle_s
        self.min_d, self.min_pair = float("inf"), (-1, -1)
        self.close = CloseApproaches()
        self.violations = 0
        self.arrived_at: list[float | None] = [None] * n
        self.termination: float | None = None
        self.end_step: int | None = None
        self.failsafe = np.zeros(n, dtype=int)  # the plant's failsafe brakes per drone
        self._was_braking = np.zeros(n, dtype=bool)
        self.traj: list[np.ndarray] = []
        self._traj_every = max(1, round(0.1 / plant_dt))  # trajectory samples at 10 Hz
        self.tracking, self.estimate = ErrorStats(n), ErrorStats(n)
        self._ideal = ideal_estimate  # the plant's estimate is the truth: no estimate errors
        # the steps not yet flushed: true positions, failsafe masks, tracked pairs
        self._positions: list[np.ndarray] = []
        self._braking: list[np.ndarray] = []
        self._tracked: list[tuple[np.ndarray, np.ndarray]] = []

    def measure(self, m: int, ts: float, plant: Plant) -> None:
        """After the plant step ``m`` from ``ts`` [s]."""
        self._positions.append(plant.positions)
        self._braking.append(plant.braking)
        self._tracked.append(plant.tracked())
        if len(self._positions) >= FLUSH_STEPS:
            self.flush()
        if not self._ideal:  # else every error is 0, the figures too
            self.estimate.add(plant.estimate_errors())
        off = plant.positions - self.goals
        inside = np.sqrt(np.add.reduce(off * off, axis=1)) <= self.tolerance  # the norm
        if np.count_nonzero(inside):  # any(), without its Python-level wrapper
            t = ts + self.plant_dt
            for i in np.nonzero(inside)[0].tolist():
                if self.arrived_at[i] is None:
                    self.arrived_at[i] = t
            if self.termination is None and inside.all():
                self.termination = t
                self.end_step = m + int(np.ceil(self.settle_s / self.plant_dt))
                # every drone at its goal: every stuck episode ends now, also between two
                # trajectory samples
                self.stuck.update(t, plant.positions, self.goals, context=self.said)
        if m % self._traj_every == self._traj_every - 1:
            self.traj.append(plant.positions.copy())
            self.stuck.update(ts + self.plant_dt, self.traj[-1], self.goals, context=self.said)

    def n_arrived(self) -> int:
        return sum(a is not None for a in self.arrived_at)

    def flush(self) -> None:
        """Measure the steps kept since the last flush: the failsafe's brakes that began,
        the tracking errors, the closest pair (steps closer than ``r_min``)."""
        if not self._positions:
            return
        braking = np.stack(self._braking)  # (steps, n)
        self.failsafe += np.count_nonzero(
            braking > np.concatenate((self._was_braking[None], braking[:-1])), axis=0)
        self._was_braking = braking[-1]
        self.tracking.add_rows(tracking_errors(np.stack([t for t, _ in self._tracked]),
                                               np.stack([r for _, r in self._tracked])))
        self._closest(self._positions)
        self._positions, self._braking, self._tracked = [], [], []

    def _closest(self, steps: list[np.ndarray]) -> None:
        """The closest pair at each of ``steps`` (positions (n, 3) [m]), wherever it can be
        closer than the closest so far or than r_min (as CloseApproaches.below says)."""
        each = self.close.closest_each(np.stack(steps))
        if each is None:
            for positions in steps:
                self._take_pair(self.close.below(positions, max(self.min_d, self.r_min)))
            return
        for dist, a, b in zip(*each, strict=True):
            if dist < max(self.min_d, self.r_min):
                self._take_pair((dist, a, b))

    def _take_pair(self, close: tuple[float, int, int] | None) -> None:
        """A step's closest pair (distance [m], i < j), if it was below the bound."""
        if close is not None:
            d, a, b = close
            if d < self.min_d:
                self.min_d, self.min_pair = d, (a, b)
            if d < self.r_min:
                self.violations += 1


def _result(scenario: Scenario, fleet: _Fleet, truth: _GroundTruth, stats: _AgentStats,
            stalled: dict[int, tuple[float, float]], *, sim_time: float,
            wall_time: float) -> SimResult:
    """The run's :class:`SimResult`."""
    ids, n = fleet.ids, scenario.n
    all_qp = np.concatenate([np.asarray(q) for q in stats.qp_ms])
    all_step = np.concatenate([np.asarray(q) for q in stats.step_ms])
    per_agent = [
        {"id": ids[i], "arrived": truth.arrived_at[i] is not None,
         "arrival_time_s": truth.arrived_at[i],
         "qp_ms_mean": float(np.mean(stats.qp_ms[i])),
         "qp_ms_p99": float(np.percentile(stats.qp_ms[i], 99)),
         "fallbacks": stats.fallbacks[i], "brakes": stats.brakes[i],
         **({"failsafe_brakes": int(truth.failsafe[i])} if stalled else {})}
        for i in range(n)
    ]
    tracking, estimate = truth.tracking.figures(), truth.estimate.figures()
    starts = scenario.starts()
    flown = np.concatenate([starts[None], np.asarray(truth.traj).reshape(-1, n, 3)])
    eff = efficiency(flown, starts, truth.goals, ids)  # from rest at the starts at t = 0
    for i, entry in enumerate(per_agent):
        entry.update(per_agent_errors(tracking, estimate, i))
        entry.update(per_agent_efficiency(eff, i))
    a, b = truth.min_pair
    return SimResult(
        scenario=scenario.name, agents=n,
        success=truth.termination is not None and truth.violations == 0,
        arrived=truth.n_arrived(), termination_time_s=truth.termination,
        min_distance_m=truth.min_d, min_pair=(ids[a], ids[b]) if a >= 0 else ("", ""),
        violations=truth.violations,
        qp_ms_mean=float(all_qp.mean()), qp_ms_p99=float(np.percentile(all_qp, 99)),
        step_ms_mean=float(all_step.mean()), step_ms_p99=float(np.percentile(all_step, 99)),
        max_slack=stats.max_slack, fallbacks=sum(stats.fallbacks), brakes=sum(stats.brakes),
        deadlocks=sum(rt.planner.deadlocks for rt in fleet.runtimes),
        sim_time_s=sim_time, wall_time_s=wall_time,
        messages_sent=fleet.net.sent, messages_lost=fleet.net.lost,
        trajectories=np.array(truth.traj), goals=truth.goals, r_min=scenario.r_min,
        ids=tuple(ids), per_agent=per_agent, failsafe_brakes=int(truth.failsafe.sum()),
        stalls={ids[i]: interval for i, interval in stalled.items()},
        tracking_error_m=tracking, estimate_error_m=estimate,
        margin_m=fleet.runtimes[0].config.planner.margin, margin_why=fleet.margin.why,
        efficiency=eff, stuck=list(truth.stuck.episodes),
    )
