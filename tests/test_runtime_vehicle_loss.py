"""The runtime when its own vehicle is lost (``vehicle_loss_final``, the MAVSDK path): it
stops planning, points the vehicle at the expected stop point and publishes ``lost`` plans
and telemetry there; neighbours that say ``lost`` get the lost-neighbour extra radius."""

from __future__ import annotations

import numpy as np

from protocol.messages import Command, PlanStatus
from tests.test_runtime import make, neighbour, run_for


def test_lost_vehicle_stops_planning_and_publishes_lost_plans() -> None:
    rt, veh, tr, clock = make(goal=(2.0, 0.0, 1.0), wait=False, vehicle_loss_final=True)
    health = {"ok": True}
    veh.healthy = lambda: health["ok"]  # type: ignore[method-assign]
    run_for(rt, clock, 1.0)
    assert all(p.status == PlanStatus.OK for p in tr.plans)
    assert np.linalg.norm(veh.v) > 0.1
    seen = []
    latest = veh.latest_state

    def record():
        st = latest()
        seen.append(st)
        return st

    veh.latest_state = record  # type: ignore[method-assign]
    health["ok"] = False
    n_before = len(tr.plans)
    run_for(rt, clock, 1.0)
    p_last, moving = seen[0].position, seen[0].velocity  # the state of the detecting period
    assert np.linalg.norm(moving) > 0.1
    lost = tr.plans[n_before:]
    assert len(lost) == 5 and all(p.status == PlanStatus.LOST for p in lost)
    assert rt.vehicle_lost_at is not None
    # a constant plan at the last state plus lost_drift_s times its velocity
    expect = p_last + rt.config.lost_drift_s * moving
    for p in lost:
        assert np.allclose(p.ctrl_pts_m, expect[None, :], atol=0.05)
    assert all(t.status == "lost" for t in tr.telemetry[n_before:])
    # the vehicle is pointed at that stop point, not the goal
    p, v, _ = veh.traj(clock())
    assert np.allclose(p, lost[-1].ctrl_pts_m[0]) and np.allclose(v, 0.0)
    health["ok"] = True  # never recovers: PX4 has left offboard
    run_for(rt, clock, 0.4)
    assert tr.plans[-1].status == PlanStatus.LOST


def test_unhealthy_before_ever_healthy_is_not_lost_and_sim_vehicles_never_are() -> None:
    rt, veh, tr, clock = make(goal=(2.0, 0.0, 1.0), wait=False, vehicle_loss_final=True)
    veh.healthy = lambda: False  # type: ignore[method-assign]
    run_for(rt, clock, 0.4)
    assert rt.vehicle_lost_at is None and tr.plans[-1].status == PlanStatus.OK
    rt2, veh2, tr2, clock2 = make(goal=(2.0, 0.0, 1.0), wait=False)
    veh2.healthy = lambda: False  # type: ignore[method-assign]
    run_for(rt2, clock2, 0.4)
    assert rt2.vehicle_lost_at is None and tr2.plans[-1].status == PlanStatus.OK


def test_a_neighbour_saying_lost_gets_the_extra_radius() -> None:
    rt, _veh, tr, clock = make(goal=(2.0, 0.0, 1.0), wait=False)
    tr.command = Command.START
    rt._sink.offer(neighbour("a1", 0, clock(), [1.0, 1.0, 1.0], status="lost"))
    rep = rt.step(clock())
    assert rep is not None
    (pred,) = [p for p in rep.neighbours if p.id == "a1"]
    assert not pred.cooperative and pred.extra_m == rt.config.lost_extra_m
