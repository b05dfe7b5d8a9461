"""The fast simulator flies the agent process's own loop: agent a0's inputs recorded in
``simulate`` and replayed into an :class:`agent.runtime.AgentRuntime` built the way
`swarm agent` builds it (:func:`agent.app.runtime_config`, same scenario) give the same
plans, to the bit; a changed input changes them."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from agent.app import AgentConfig, runtime_config
from agent.neighbours import NeighbourPlan
from agent.runtime import AgentRuntime
from agent.vehicles.base import VehicleState
from protocol.messages import Plan
from protocol.scenario import resolve_scenario
from sim.fast import simulate
from sim.network import SimTransport
from sim.plant_vehicle import PlantVehicle

SCENARIO = "paper-8"
AGENT = "a0"
PERIODS = 10


@dataclasses.dataclass
class Period:
    """What agent a0 took in one period: the time, the neighbour plans delivered, the
    mission, the command, when the swarm was last heard, the vehicle state."""

    t: float
    delivered: list[NeighbourPlan]
    mission: Any
    command: Any
    heard: float | None
    state: VehicleState | None = None


@dataclasses.dataclass
class Recording:
    start: list[NeighbourPlan] = dataclasses.field(default_factory=list)
    periods: list[Period] = dataclasses.field(default_factory=list)
    plans: list[Plan] = dataclasses.field(default_factory=list)


class _RecordingSink:
    """Passes every offer on to the runtime's sink and notes the plans offered."""

    def __init__(self, sink: Any, into: list[NeighbourPlan]) -> None:
        self.sink, self.into = sink, into

    def offer(self, plan: NeighbourPlan) -> bool:
        self.into.append(plan)
        return self.sink.offer(plan)

    def offer_many(self, plans: list[NeighbourPlan]) -> list[NeighbourPlan]:
        self.into.extend(plans)
        return self.sink.offer_many(plans)


def record(monkeypatch: pytest.MonkeyPatch) -> Recording:
    """Fly the scenario in the fast simulator, recording a0's inputs and plans."""
    rec = Recording()
    start, poll, publish = SimTransport.start, SimTransport.poll, SimTransport.publish_plan
    latest_state = PlantVehicle.latest_state

    def start_rec(self: SimTransport, sink: Any) -> None:
        if self.agent_id == AGENT:
            sink = _RecordingSink(sink, rec.start)
            self._rec_sink = sink  # type: ignore[attr-defined]
        start(self, sink)

    def poll_rec(self: SimTransport) -> int:
        if self.agent_id != AGENT:
            return poll(self)
        period = Period(self.clock(), [], self.latest_mission(), self.latest_command(), None)
        rec.periods.append(period)
        self._rec_sink.into = period.delivered  # type: ignore[attr-defined]
        n = poll(self)
        period.heard = self.last_heard()
        return n

    def publish_rec(self: SimTransport, plan: Plan) -> None:
        if self.agent_id == AGENT:
            rec.plans.append(plan)
        publish(self, plan)

    def state_rec(self: PlantVehicle) -> VehicleState | None:
        state = latest_state(self)
        if self.index == 0:
            rec.periods[-1].state = state
        return state

    monkeypatch.setattr(SimTransport, "start", start_rec)
    monkeypatch.setattr(SimTransport, "poll", poll_rec)
    monkeypatch.setattr(SimTransport, "publish_plan", publish_rec)
    monkeypatch.setattr(PlantVehicle, "latest_state", state_rec)
    sc = resolve_scenario(SCENARIO)
    assert sc.agents[0].id == AGENT
    simulate(dataclasses.replace(sc, duration=PERIODS * runtime_config(
        AgentConfig(agent_id=AGENT, scenario=SCENARIO)).planner.h))
    monkeypatch.undo()
    assert len(rec.periods) == len(rec.plans) == PERIODS
    return rec


class ReplayClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class ReplayTransport:
    """Gives the runtime the recorded inputs, period by period; keeps what it publishes."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.k = -1
        self.sink: Any = None
        self.plans: list[Plan] = []

    def start(self, sink: Any) -> None:
        self.sink = sink
        for plan in self.rec.start:
            sink.offer(plan)

    def poll(self) -> int:
        self.k += 1
        plans = self.rec.periods[self.k].delivered
        if plans:
            self.sink.offer_many(plans)
        return len(plans)

    def publish_plan(self, plan: Plan) -> None:
        self.plans.append(plan)

    def publish_telemetry(self, telemetry: Any) -> None:
        pass

    def latest_mission(self) -> Any:
        return self.rec.periods[self.k].mission

    def latest_command(self) -> Any:
        return self.rec.periods[self.k].command

    def invalid_dropped(self) -> int:
        return 0

    def last_heard(self) -> float | None:
        return self.rec.periods[self.k].heard

    def close(self) -> None:
        pass


class ReplayVehicle:
    """The recorded vehicle states, one per period (``states`` may differ from them)."""

    def __init__(self, transport: ReplayTransport, states: list[VehicleState]) -> None:
        self.transport, self.states = transport, states

    async def start(self) -> None:
        pass

    def latest_state(self) -> VehicleState:
        return self.states[self.transport.k]

    def follow(self, trajectory: Any, plan: Plan | None = None) -> None:
        pass

    def healthy(self) -> bool:
        return True

    def battery(self) -> None:
        return None

    async def stop(self) -> None:
        pass


def replay(rec: Recording, states: list[VehicleState]) -> list[Plan]:
    """The plans of a runtime built as the agent process builds it, fed ``rec``."""
    transport = ReplayTransport(rec)
    clock = ReplayClock()
    runtime = AgentRuntime(runtime_config(AgentConfig(agent_id=AGENT, scenario=SCENARIO)),
                           ReplayVehicle(transport, states), transport, clock)
    runtime.start_transport()
    for period in rec.periods:
        clock.t = period.t
        runtime.step(period.t)
    return transport.plans


def same_bits(a: Plan, b: Plan) -> bool:
    return (a == b and a.ctrl_pts_m.tobytes() == b.ctrl_pts_m.tobytes()
            and a.t0_ns == b.t0_ns and a.status == b.status)


def test_the_simulators_agent_plans_what_the_agent_process_plans(monkeypatch):
    rec = record(monkeypatch)
    assert rec.start and any(p.delivered for p in rec.periods)  # neighbours were heard
    states = [p.state for p in rec.periods]
    assert all(s is not None for s in states)
    plans = replay(rec, states)  # type: ignore[arg-type]
    assert len(plans) == PERIODS
    assert all(same_bits(a, b) for a, b in zip(rec.plans, plans, strict=True))
    moved = np.any([not np.array_equal(p.ctrl_pts_m, rec.plans[0].ctrl_pts_m)
                    for p in rec.plans])
    assert moved  # the agent flew: the plans are not all one hover

    # one input changed (the state of period 3, 1 mm along x): the plans differ from there
    k = 3
    s = states[k]
    assert s is not None
    bumped = list(states)
    bumped[k] = VehicleState(s.position + np.array([1e-3, 0.0, 0.0]), s.velocity, s.stamp)
    other = replay(rec, bumped)  # type: ignore[arg-type]
    assert all(same_bits(a, b) for a, b in zip(rec.plans[:k], other[:k], strict=True))
    assert not same_bits(rec.plans[k], other[k])
