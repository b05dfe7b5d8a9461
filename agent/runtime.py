"""The agent's control loop: read the state, take the neighbours' newest plans, plan,
publish, send the setpoint, publish telemetry. Pure: the clock, the sleep, the vehicle and
the transport are injected; this module never imports zenoh or mavsdk.

Timing: periods start on absolute deadlines ``t_k = t_0 + k h`` of the injected clock (no
drift). A period whose start is later than its deadline by more than ``h / 2`` is counted
as missed and skipped; the loop moves on to the next deadline that can still be met.

Modes: an agent without a goal, or with one but (``wait_for_start``) before the
coordinator's ``start``, or after ``stop``/``hold``, *holds* (``land`` lands: the failsafe
ladder below): it keeps planning
with its hold point as the goal (so it still gives way) and publishes those plans with
status ``hold``, so that the others avoid it.

Plan time: a plan's control points are pinned to the measured position and velocity, so the
plan starts at the state's stamp (when it was measured), not at ``now``, whenever that
state is at most ``max_state_age_s`` old (the shared wall clock stamps both). A vehicle link
with latency then gets a plan that agrees with where the drone was, and samples it at the
current time; a plan from an old state started at ``now`` would put the drone behind its
plan by the state's age times its speed.

Radio loss: the neighbours hold an agent whose liveliness vanished as a fixed obstacle, which
is only right if its drone stops. A drone whose vehicle link is onboard keeps flying when
only its radio fails, so the agent brakes to a hover itself when it has heard nothing from
the swarm (no neighbour plan, no mission) for ``radio_loss_s``, and plans again once it
hears the swarm again. A lone agent that never heard anyone is not affected.

Lost neighbours: the neighbour table holds a neighbour whose liveliness vanished at its
predicted position. A vehicle that stops receiving setpoints keeps tracking its last one
(position with velocity feed-forward) until its failsafe brakes it, so it can end up
further along: up to about ``lost_drift_s`` times its speed at the loss. The runtime
therefore adds fixed obstacles along that segment (see docs/architecture.md). A neighbour
that says ``lost`` in its own plan gets the same extra radius.

Failsafe ladder (:mod:`agent.ladder`): a neighbour's plan too old to plan around: brake;
nothing heard from the swarm for ``radio_loss_s``: hover; for ``land_after_s``, or a ``land``
command: land. Landing plans a descent to the flight volume's floor below where it began
(still around the neighbours it knows); once down the vehicle's own land mode takes over
(:meth:`agent.vehicles.base.Vehicle.land`) and the agent publishes a constant plan there with
status ``landed`` each period.

Own vehicle lost (``RuntimeConfig.vehicle_loss_final``, the MAVSDK vehicle): once the vehicle
was healthy and then reports unhealthy (link or telemetry gone), the vehicle's own failsafe
flies it; the runtime stops planning for good, points the vehicle at where it expects the
drone to stop (last state plus ``lost_drift_s`` times its velocity), and each period publishes
a constant plan there with status ``lost`` (neighbours hold it as a fixed obstacle) and
telemetry with status ``lost``.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agent.battery_check import BatteryCheck
from agent.bspline import SplineBasis
from agent.config import planner_config_for
from agent.ladder import FailsafeLadder, Rung, touched_down
from agent.neighbours import NeighbourTable
from agent.planner import (
    NeighbourPrediction,
    NeighbourSet,
    Planner,
    PlannerConfig,
    PlannerError,
    PlanResult,
    QpTemplates,
)
from agent.state_check import state_refusal
from agent.transport import Transport
from agent.vehicles.base import Vehicle
from protocol.clock import to_ns
from protocol.codec import DropCounter
from protocol.messages import (
    Command,
    Mission,
    Plan,
    PlanStatus,
    Telemetry,
)
from protocol.plan_inputs import InputsLog
from protocol.scenario import Scenario
from protocol.sequence import seq_origin

__all__ = ["AgentRuntime", "RuntimeConfig", "StepReport", "runtime_config_for"]

log = logging.getLogger("agent")

HOLD_SETTLE_MPS = 0.05  # below this speed [m/s] a holding drone's hold point stays put

Clock = Callable[[], float]
Sleep = Callable[[float], Awaitable[None]]


@dataclass(frozen=True)
class RuntimeConfig:
    """Settings of one agent's loop. Units: m, s."""

    agent_id: str
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    goal: tuple[float, float, float] | None = None  # known goal (e.g. from --scenario)
    goal_tolerance: float = 0.1  # arrived: within this of the goal [m]
    wait_for_start: bool = True  # fly only after the coordinator's "start"
    stale_after_s: float = 0.5  # neighbour plans older than this grow their radius
    lost_drift_s: float = 0.6  # a lost vehicle may coast this long times its speed [s]
    lost_extra_m: float = 0.1  # extra radius around a lost vehicle's obstacles [m]
    blocked_after_s: float = 2.0  # report blocked_by after this long stopped near it [s]
    blocked_speed_mps: float = 0.1  # "stopped": slower than this [m/s]
    vehicle_loss_final: bool = False  # an unhealthy vehicle (after a healthy one) is lost
    radio_loss_s: float = 1.0  # nothing heard from the swarm this long: brake and hover
    land_after_s: float = 10.0  # ... this long: land (agent.ladder)
    plan_at_state_time: bool = True  # plans start at the state's stamp (see the module doc)
    max_state_age_s: float = 1.0  # ... if it is at most this old; else at ``now``
    telemetry: bool = True  # publish telemetry every period (False: none is made, for a
    # host that reads the outcome elsewhere: the fast simulator measures the plant)
    volume: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    # the scenario's flight volume (min, max corners) [m]: a mission must lie inside it
    # grown by volume_margin_m (None, without a scenario: a mission sets the volume)
    volume_margin_m: float = 2.0  # vehicle positions must lie inside the flight volume
    # (the scenario's, else the planner's current bounds) grown by this much [m]
    touchdown_m: float = 0.15  # landing: down within this of the volume's floor [m]


def runtime_config_for(scenario: Scenario, agent_id: str, *,
                       goal: tuple[float, float, float] | None = None,
                       planner_overrides: dict[str, Any] | None = None,
                       planner: PlannerConfig | None = None,
                       **loop: Any) -> RuntimeConfig:
    """Agent ``agent_id``'s settings for flying ``scenario``: the scenario's planner settings
    (:func:`agent.config.planner_config_for`, with ``planner_overrides``; or ``planner``, what
    that gave for another agent of the same scenario and overrides), its goal [m] unless
    ``goal`` is given, its goal tolerance; ``loop``: any other :class:`RuntimeConfig` field.
    The one way both the agent process and the fast simulator configure an agent."""
    spec = scenario.agent(agent_id)
    if planner is None:
        planner = planner_config_for(scenario, **(planner_overrides or {}))
    return RuntimeConfig(agent_id=agent_id, planner=planner,
                         goal=goal if goal is not None else spec.goal,
                         goal_tolerance=scenario.goal_tolerance,
                         volume=(scenario.bounds_min, scenario.bounds_max), **loop)


@dataclass(frozen=True)
class StepReport:
    """What one period did (for tests and logs)."""

    result: PlanResult
    plan: Plan
    telemetry: Telemetry | None  # None with ``RuntimeConfig.telemetry`` False
    neighbours: NeighbourSet  # the predictions planned with (iterates as NeighbourPrediction)


class _Sink:
    """Forwards transport events to the neighbour table and remembers, per neighbour, when
    its liveliness vanished (thread-safe through the table's lock and the GIL: single
    assignments only)."""

    def __init__(self, table: NeighbourTable) -> None:
        self.table = table
        self.lost_at: dict[str, float] = {}
        self.offer = table.offer
        self.offer_many = table.offer_many
        self.offer_columns = table.offer_columns
        self.set_far = table.set_far

    def mark_lost(self, sender: str, now: float) -> None:
        self.table.mark_lost(sender, now)
        self.lost_at.setdefault(sender, now)

    def mark_alive(self, sender: str) -> None:
        self.table.mark_alive(sender)
        self.lost_at.pop(sender, None)


class AgentRuntime:
    """One agent: call :meth:`step` each period, or :meth:`run` to loop on deadlines."""

    def __init__(
        self,
        config: RuntimeConfig,
        vehicle: Vehicle,
        transport: Transport,
        clock: Clock,
        sleep: Sleep = asyncio.sleep,
        templates: QpTemplates | None = None,
    ) -> None:
        self.config = config
        self._templates = templates if templates is not None else QpTemplates()
        self.vehicle = vehicle
        self.transport = transport
        self.clock = clock
        self.sleep = sleep
        self.planner = Planner(config.planner, self._templates)
        self.table = NeighbourTable(config.agent_id, config.stale_after_s,
                                    commitment=self.planner.config.commitment)
        self._sink = _Sink(self.table)
        self.goal: np.ndarray | None = (
            None if config.goal is None else np.asarray(config.goal, dtype=float)
        )
        self._mission: Mission | None = None
        self._hold: np.ndarray | None = None
        self._hold_settled = False  # the hold point is where the drone came to rest
        self.plan_seq = self.telemetry_seq = seq_origin(clock())  # protocol.sequence
        self.periods = 0  # periods run
        self.missed_periods = 0  # periods started late by more than h/2, or skipped
        self.messages = 0  # samples the transport took (plans, batches, missions) so far
        self.plans_used = 0  # neighbours predicted for the planner, summed over periods
        self.no_state_periods = 0  # periods without a vehicle state yet
        self.last: StepReport | None = None
        self._started = False
        self._bases: dict[tuple[int, int, float], SplineBasis] = {}
        self._blocker_id = ""
        self._blocked_since = -math.inf
        self._vehicle_was_healthy = False
        self.vehicle_lost_at: float | None = None  # when the own vehicle was declared lost
        self._lost_point: np.ndarray | None = None
        self._state_stamp = 0.0
        self.fallbacks = 0  # periods whose QP was not solved (the plan brakes)
        self._radio_lost = False
        self.ladder = FailsafeLadder(config.radio_loss_s, config.land_after_s)
        self.landed_at: float | None = None  # when the drone was down after landing
        self._land_point: np.ndarray | None = None  # where landing began, then where down
        self._fallback_logged = -math.inf
        self._solver_logged = -math.inf  # when a fallback to Clarabel was last logged
        self._v_max_for: PlannerConfig | None = None  # the config self._v_max is of
        self._volume_of: object = None  # what self._volume_m was made from
        self._volume_m: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.zeros(3))
        self._v_max = 0.0
        self.refused = DropCounter(config.agent_id, logger=log)  # inputs refused, by reason
        self.battery = BatteryCheck(self.refused, vehicle.battery)  # as telemetry reports it
        self._refused_mission: Mission | None = None
        self._good_state: tuple[np.ndarray, np.ndarray] | None = None  # last plausible one
        self.step_errors = 0  # periods that raised (each answered by a braking plan)
        self._error_logged = -math.inf
        # called with each period's report (metrics); what it raises is logged, not flown
        self.step_observer: Callable[[StepReport], None] | None = None
        # every planner call's inputs go here when set (swarm agent --publish-inputs)
        self.inputs: InputsLog | None = None
        self._restarted = False  # the deadlock detector's progress restarted this period

    # ------------------------------------------------------------------ lifecycle
    def start_transport(self) -> None:
        """Let the transport deliver neighbour events into this agent's table."""
        if not self._started:
            self.transport.start(self._sink)
            self._started = True

    async def run(self, stop: asyncio.Event) -> None:
        """Loop on absolute deadlines until ``stop`` is set."""
        self.start_transport()
        h = self.planner.config.h
        deadline = self.clock()
        while not stop.is_set():
            now = self.clock()
            if now - deadline > 0.5 * h:
                self.missed_periods += 1  # late by more than h/2: skip this deadline
                deadline += h
                continue
            if now < deadline:
                await self.sleep(deadline - now)
                continue
            try:
                self.step(now)
            except Exception as exc:  # no input may end the agent: it brakes
                self._step_failed(now, exc)
            self._observe()
            self.periods += 1
            deadline += h

    def _observe(self) -> None:
        """Hand the period's report to :attr:`step_observer`; its failure is only logged."""
        if self.step_observer is None or self.last is None:
            return
        try:
            self.step_observer(self.last)
        except Exception:
            log.exception("%s: step observer failed", self.config.agent_id)

    # ------------------------------------------------------------------ one period
    def flying(self) -> bool:
        """True when the agent flies to its goal (else it holds)."""
        if self.goal is None:
            return False
        cmd = self.transport.latest_command()
        if cmd in (Command.STOP, Command.HOLD, Command.LAND):
            return False
        return cmd == Command.START or not self.config.wait_for_start

    def _apply_mission(self) -> None:
        """Take the transport's newest mission if it is one this agent can fly (see
        :meth:`_mission_planner`); else keep the current one and count the refusal."""
        mission = self.transport.latest_mission()
        if mission is None or mission is self._mission or mission is self._refused_mission:
            return
        try:
            planner = self._mission_planner(mission)
        except (PlannerError, ValueError) as exc:
            self._refused_mission = mission
            self.refused.drop("mission", f"mission refused, the current one kept: {exc}")
            return
        self._mission = mission
        self.goal = np.array(mission.goal_m, dtype=float)
        if planner is not None:
            self.planner = planner

    @property
    def _volume(self) -> tuple[np.ndarray, np.ndarray]:
        """The flight volume inputs are checked against, grown by ``volume_margin_m``: the
        scenario's (a mission cannot widen it), else the planner's current bounds."""
        source = self.config.volume if self.config.volume is not None else self.planner.config
        if self._volume_of is not source:
            lo, hi = (self.config.volume if self.config.volume is not None
                      else (self.planner.config.bounds_min, self.planner.config.bounds_max))
            m = self.config.volume_margin_m
            self._volume_of = source
            self._volume_m = np.asarray(lo, float) - m, np.asarray(hi, float) + m
        return self._volume_m

    def _mission_planner(self, mission: Mission) -> Planner | None:
        """The planner for ``mission`` (None: the current one flies it).

        :raises PlannerError: its flight volume is not inside the agent's (grown by
            ``volume_margin_m``), its start or goal is outside its own volume, or the planner
            cannot fly with its settings."""
        lo, hi = mission.bounds_min_m, mission.bounds_max_m
        vlo, vhi = self._volume
        if self.config.volume is not None and ((lo < vlo).any() or (hi > vhi).any()):
            raise PlannerError(f"flight volume {np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()}"
                               f" m is not inside {np.round(vlo, 2).tolist()}.."
                               f"{np.round(vhi, 2).tolist()} m")
        for name, p in (("goal", mission.goal_m), ("start", mission.start_m)):
            if (p < lo).any() or (p > hi).any():
                raise PlannerError(f"{name} {np.round(p, 2).tolist()} m is outside its flight "
                                   "volume")
        cfg = self.planner.config
        new = replace(cfg, r_min=mission.r_min_m,
                      bounds_min=(float(lo[0]), float(lo[1]), float(lo[2])),
                      bounds_max=(float(hi[0]), float(hi[1]), float(hi[2])))
        if new == cfg:
            return None
        return Planner(new, self._templates)  # validates the settings: PlannerError

    def _lost_obstacles(self, now: float) -> NeighbourSet:
        """Fixed obstacles along the segment a lost neighbour may coast (see module doc)."""
        out = []
        n_s = len(self.planner.sample_times)
        for sender, t_lost in list(self._sink.lost_at.items()):
            plan = self.table.plan(sender)
            if plan is None:
                continue
            key = (plan.degree, len(plan.ctrl), plan.horizon_s)
            basis = self._bases.get(key)
            if basis is None:
                if len(self._bases) >= 16:  # bounded, whatever layouts the neighbours send
                    self._bases.clear()
                basis = self._bases[key] = SplineBasis(*key)
            p, v, _ = basis.evaluate(plan.ctrl, t_lost - plan.t0)
            drift = self.config.lost_drift_s * v
            n_pts = max(1, math.ceil(float(np.linalg.norm(drift)) / 0.2))
            for k in range(1, n_pts + 1):
                q = p + drift * (k / n_pts)
                out.append(NeighbourPrediction(sender, np.repeat(q[None, :], n_s, 0),
                                               self.config.lost_extra_m, cooperative=False))
        return NeighbourSet.of(out, n_s)

    def _check_vehicle(self, now: float, pos: np.ndarray, vel: np.ndarray) -> bool:
        """True once the own vehicle is lost (see the module doc)."""
        if self.vehicle_lost_at is not None:
            return True
        if not self.config.vehicle_loss_final:
            return False
        if self.vehicle.healthy():
            self._vehicle_was_healthy = True
            return False
        if not self._vehicle_was_healthy:
            return False
        self.vehicle_lost_at = now
        self._lost_point = pos + self.config.lost_drift_s * vel
        p = self._lost_point.copy()
        zero = np.zeros(3)
        self.vehicle.follow(lambda _t: (p, zero, zero))
        log.error("%s: vehicle link lost (last state at %s m, %.1f s old): its failsafe holds "
                  "it; stopped planning, publishing plan status lost at %s m",
                  self.config.agent_id, np.round(pos, 2).tolist(), now - self._state_stamp,
                  np.round(p, 2).tolist())
        return True

    def _rung(self, now: float) -> Rung:
        """The failsafe ladder's rung this period; says when landing begins."""
        landing = self.ladder.landing_since is not None
        rung = self.ladder.rung(now, self.transport.last_heard(), self.transport.latest_command())
        if rung is Rung.LAND and not landing:
            log.warning("%s: landing: %s", self.config.agent_id, self.ladder.land_reason)
        return rung

    def _floor(self) -> float:
        """The flight volume's floor [m, world z]: where a landing ends."""
        lo = self.config.volume[0] if self.config.volume is not None \
            else self.planner.config.bounds_min
        return float(lo[2])

    def _down(self, pos: np.ndarray, vel: np.ndarray) -> bool:
        return touched_down(pos, vel, self._floor(), self.config.touchdown_m)

    def _land_target(self, pos: np.ndarray) -> np.ndarray:
        """The floor under where landing began [m]."""
        if self._land_point is None:
            self._land_point = np.array([pos[0], pos[1], self._floor()], dtype=float)
        return self._land_point

    def _landed_step(self, now: float, pos: np.ndarray) -> None:
        """Down after landing: the first time, hand the drone to the vehicle's land mode;
        each period a constant ``landed`` plan on the floor where it came down (the sim's
        drone settles there), and telemetry."""
        if self.landed_at is None:
            self.landed_at = now
            self._land_point = np.array([pos[0], pos[1], self._floor()], dtype=float)
            log.warning("%s: landed at %s m, %.1f s after landing began", self.config.agent_id,
                        np.round(pos, 2).tolist(), now - (self.ladder.landing_since or now))
            self.vehicle.land()
        assert self._land_point is not None
        self._fixed_step(now, self._land_point, PlanStatus.LANDED)

    def publish_lost(self, now: float, position: np.ndarray) -> Plan:
        """Publish a constant plan at ``position`` [m] with status ``lost`` (neighbours keep
        clear of it as a fixed obstacle): the vehicle cannot fly as planned."""
        return self._publish_fixed(now, position, PlanStatus.LOST)

    def _publish_fixed(self, now: float, position: np.ndarray, status: PlanStatus) -> Plan:
        ctrl = np.repeat(np.asarray(position, dtype=float).reshape(1, 3),
                         self.planner.config.n_ctrl, 0)
        return self._publish_plan(now, now, ctrl, status)

    def _lost_step(self, now: float, goal: np.ndarray | None) -> None:
        assert self._lost_point is not None
        self._fixed_step(now, self._lost_point, PlanStatus.LOST, goal)

    def _fixed_step(self, now: float, point: np.ndarray, status: PlanStatus,
                    goal: np.ndarray | None = None) -> None:
        """A constant plan at ``point`` [m] with ``status`` (a landed vehicle pointed at it;
        a lost one was pointed once, at the loss), and telemetry with that status."""
        plan = self._publish_fixed(now, point, status)
        if status is not PlanStatus.LOST:
            p, zero = np.asarray(point, dtype=float), np.zeros(3)
            self.vehicle.follow(lambda _t: (p, zero, zero), plan)
        if not self.config.telemetry:
            return
        tel = Telemetry(
            sender=self.config.agent_id, seq=self.telemetry_seq, stamp_ns=to_ns(now), qp_ms=0.0,
            step_ms=0.0, status=str(status), slack_max=0.0, conflicts=0,
            neighbours=0, oldest_plan_age_s=0.0, missed_periods=self.missed_periods,
            invalid_dropped=self.transport.invalid_dropped() + self.refused.total, arrived=False,
            goal_m=goal if goal is not None else point, blocked_by="",
            deadlocks=self.planner.deadlocks, **self.battery.fields())
        self.telemetry_seq += 1
        self.transport.publish_telemetry(tel)

    def step(self, now: float) -> StepReport | None:
        """One period at time ``now`` [s]; None while the vehicle has no state yet, once the
        vehicle is lost or once it landed (then a ``lost`` or ``landed`` plan and telemetry
        go out instead)."""
        self.messages += self.transport.poll()
        state = self.vehicle.latest_state()
        measured = None if state is None else self._plausible_state(state.position,
                                                                    state.velocity)
        if state is None or (measured is None and self._good_state is None):
            self.no_state_periods += 1
            return None
        if measured is not None:
            self._state_stamp = state.stamp
            self._good_state = measured
        pos, vel = measured if measured is not None else self._good_state  # type: ignore[misc]
        if self._check_vehicle(now, pos, vel):
            self._lost_step(now, self.goal)
            return None
        self._apply_mission()
        rung = self._rung(now)
        if rung is Rung.LAND and (self.landed_at is not None or self._down(pos, vel)):
            self._landed_step(now, pos)
            return None
        flying = self.flying() and rung is not Rung.LAND
        target = self._land_target(pos) if rung is Rung.LAND else self._target(now, flying, pos, vel)
        t_plan = self._plan_time(now, self._state_stamp if measured is not None else now)
        preds = self.table.prediction_set(t_plan, self.planner.sample_times,
                                          self.planner.reach(t_plan, pos))
        self.plans_used += len(preds)
        obstacles = self._with_lost(preds, t_plan)
        if rung is Rung.LAND:  # descend around them, however uncertain: never brake aloft
            np.minimum(obstacles.extra, self.planner.config.brake_extra_m, out=obstacles.extra)
        if measured is None:  # an implausible reading: brake from the last good state
            result = self.planner.brake(pos, vel, t_plan)
        else:
            result = self._plan(now, t_plan, pos, vel, target, obstacles, rung)
        if self.inputs is not None:
            self.inputs.call(self.planner, self.plan_seq, to_ns(now),
                             "brake" if measured is None or self._radio_lost else "plan",
                             self._restarted, t_plan, pos, vel, target, obstacles)
        status = self._status(result, flying)
        plan_msg = self._publish_plan(now, t_plan, result.plan.ctrl, status)
        self.vehicle.follow(result.plan.sample, plan_msg)
        tel = None
        if self.config.telemetry:
            goal = self.goal if self.goal is not None else target
            arrived = flying and float(np.linalg.norm(pos - goal)) <= self.config.goal_tolerance
            blocked_by = self._blocked_by(now, flying and not arrived, vel, goal, obstacles)
            tel = self._publish_telemetry(now, result, status, preds, goal, arrived, blocked_by)
        self.last = StepReport(result, plan_msg, tel, preds)
        return self.last

    def _plausible_state(self, position: object, velocity: object
                         ) -> tuple[np.ndarray, np.ndarray] | None:
        """The vehicle's reading as arrays (3,) if it is plausible
        (:func:`agent.state_check.state_refusal`); else None, counted (reason ``state``,
        logged rate-limited): the step then brakes from the last good state."""
        state, why = state_refusal(position, velocity, *self._volume)
        if state is None:
            self.refused.drop("state", f"vehicle state refused ({why}): braking from the "
                              "last good state")
        return state

    def _step_failed(self, now: float, exc: Exception) -> None:
        """A period raised: count it, say why (at most every 5 s, with the traceback), and
        brake from the last good state so the drone stops instead of flying a stale plan."""
        self.step_errors += 1
        if now - self._error_logged >= 5.0:
            self._error_logged = now
            log.error("%s: period failed (%d so far), braking: %s: %s", self.config.agent_id,
                      self.step_errors, type(exc).__name__, exc, exc_info=exc)
        if self._good_state is None:
            return
        try:
            pos, vel = self._good_state
            result = self.planner.brake(pos, vel, now)
            if self.inputs is not None:
                self.inputs.call(self.planner, self.plan_seq, to_ns(now), "brake", False, now,
                                 pos, vel, pos, NeighbourSet.empty(len(self.planner.sample_times)))
            plan = self._publish_plan(now, now, result.plan.ctrl, PlanStatus.BRAKE)
            self.vehicle.follow(result.plan.sample, plan)
        except Exception as again:  # the loop must live; counted above
            log.debug("%s: braking after a failed period failed too: %s", self.config.agent_id,
                      again)

    def _target(self, now: float, flying: bool, pos: np.ndarray, vel: np.ndarray
                ) -> np.ndarray:
        """Where to plan to: the goal when flying (the run has started), else the hold
        point: the position [m] where the hold began, and once the drone has come to rest
        (slower than :data:`HOLD_SETTLE_MPS`) or turns back towards it, the position where
        it did, so a stop at speed brakes to rest and does not fly back to where the command
        found it."""
        if flying:
            self.table.run_started(now)
            self._hold = None
            assert self.goal is not None
            return self.goal
        if self._hold is None:
            self._hold = pos.copy()
            self._hold_settled = float(np.linalg.norm(vel)) <= HOLD_SETTLE_MPS
        elif not self._hold_settled and (float(np.linalg.norm(vel)) <= HOLD_SETTLE_MPS
                                         or float(np.dot(vel, self._hold - pos)) > 0.0):
            self._hold = pos.copy()  # at rest, or turning back: hold here
            self._hold_settled = True
        return self._hold

    def _plan_time(self, now: float, stamp: float) -> float:
        """When [s] the plan starts: where and when the drone was measured (``stamp``), so
        that a state that took a while to arrive (a slow vehicle link) still gives a plan
        that agrees with the drone's past, and whoever samples the plan at the current time
        finds the drone on it; ``now`` for a state too old for that."""
        age = now - stamp
        self._restarted = age > self.config.max_state_age_s
        if self._restarted:
            # no fresh state (the plant or its telemetry is down): the drone is not seen to
            # move, which must not read as a deadlock once the states come back
            self.planner.restart_progress()
        fresh = self.config.plan_at_state_time and 0.0 <= age <= self.config.max_state_age_s
        return stamp if fresh else now

    def _with_lost(self, preds: NeighbourSet, t_plan: float) -> NeighbourSet:
        """The obstacles to plan around: ``preds`` (the fixed ones of lost neighbours with
        ``lost_extra_m`` more radius, in place) and the segments lost neighbours may coast."""
        if np.count_nonzero(preds.cooperative) < len(preds.cooperative):
            fixed = np.flatnonzero(~preds.cooperative).tolist()
            lost_ids = set(self._sink.lost_at) | self.table.lost_plan_ids()
            for j in fixed:
                if preds.ids[j] in lost_ids:
                    preds.extra[j] += self.config.lost_extra_m
        if not self._sink.lost_at:
            return preds
        return NeighbourSet.concat([preds, self._lost_obstacles(t_plan)])

    def _plan(self, now: float, t_plan: float, pos: np.ndarray, vel: np.ndarray,
              target: np.ndarray, obstacles: NeighbourSet, rung: Rung) -> PlanResult:
        """This period's plan from ``t_plan``: to ``target``, or a braking plan on the
        ladder's hover rung (see the module doc)."""
        heard = self.transport.last_heard()
        if rung is Rung.HOVER and heard is not None:
            # Our radio is down (or everyone else is): the neighbours will soon hold us as
            # a fixed obstacle where they last saw us heading, which is only true if we stop.
            if not self._radio_lost:
                log.warning("%s: nothing heard from the swarm for %.1f s: braking to a hover "
                            "until it is heard again", self.config.agent_id, now - heard)
            self._radio_lost = True
            return self.planner.brake(pos, vel, t_plan)
        if self._radio_lost and rung is Rung.PLAN:
            log.info("%s: the swarm is heard again: planning", self.config.agent_id)
        self._radio_lost = False
        fallbacks = self.planner.solver_fallbacks
        result = self.planner.plan(pos, vel, target, obstacles, t_plan)
        if self.planner.solver_fallbacks != fallbacks and now - self._solver_logged >= 5.0:
            self._solver_logged = now
            log.warning("%s: QP solver failed (%s); Clarabel solved it instead (%d times so "
                        "far)", self.config.agent_id, self.planner.solver_failure,
                        self.planner.solver_fallbacks)
        if result.status is PlanStatus.FALLBACK:
            self.fallbacks += 1
            if now - self._fallback_logged >= 5.0:
                self._fallback_logged = now
                log.warning("%s: QP not solved (%s) with %d neighbours constrained; braking "
                            "(%d fallbacks so far)", self.config.agent_id,
                            result.solver_status, result.conflicts, self.fallbacks)
        return result

    @staticmethod
    def _status(result: PlanResult, flying: bool) -> PlanStatus:
        """The status the plan carries on the wire."""
        if result.status is PlanStatus.BRAKE:
            return PlanStatus.BRAKE
        if result.status is not PlanStatus.OK:
            return PlanStatus.FALLBACK
        return result.flown_status if flying else PlanStatus.HOLD

    def _publish_plan(self, now: float, t_plan: float, ctrl: np.ndarray,
                      status: PlanStatus) -> Plan:
        """Publish control points ``ctrl`` [m] (n_ctrl, 3) starting at ``t_plan`` [s] as this
        period's plan, stamped ``now`` [s]; returns the wire plan."""
        cfg = self.planner.config
        plan = Plan(sender=self.config.agent_id, seq=self.plan_seq, stamp_ns=to_ns(now),
                    ctrl_pts_m=ctrl, t0_ns=to_ns(t_plan), horizon_s=cfg.horizon_s,
                    degree=cfg.degree, r_safe_m=cfg.r_plan, v_max_mps=self._v_max_norm(),
                    status=status)
        self.plan_seq += 1
        self.transport.publish_plan(plan)
        return plan

    def _v_max_norm(self) -> float:
        """The planner's speed bound [m/s]: the norm of its per-axis limits."""
        cfg = self.planner.config
        if self._v_max_for is not cfg:
            self._v_max_for, self._v_max = cfg, float(np.linalg.norm(cfg.v_max))
        return self._v_max

    def _blocked_by(self, now: float, on_the_way: bool, vel: np.ndarray, goal: np.ndarray,
                    obstacles: NeighbourSet) -> str:
        """The fixed obstacle that has kept this agent (flying, not arrived: ``on_the_way``)
        from its goal for ``blocked_after_s`` (see :meth:`_blocker`), or ``""``."""
        blocker = self._blocker(goal, vel, obstacles) if on_the_way else ""
        if blocker and blocker == self._blocker_id:
            return blocker if now - self._blocked_since >= self.config.blocked_after_s else ""
        self._blocker_id, self._blocked_since = blocker, now
        return ""

    def _publish_telemetry(self, now: float, result: PlanResult, status: PlanStatus,
                           preds: NeighbourSet, goal: np.ndarray, arrived: bool,
                           blocked_by: str) -> Telemetry:
        """Publish this period's health figures; returns them."""
        tel = Telemetry(
            sender=self.config.agent_id, seq=self.telemetry_seq, stamp_ns=to_ns(now),
            qp_ms=max(0.0, result.qp_ms), step_ms=max(0.0, result.step_ms),
            status=str(status), slack_max=max(0.0, result.slack_max),
            conflicts=result.conflicts, neighbours=preds.known,
            # the oldest plan in use: the cooperative neighbours' (a fixed obstacle has none)
            oldest_plan_age_s=(max(0.0, now - preds.oldest_t0) if preds.oldest_t0 < math.inf
                               else 0.0),
            missed_periods=self.missed_periods,
            invalid_dropped=self.transport.invalid_dropped() + self.refused.total,
            arrived=bool(arrived), goal_m=goal, blocked_by=blocked_by,
            deadlocks=self.planner.deadlocks, plans_received=self.table.offered,
            plans_used=self.plans_used, messages=self.messages, **self.battery.fields(),
        )
        self.telemetry_seq += 1
        self.transport.publish_telemetry(tel)
        return tel

    def _blocker(self, goal: np.ndarray, vel: np.ndarray,
                 obstacles: NeighbourSet) -> str:
        """The nearest fixed obstacle (lost or landed neighbour) that keeps this agent from
        its goal, or ``""``. Certainly blocking: closer to the goal than the radius the
        planner keeps from it (planning radius plus its extra radius) minus the arrival
        tolerance. Possibly blocking, if the agent has (nearly) stopped: closer than that
        radius widened by the tilt of the faces, plus the tolerance."""
        cfg = self.planner.config
        tol = self.config.goal_tolerance
        stopped = float(np.linalg.norm(vel)) <= self.config.blocked_speed_mps
        widen = 1.0 / math.cos(math.radians(cfg.tilt_deg))
        best, best_d = "", math.inf
        for j in np.flatnonzero(~obstacles.cooperative).tolist():
            d = float(np.linalg.norm(obstacles.positions[j, 0] - goal))
            radius = cfg.r_plan + float(obstacles.extra[j])
            blocking = d < radius - tol or (stopped and d < radius * widen + tol)
            if blocking and d < best_d:
                best, best_d = obstacles.ids[j], d
        return best
