"""The agent's failsafe ladder on AgentRuntime with a fake clock, vehicle and transport: the
rungs (plan, hover, land) at the times the settings give, landing down to the volume's
floor, and landing being final."""

from __future__ import annotations

import numpy as np
import pytest
from test_runtime import FakeClock, FakeTransport, FakeVehicle

from agent.ladder import FailsafeLadder, Rung
from agent.planner import PlannerConfig
from agent.runtime import AgentRuntime, RuntimeConfig
from protocol.messages import Command, PlanStatus

VOLUME = ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0))
H = 0.2  # the planner's period [s]


class HeardTransport(FakeTransport):
    """A transport whose swarm was last heard at ``heard`` [s]."""

    def __init__(self, heard: float) -> None:
        super().__init__()
        self.heard: float | None = heard

    def last_heard(self) -> float | None:
        return self.heard


def make(land_after_s: float = 10.0) -> tuple[AgentRuntime, FakeVehicle, HeardTransport,
                                              FakeClock]:
    clock = FakeClock()
    veh = FakeVehicle(clock, (-1.5, 0.0, 1.0))
    tr = HeardTransport(clock())
    cfg = RuntimeConfig(agent_id="a0", planner=PlannerConfig(bounds_min=VOLUME[0],
                                                             bounds_max=VOLUME[1]),
                        goal=(1.5, 0.0, 1.0), wait_for_start=False, volume=VOLUME,
                        radio_loss_s=1.0, land_after_s=land_after_s)
    rt = AgentRuntime(cfg, veh, tr, clock, sleep=clock.sleep)
    rt.start_transport()
    return rt, veh, tr, clock


def fly(rt: AgentRuntime, veh: FakeVehicle, clock: FakeClock, seconds: float,
        tr: HeardTransport, heard: bool = False) -> list[tuple[float, str, np.ndarray]]:
    """Period by period for ``seconds``: (time since start [s], plan status, position)."""
    out = []
    for _ in range(round(seconds / H)):
        if heard:
            tr.heard = clock()
        rt.step(clock())
        out.append((clock() - 1000.0, str(tr.plans[-1].status), veh.p.copy()))
        clock.t += H
    return out


def test_hover_after_radio_loss_s_then_land_after_land_after_s() -> None:
    rt, veh, tr, clock = make(land_after_s=10.0)
    log = fly(rt, veh, clock, 20.0, tr)  # heard last at t = 0, never again
    first = {s: next(t for t, st, _ in log if st == s) for s in ("brake", "landed")}
    assert all(st == "ok" for t, st, _ in log if t <= 1.0)
    assert 1.0 < first["brake"] <= 1.0 + H + 1e-9  # hover: the rung after 1 s of silence
    # hovering: still by 3 s, at its altitude, until 10 s
    hover = [(t, p) for t, st, p in log if 3.0 <= t <= 10.0]
    assert max(float(np.linalg.norm(p - hover[0][1])) for _, p in hover) < 0.01
    assert hover[0][1][2] == pytest.approx(1.0, abs=0.02)
    assert rt.ladder.landing_since is not None
    assert 10.0 < rt.ladder.landing_since - 1000.0 <= 10.0 + H + 1e-6  # land: after 10 s
    assert rt.ladder.land_reason.startswith("nothing heard from the swarm for 10.")
    # descent: straight down from the hover point to the floor, then handed to the vehicle
    descent = [p for t, st, p in log if 10.0 < t < first["landed"]]
    assert all(np.linalg.norm(p[:2] - hover[-1][1][:2]) < 0.02 for p in descent)
    assert 10.0 + 1.0 < first["landed"] < 10.0 + 6.0, first
    assert veh.landed_calls == 1
    assert rt.landed_at == pytest.approx(1000.0 + first["landed"], abs=1e-6)
    landed = [(st, p) for t, st, p in log if t >= first["landed"]]
    assert all(st == "landed" for st, _ in landed)
    assert all(p[2] <= 0.15 for _, p in landed), landed[-1]
    assert tr.telemetry[-1].status == "landed"


def test_heard_again_while_hovering_plans_again_and_never_lands() -> None:
    rt, veh, tr, clock = make()
    log = fly(rt, veh, clock, 4.0, tr)  # 3 s of hover
    assert log[-1][1] == "brake"
    log += fly(rt, veh, clock, 16.0, tr, heard=True)
    assert log[-1][1] == "ok" and rt.ladder.landing_since is None
    assert np.linalg.norm(veh.p - [1.5, 0.0, 1.0]) < 0.15  # flew on to its goal


def test_land_command_lands_and_landing_is_final() -> None:
    rt, veh, tr, clock = make()
    fly(rt, veh, clock, 1.0, tr, heard=True)
    tr.command = Command.LAND
    log = fly(rt, veh, clock, 8.0, tr, heard=True)
    assert rt.ladder.land_reason == "land command"
    assert log[-1][1] == "landed" and veh.p[2] <= 0.15
    tr.command = Command.START  # the coordinator repeats start while it flies: no take-off
    log = fly(rt, veh, clock, 3.0, tr, heard=True)
    assert all(st == "landed" for _, st, _ in log) and veh.p[2] <= 0.15
    assert veh.landed_calls == 1


def test_the_ladder_alone() -> None:
    ladder = FailsafeLadder(1.0, 10.0)
    assert ladder.rung(5.0, None, None) is Rung.PLAN  # never heard anyone: not affected
    assert ladder.rung(5.0, 4.5, None) is Rung.PLAN
    assert ladder.rung(5.0, 3.9, Command.START) is Rung.HOVER
    assert ladder.rung(15.0, 4.9, None) is Rung.LAND and ladder.landing_since == 15.0
    assert ladder.rung(16.0, 16.0, Command.START) is Rung.LAND  # final
    with pytest.raises(ValueError):
        FailsafeLadder(2.0, 1.0)
    assert PlanStatus.LANDED == "landed"


def test_landing_descends_beside_a_neighbour_it_no_longer_hears() -> None:
    from test_runtime import neighbour

    rt, veh, tr, clock = make()
    rt._sink.offer(neighbour("a1", 1, clock(), [-0.5, 0.0, 1.0]))  # hovering 1 m away
    fly(rt, veh, clock, 9.0, tr)
    rt._sink.mark_lost("a1", clock())  # its liveliness gone too
    log = fly(rt, veh, clock, 8.0, tr)
    assert log[-1][1] == "landed" and veh.p[2] <= 0.15
    # a stale neighbour's radius would brake it aloft; landing plans around it instead
    assert min(float(np.linalg.norm(p - [-0.5, 0.0, 1.0])) for _, _, p in log) > 0.3
