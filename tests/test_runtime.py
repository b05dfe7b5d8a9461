"""The agent runtime with a fake vehicle, a fake transport and a fake clock (no zenoh)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from agent.neighbours import NeighbourPlan
from agent.planner import Planner, PlannerConfig
from agent.runtime import AgentRuntime, RuntimeConfig
from agent.transport import neighbour_plan_from_wire
from agent.vehicles.base import BatteryReading, VehicleState
from protocol.messages import Command, Mission, Plan, PlanStatus


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        self.t += dt


class FakeVehicle:
    """Follows the trajectory perfectly: the state is the trajectory at the clock's time."""

    def __init__(self, clock: FakeClock, position=(0.0, 0.0, 1.0)) -> None:
        self.clock = clock
        self.p = np.array(position, float)
        self.v = np.zeros(3)
        self.traj = None
        self.step_cost: dict[int, float] = {}  # call index -> seconds the step "takes"
        self.calls = 0

    def latest_state(self) -> VehicleState:
        cost = self.step_cost.get(self.calls, 0.0)
        self.calls += 1
        if self.traj is not None:
            p, v, _ = self.traj(self.clock())
            self.p, self.v = np.array(p), np.array(v)
        state = VehicleState(self.p.copy(), self.v.copy(), self.clock())
        self.clock.t += cost
        return state

    def follow(self, trajectory, plan=None) -> None:
        self.traj = trajectory
        self.traj_plan = plan

    def healthy(self) -> bool:
        return True

    def battery(self) -> BatteryReading | None:
        return getattr(self, "reading", None)

    def land(self) -> None:
        self.landed_calls = getattr(self, "landed_calls", 0) + 1

    async def start(self) -> None:
        pass

    async def stop(self) -> None:
        pass


class FakeTransport:
    def __init__(self) -> None:
        self.plans: list[Plan] = []
        self.telemetry = []
        self.mission: Mission | None = None
        self.command: Command | None = None
        self.sink = None
        self.dropped = 0

    def start(self, sink) -> None:
        self.sink = sink

    def poll(self) -> int:
        return 0

    def last_heard(self):
        return None

    def publish_plan(self, plan: Plan) -> None:
        self.plans.append(plan)

    def publish_telemetry(self, telemetry) -> None:
        self.telemetry.append(telemetry)

    def latest_mission(self):
        return self.mission

    def latest_command(self):
        return self.command

    def invalid_dropped(self) -> int:
        return self.dropped

    def close(self) -> None:
        pass


def make(goal=None, wait=True, position=(0.0, 0.0, 1.0), **kw):
    clock = FakeClock()
    veh = FakeVehicle(clock, position)
    tr = FakeTransport()
    cfg = RuntimeConfig(agent_id="a0", planner=PlannerConfig(), goal=goal, wait_for_start=wait,
                        **kw)
    rt = AgentRuntime(cfg, veh, tr, clock, sleep=clock.sleep)
    rt.start_transport()
    return rt, veh, tr, clock


def run_for(rt: AgentRuntime, clock: FakeClock, seconds: float) -> None:
    async def go() -> None:
        stop = asyncio.Event()
        t_end = clock() + seconds

        async def sleep(dt: float) -> None:
            await FakeClock.sleep(clock, dt)
            if clock() >= t_end:
                stop.set()

        rt.sleep = sleep
        await rt.run(stop)

    asyncio.run(go())


def neighbour(sender: str, seq: int, t0: float, points, status="ok") -> NeighbourPlan:
    ctrl = np.array(points, float)
    if ctrl.ndim == 1:
        ctrl = np.repeat(ctrl[None], 6, 0)
    return NeighbourPlan(sender, seq, t0, ctrl, 3.0, 3, float(np.sqrt(3.0)), status)


def test_without_goal_it_holds_and_publishes_hold_plans() -> None:
    rt, veh, tr, clock = make(goal=None)
    run_for(rt, clock, 2.0)
    assert rt.periods == 10 and rt.missed_periods == 0
    assert [p.seq - tr.plans[0].seq for p in tr.plans] == list(range(10))
    assert tr.plans[0].seq == int(1000.0 * 1e6)  # the epoch: the clock at start [us]
    assert all(p.status == PlanStatus.HOLD for p in tr.plans)
    assert np.linalg.norm(veh.p - [0.0, 0.0, 1.0]) < 1e-6
    assert tr.plans[-1].t0_ns == round(clock.t * 1e9 - 0.2e9)  # t0 on the injected clock
    tel = tr.telemetry[-1]
    assert not tel.arrived and tel.neighbours == 0 and tel.blocked_by == ""


def test_waits_for_start_then_flies_to_the_goal_and_reports_arrival() -> None:
    rt, veh, tr, clock = make(goal=(1.0, 0.0, 1.0))
    run_for(rt, clock, 1.0)
    assert np.linalg.norm(veh.p - [0.0, 0.0, 1.0]) < 1e-6  # no start yet: holds
    tr.command = Command.START
    run_for(rt, clock, 4.0)
    assert np.linalg.norm(veh.p - [1.0, 0.0, 1.0]) < 0.1
    assert tr.telemetry[-1].arrived and tr.plans[-1].status == PlanStatus.OK
    tr.command = Command.STOP
    run_for(rt, clock, 0.4)
    assert tr.plans[-1].status == PlanStatus.HOLD


def test_deadlines_are_absolute_and_late_periods_are_counted() -> None:
    rt, veh, tr, clock = make(goal=None)
    t0 = clock()
    veh.step_cost = {3: 0.35}  # the 4th step takes 0.35 s: the 5th deadline is 0.15 s late
    run_for(rt, clock, 2.0)
    assert rt.missed_periods == 1
    assert rt.periods == 9  # 10 deadlines in 2 s, one skipped
    stamps = np.array([p.t0_ns / 1e9 for p in tr.plans]) - t0
    k = np.round(stamps / 0.2)
    assert np.allclose(stamps, k * 0.2, atol=1e-6)  # every step started on a deadline
    assert 4 not in k  # the late one was skipped
    assert tr.telemetry[-1].missed_periods == 1


def test_a_step_late_by_less_than_half_a_period_is_not_missed() -> None:
    rt, veh, _tr, clock = make(goal=None)
    veh.step_cost = {2: 0.25}  # next deadline late by 0.05 s < h/2
    run_for(rt, clock, 2.0)
    assert rt.missed_periods == 0 and rt.periods == 10


def _held_for_4_s(fresh: bool) -> tuple[int, set[PlanStatus]]:
    """Deadlocks detected and plan statuses sent over 4 s of a drone that does not move,
    its states fresh or (``fresh`` False) one state that grows old: the plant is down."""
    rt, veh, tr, clock = make(goal=(2.0, 0.0, 1.0), wait=False)
    t0 = clock()
    held = VehicleState(np.array([0.0, 0.0, 1.0]), np.zeros(3), t0)

    def state() -> VehicleState:
        return VehicleState(held.position, held.velocity, clock()) if fresh else held

    veh.latest_state = state
    for k in range(20):
        clock.t = t0 + k * 0.2
        # a neighbour hovering beside the path, 0.8 m away: constrained, not in the way
        rt._sink.offer(neighbour("a1", k, clock.t, [0.0, 0.8, 1.0]))
        rep = rt.step(clock.t)
        assert rep is not None and rep.result.conflicts == 1
    return rt.planner.deadlocks, {p.status for p in tr.plans}


def test_a_plant_outage_is_not_read_as_a_deadlock() -> None:
    """The sim (or the telemetry) goes away for 4 s: the agent plans on from the last state
    it has, which does not move. That is no deadlock even with a neighbour constrained: the
    runtime restarts the planner's stall window while the state is too old (a restarted sim
    sent drones circling their goals on escapes: tests/test_faults_swarm.py, sim-restart).
    The same 4 s with fresh states of a drone that does not move is one."""
    deadlocks, statuses = _held_for_4_s(fresh=False)
    assert deadlocks == 0 and PlanStatus.ESCAPE not in statuses
    deadlocks, statuses = _held_for_4_s(fresh=True)
    assert deadlocks == 1 and PlanStatus.ESCAPE in statuses


def test_mission_sets_goal_and_rebuilds_planner_for_its_bounds() -> None:
    rt, _veh, tr, clock = make(goal=None, wait=False)
    tr.mission = Mission(sender="coordinator", seq=1, stamp_ns=1, goal_m=(0.5, 0.5, 1.0),
                         start_m=(0.0, 0.0, 1.0), r_min_m=0.25, bounds_min_m=(-3, -3, 0),
                         bounds_max_m=(3, 3, 3))
    run_for(rt, clock, 0.2)
    assert rt.planner.config.r_min == 0.25 and rt.planner.config.bounds_max == (3, 3, 3)
    assert np.allclose(rt.goal, [0.5, 0.5, 1.0])
    assert tr.plans[-1].r_safe_m == pytest.approx(0.25 + PlannerConfig().margin)
    assert tr.plans[-1].v_max_mps == pytest.approx(np.sqrt(3.0))


def test_late_neighbour_plan_is_evaluated_at_its_age_and_stale_one_grows() -> None:
    rt, _veh, _tr, clock = make(goal=None)
    planner = Planner(PlannerConfig())
    moving = planner.braking_ctrl(np.array([[1.0, 0.0, 1.0], [1.0 + 0.2 / 3.333, 0, 1]]))
    now = clock()
    rt._sink.offer(neighbour("a1", 5, now - 0.3, moving))
    rt._sink.offer(neighbour("a1", 4, now, np.zeros((6, 3))))  # older seq: dropped
    rep = rt.step(now)
    assert rep is not None
    (pred,) = rep.neighbours
    expect = planner.basis.basis(0.3 + planner.sample_times) @ moving
    assert np.allclose(pred.positions, expect)
    # committing planners (the default): one replan (at 0.2 s) may have moved it by
    # offset + accel * 0.1^2 / 2
    cfg = PlannerConfig()
    assert pred.extra_m == pytest.approx(cfg.commit_offset_m + 0.5 * cfg.commit_accel * 0.01)
    assert rep.telemetry.oldest_plan_age_s == pytest.approx(0.3)
    assert rt.table.dropped_old == 1
    later = now + 1.5  # age 1.8 s: 9 replans since, 1.6, 1.4, ..., 0 s into them
    (pred,) = rt.step(later).neighbours
    taus = 1.8 - 0.2 * np.arange(1, 10)
    assert pred.extra_m == pytest.approx(9 * cfg.commit_offset_m
                                         + 0.5 * cfg.commit_accel * float(np.sum(taus**2)))
    assert pred.extra_m < 1.3 * np.sqrt(3.0)  # the speed rule's 1.3 s past the bound


def test_lost_neighbour_is_a_fixed_obstacle_and_blocks_a_goal_it_sits_on() -> None:
    rt, veh, _tr, clock = make(goal=(1.0, 0.0, 1.0), wait=False, position=(0.4, 0.0, 1.0))
    veh.follow = lambda _traj, _plan=None: None  # the vehicle stays where it is, at rest
    now = clock()
    # a1 hovers 0.15 m from our goal, then its liveliness vanishes
    rt._sink.offer(neighbour("a1", 1, now - 0.1, [1.1, 0.1, 1.0]))
    rep = rt.step(now)
    assert rep.telemetry.blocked_by == ""  # alive neighbours are not blockers
    rt._sink.mark_lost("a1", now + 0.05)
    rep = rt.step(now + 0.2)
    fixed = [p for p in rep.neighbours if not p.cooperative]
    assert [p.id for p in fixed] == ["a1"]
    assert np.allclose(fixed[0].positions, [1.1, 0.1, 1.0])
    assert fixed[0].extra_m == pytest.approx(0.1)  # lost_extra_m
    assert rt.step(now + 1.4).telemetry.blocked_by == ""  # not for 2 s yet
    assert rt.step(now + 2.4).telemetry.blocked_by == "a1"
    rt._sink.mark_alive("a1")
    rep = rt.step(now + 2.6)
    assert all(p.cooperative for p in rep.neighbours) and rep.telemetry.blocked_by == ""


def test_a_lost_neighbour_far_from_the_goal_does_not_block() -> None:
    rt, veh, _tr, clock = make(goal=(1.0, 0.0, 1.0), wait=False, position=(0.4, 0.0, 1.0))
    veh.follow = lambda _traj, _plan=None: None
    now = clock()
    rt._sink.offer(neighbour("a1", 1, now, [1.0, 0.8, 1.0]))  # 0.8 m from the goal
    rt._sink.mark_lost("a1", now)
    for k in range(20):
        rep = rt.step(now + 0.2 * k)
    assert rep.telemetry.blocked_by == ""


def test_lost_moving_neighbour_gets_obstacles_up_to_its_coasting_distance() -> None:
    rt, _veh, _tr, clock = make(goal=None)
    planner = Planner(PlannerConfig())
    c = planner.basis.vel_map[0, 1]
    ctrl = planner.braking_ctrl(np.array([[1.0, 0.0, 1.0], [1.0 + 1.0 / c, 0.0, 1.0]]))
    now = clock()
    rt._sink.offer(neighbour("a2", 1, now, ctrl))
    rt._sink.mark_lost("a2", now)
    obstacles = rt._lost_obstacles(now)
    ends = np.array([o.positions[0] for o in obstacles])
    # speed 1 m/s along +x: obstacles every <= 0.2 m up to 0.6 m further
    assert ends[-1][0] == pytest.approx(1.6, abs=1e-6)
    assert np.all(np.diff(ends[:, 0]) <= 0.2 + 1e-9)
    assert all(not o.cooperative for o in obstacles)


def test_telemetry_carries_the_transport_drop_count() -> None:
    rt, _veh, tr, clock = make(goal=None)
    tr.dropped = 17
    rep = rt.step(clock())
    assert rep.telemetry.invalid_dropped == 17


def test_no_state_yet_publishes_nothing() -> None:
    rt, veh, tr, clock = make(goal=None)
    veh.latest_state = lambda: None
    assert rt.step(clock()) is None
    assert tr.plans == [] and rt.no_state_periods == 1


def test_wire_plan_converts_to_neighbour_plan() -> None:
    ctrl = np.arange(18, dtype=float).reshape(6, 3)
    msg = Plan(sender="a3", seq=9, stamp_ns=5, ctrl_pts_m=ctrl, t0_ns=1_500_000_000,
               horizon_s=3.0, degree=3, r_safe_m=0.4, v_max_mps=1.7, status=PlanStatus.LOST)
    nb = neighbour_plan_from_wire(msg)
    assert (nb.sender, nb.seq, nb.t0, nb.horizon_s, nb.degree, nb.v_max_mps, nb.status) == (
        "a3", 9, 1.5, 3.0, 3, 1.7, "lost")
    assert np.array_equal(nb.ctrl, ctrl)


def test_two_runtimes_exchanging_plans_stay_apart() -> None:
    """Two agents flying head-on through fake transports wired to each other."""
    clock = FakeClock()
    vs = [FakeVehicle(clock, (-1.0, 0.0, 1.0)), FakeVehicle(clock, (1.0, 0.0, 1.0))]
    ts = [FakeTransport(), FakeTransport()]
    rts = [AgentRuntime(RuntimeConfig(agent_id=f"a{i}", goal=g, wait_for_start=False),
                        vs[i], ts[i], clock)
           for i, g in enumerate([(1.0, 0.0, 1.0), (-1.0, 0.0, 1.0)])]
    for rt in rts:
        rt.start_transport()
    dmin = np.inf
    for _ in range(40):
        for i, rt in enumerate(rts):
            rt.step(clock())
            ts[1 - i].sink.offer(neighbour_plan_from_wire(ts[i].plans[-1]))
        for _ in range(20):
            clock.t += 0.01
            for v in vs:
                v.latest_state()
            dmin = min(dmin, float(np.linalg.norm(vs[0].p - vs[1].p)))
    assert dmin >= 0.3
    assert all(t.telemetry[-1].arrived for t in ts)


def test_agent_core_never_imports_zenoh_or_mavsdk() -> None:
    import subprocess
    import sys

    code = ("import sys, agent.runtime, agent.transport, agent.config; "
            "print(sorted(m for m in ('zenoh', 'mavsdk') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "[]"


def test_vehicle_factory_imports_mavsdk_only_when_asked() -> None:
    import subprocess
    import sys

    code = ("import sys; from agent.app import AgentConfig, make_vehicle; "
            "v = make_vehicle(AgentConfig(agent_id='a0', vehicle='mavsdk', "
            "mavlink='udpin://127.0.0.1:14999', origin=(1.0, 2.0, 0.0)), None, lambda: 0.0); "
            "print(type(v).__name__, v.url, v.origin_enu.tolist(), 'mavsdk' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "MavsdkVehicle udpin://127.0.0.1:14999 [1.0, 2.0, 0.0] True"


def test_a_stop_in_flight_holds_where_the_drone_can_stop_without_flying_back() -> None:
    """Stopped at speed, the drone brakes to rest ahead of where the command found it and
    stays there: it never turns back to the point of the command."""
    rt, veh, tr, clock = make(goal=(3.0, 0.0, 1.0), wait=False)
    run_for(rt, clock, 1.2)
    x_cmd, vx = float(veh.p[0]), float(veh.v[0])
    assert vx > 0.5  # in flight
    tr.command = Command.STOP
    xs = []
    for _ in range(20):
        run_for(rt, clock, 0.2)
        xs.append(float(veh.p[0]))
    print(f"stop at x {x_cmd:.3f} m, {vx:.2f} m/s: farthest {max(xs):.3f}, rest {xs[-1]:.3f}")
    assert xs[-1] > x_cmd + 0.05  # it stopped ahead
    assert max(xs) - xs[-1] < 0.02  # and did not come back
    assert abs(float(veh.v[0])) < 0.02 and tr.plans[-1].status == PlanStatus.HOLD
