"""No input kills, silences or blinds an agent: missions, controls, plans, batches and
vehicle readings are checked by meaning and refused with a counted reason; the agent keeps
flying (or brakes) and says why. Fake vehicle, fake transport and fake clock, and the Zenoh
transport's handlers fed samples directly (no zenoh session)."""

from __future__ import annotations

import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.neighbour_set import Reach
from agent.neighbours import MAX_LAYOUTS, NeighbourPlan, NeighbourTable
from agent.zenoh_transport import ZenohTransport
from protocol import keys
from protocol.codec import encode
from protocol.messages import MIN_HORIZON_S, Command, Control, Mission, Plan, PlanStatus
from protocol.sequence import EPOCH_JUMP, new_epoch, seq_origin, seq_plausible
from tests.test_runtime import make, run_for

SW = "s1"
VOLUME = ((-1.8, -1.8, 0.0), (1.8, 1.8, 2.0))  # paper scenarios' bounds: as from --scenario


def mission(sender: str = "coordinator", goal=(1.0, 1.0, 1.0), lo=(-1.8, -1.8, 0.0),
            hi=(1.8, 1.8, 2.0), start=(0.0, 0.0, 1.0), r_min: float = 0.3,
            stamp_ns: int | None = None) -> Mission:
    """A mission stamped now (the transport refuses stamps far from its wall clock)."""
    return Mission(sender=sender, seq=1, stamp_ns=time.time_ns() if stamp_ns is None
                   else stamp_ns, goal_m=goal, start_m=start, r_min_m=r_min,
                   bounds_min_m=lo, bounds_max_m=hi)


# --------------------------------------------------------------------------- missions


@pytest.mark.parametrize(("bad", "why"), [
    # a volume 2 cm tall: no planner can climb out of a deadlock in it
    (mission(lo=(-1.8, -1.8, 0.99), hi=(1.8, 1.8, 1.01), goal=(1.0, 1.0, 1.0),
             start=(0.0, 0.0, 1.0)), "invalid planner settings: deadlock_climb_m"),
    (mission(lo=(-5000, -5000, 0), hi=(5000, 5000, 9000)), "is not inside"),
    (mission(goal=(1.7, 1.7, 1.9), hi=(1.0, 1.0, 2.0)), "goal [1.7, 1.7, 1.9] m is outside"),
])
def test_a_mission_the_planner_cannot_fly_is_refused_and_the_current_one_kept(
        bad: Mission, why: str, caplog: pytest.LogCaptureFixture) -> None:
    rt, _veh, tr, clock = make(goal=(1.0, -1.0, 1.0), wait=False, volume=VOLUME)
    before = rt.planner.config
    tr.mission = bad
    run_for(rt, clock, 1.0)  # on main the first period raised PlannerError: the agent exited
    assert rt.periods == 5 and len(tr.plans) == 5
    assert rt.planner.config is before and np.allclose(rt.goal, [1.0, -1.0, 1.0])
    assert rt.refused.count("mission") == 1  # once per mission, not once a period
    assert why in caplog.text
    assert tr.telemetry[-1].invalid_dropped == 1
    tr.mission = mission(goal=(0.5, 0.5, 1.0))  # a good one is taken after a bad one
    run_for(rt, clock, 0.2)
    assert np.allclose(rt.goal, [0.5, 0.5, 1.0])


def test_without_a_scenario_a_mission_sets_the_volume_and_positions_are_checked_in_it() -> None:
    rt, _veh, tr, clock = make(goal=None, wait=False)  # no --scenario: no volume of its own
    tr.mission = mission(goal=(8.0, 0.0, 1.0), lo=(-10, -10, 0), hi=(10, 10, 5),
                         start=(0.0, 0.0, 1.0))
    run_for(rt, clock, 0.4)
    assert rt.planner.config.bounds_max == (10, 10, 5) and rt.refused.total == 0
    lo, hi = rt._volume
    assert lo.tolist() == [-12, -12, -2] and hi.tolist() == [12, 12, 7]
    from agent.runtime import runtime_config_for
    from protocol.scenario import resolve_scenario

    assert runtime_config_for(resolve_scenario("paper-8"), "a0").volume == VOLUME  # --scenario


# --------------------------------------------------------------------------- vehicle


@pytest.mark.parametrize("velocity", [(np.nan, 0.0, 0.0), (0.0, np.inf, 0.0), (80.0, 0.0, 0.0)])
def test_an_implausible_vehicle_reading_brakes_from_the_last_good_state(velocity) -> None:
    rt, veh, tr, clock = make(goal=(1.5, 0.0, 1.0), wait=False)
    run_for(rt, clock, 1.0)
    good = veh.p.copy()
    assert tr.plans[-1].status == PlanStatus.OK
    bad = np.array(velocity, float)
    real_state = veh.latest_state
    veh.latest_state = lambda: SimpleNamespace(position=good, velocity=bad, stamp=clock())
    n = len(tr.plans)
    run_for(rt, clock, 0.6)  # on main a NaN made PlannerError escape the step
    assert [p.status for p in tr.plans[n:]] == [PlanStatus.BRAKE] * 3
    assert np.allclose(tr.plans[-1].ctrl_pts_m[0], good, atol=1e-6)  # from the good state
    assert rt.refused.count("state") == 3
    veh.latest_state = real_state
    run_for(rt, clock, 0.4)
    assert tr.plans[-1].status == PlanStatus.OK  # planning again with good readings


def test_a_position_outside_the_volume_brakes_and_a_raising_period_does_not_end_the_loop(
        caplog: pytest.LogCaptureFixture) -> None:
    rt, veh, tr, clock = make(goal=(1.5, 0.0, 1.0), wait=False)
    run_for(rt, clock, 0.4)
    far = np.array([40.0, 0.0, 1.0])  # 38 m outside the flight volume
    veh.latest_state = lambda: SimpleNamespace(position=far, velocity=np.zeros(3),
                                               stamp=clock())
    run_for(rt, clock, 0.4)
    assert tr.plans[-1].status == PlanStatus.BRAKE and rt.refused.count("state") == 2

    def broken():
        raise RuntimeError("telemetry parser bug")

    veh.latest_state = broken
    n = len(tr.plans)
    run_for(rt, clock, 0.6)
    assert rt.periods == 2 + 2 + 3 and rt.step_errors == 3
    assert [p.status for p in tr.plans[n:]] == [PlanStatus.BRAKE] * 3
    assert "period failed (1 so far), braking: RuntimeError: telemetry parser bug" in caplog.text


# --------------------------------------------------------------------------- sequence numbers


def test_sequence_numbers_start_at_the_process_epoch_and_forged_ones_are_implausible() -> None:
    now = time.time()
    first = seq_origin(now)
    assert abs(first - now * 1e6) <= 1.0 and seq_plausible(first + 10_000, now)
    assert not seq_plausible(2**63 - 1, now) and not seq_plausible(int((now + 6) * 1e6), now)
    # a process restarted 0.2 s later numbers above 1000 messages of the old one
    assert seq_origin(now + 0.2) > first + 1000
    assert new_epoch(first + 1000, seq_origin(now + 0.2))
    assert not new_epoch(first, first + EPOCH_JUMP)


def test_a_restarted_runtime_publishes_plans_its_neighbours_take_at_once() -> None:
    rt, _veh, tr, clock = make(goal=None)
    run_for(rt, clock, 1.0)
    table = NeighbourTable("b")
    for p in tr.plans:
        assert table.offer(NeighbourPlan("a0", p.seq, clock(), np.zeros((6, 3))))
    clock.t += 0.5  # killed, started again under the same id
    rt2, _veh2, tr2, clock2 = make(goal=None)
    clock2.t = clock.t
    rt2.plan_seq = seq_origin(clock2())  # as the process would at its start
    rt2.step(clock2())
    assert tr2.plans[0].seq > tr.plans[-1].seq
    assert table.offer(NeighbourPlan("a0", tr2.plans[0].seq, clock2(), np.ones((6, 3))))


# --------------------------------------------------------------------------- transport


def sample(key: str, payload: bytes) -> SimpleNamespace:
    return SimpleNamespace(key_expr=key, payload=payload)


def transport(now: float, me: str = "a0") -> tuple[ZenohTransport, NeighbourTable]:
    tr = ZenohTransport(None, SW, me, clock=lambda: now)  # type: ignore[arg-type]
    table = NeighbourTable(me)
    tr._sink = table
    return tr, table


def test_missions_and_controls_count_only_from_the_ground_services() -> None:
    now = time.time()
    tr, _table = transport(now)
    rogue = mission(sender="rogue", goal=(0.0, 0.0, 0.5))
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(rogue)))
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="a1", seq=1, stamp_ns=time.time_ns(), command=Command.LAND))))
    assert tr.latest_mission() is None and tr.latest_command() is None
    assert tr.drops.count("sender") == 2
    assert tr.last_heard() is None  # a refused mission is no sign of the swarm
    tr._on_mission(sample(keys.mission_key(SW, "a0"), b"junk"))
    assert tr.last_heard() is None and tr.drops.count("invalid") == 1
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(mission())))
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="coordinator", seq=1, stamp_ns=time.time_ns(),
                command=Command.START))))
    assert tr.latest_mission() is not None and tr.latest_command() == Command.START
    assert tr.last_heard() == now
    # the dashboard's goals and buttons count too (the other ground service)
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="dashboard", seq=2, stamp_ns=time.time_ns(), command=Command.HOLD))))
    assert tr.latest_command() == Command.HOLD
    steered = mission(sender="dashboard", goal=(0.5, 0.5, 1.0))
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(steered)))
    assert tr.latest_mission() == steered and tr.drops.count("sender") == 2


@pytest.mark.parametrize("skew_s", [-61.0, 61.0, -3600.0, -1.7e9])
def test_missions_and_controls_stamped_far_from_this_clock_are_refused(skew_s: float) -> None:
    """A ground service's mission or control stamped more than MAX_STAMP_SKEW_S (60 s) from
    the receiver's clock, either way (a replay, a host with a wrong clock) is refused and
    counted as ``implausible``; the current mission and command stay and nothing counts as
    hearing the swarm. 59 s off is still taken."""
    now = time.time()
    tr, _table = transport(now)
    good = mission(stamp_ns=int(now * 1e9))
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(good)))
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="coordinator", seq=1, stamp_ns=int(now * 1e9), command=Command.START))))
    tr.last_rx = None
    off = int((now + skew_s) * 1e9)
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(
        mission(goal=(0.5, 0.5, 1.0), stamp_ns=max(0, off)))))
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="coordinator", seq=2, stamp_ns=max(0, off), command=Command.LAND))))
    assert tr.latest_mission() == good and tr.latest_command() == Command.START
    assert tr.drops.count("implausible") == 2 and tr.last_heard() is None
    near = int((now + (59.0 if skew_s > 0 else -59.0)) * 1e9)
    tr._on_control(sample(keys.control_key(SW), encode(
        Control(sender="coordinator", seq=3, stamp_ns=near, command=Command.LAND))))
    assert tr.latest_command() == Command.LAND and tr.drops.count("implausible") == 2
    assert tr.last_heard() == now


def plan(sender: str, seq: int, t0: float, n_ctrl: int = 6, horizon: float = 3.0) -> Plan:
    return Plan(sender=sender, seq=seq, stamp_ns=int(t0 * 1e9),
                ctrl_pts_m=np.zeros((n_ctrl, 3)), t0_ns=int(t0 * 1e9), horizon_s=horizon,
                degree=3, r_safe_m=0.45, v_max_mps=1.7, status="ok")


def test_a_forged_huge_seq_is_refused_and_the_sender_keeps_being_heard() -> None:
    now = time.time()
    tr, table = transport(now)
    key = keys.plan_key(SW, "a1")
    tr._on_plan(sample(key, encode(plan("a1", seq_origin(now), now))))
    tr._on_plan(sample(key, encode(plan("a1", 2**63 - 1, now))))  # on main: a1 silenced
    assert tr.drops.count("seq") == 1
    tr._on_plan(sample(key, encode(plan("a1", seq_origin(now) + 1, now))))
    assert table.accepted == 2 and table.plan("a1").seq == seq_origin(now) + 1


def test_layouts_are_capped_and_freed_when_no_sender_uses_them() -> None:
    table = NeighbourTable("me")
    for k in range(500):  # one sender, 500 layouts: on main 500 blocks, walked every period
        table.offer(NeighbourPlan("a1", k, 0.0, np.zeros((6, 3)), 1.0 + k / 100))
    assert len(table._blocks) == 1 and table.accepted == 500
    for k in range(3 * MAX_LAYOUTS):  # many senders, a layout each: capped
        table.offer(NeighbourPlan(f"b{k}", 1, 0.0, np.zeros((6, 3)), 10.0 + k / 100))
    assert len(table._blocks) == MAX_LAYOUTS and table.dropped_layout == 2 * MAX_LAYOUTS + 1
    assert len(table.prediction_set(0.0, np.linspace(0, 3, 16)).ids) == MAX_LAYOUTS


def tiny_horizon_payload(now: float, horizon: float) -> bytes:
    """a1's plan near the origin with ``horizon`` [s] written into its wire map."""
    obj = msgpack.unpackb(encode(plan("a1", seq_origin(now), now)))
    return msgpack.packb({**obj, "horizon_s": horizon})


@pytest.mark.parametrize("horizon", [1e-300, 5e-324])
def test_a_plan_whose_spline_basis_cannot_be_built_is_refused_and_planning_goes_on(
        horizon: float) -> None:
    """On main such a plan passed the codec, and every later prediction_set and mark_lost
    raised (LinAlgError, ZeroDivisionError): the agent braked in every period, silent."""
    now = time.time()
    tr, table = transport(now)
    tr._on_plan(sample(keys.plan_key(SW, "a1"), tiny_horizon_payload(now, horizon)))
    assert tr.drops.count("invalid") == 1 and table.offered == 0  # the wire refuses it
    # the table refuses the layout itself, whatever path a plan took to it
    assert not table.offer(NeighbourPlan("a1", 1, now, np.ones((6, 3)), horizon))
    assert table.dropped_layout == 1 and table.accepted == 0 and not table._blocks
    assert table.offer(NeighbourPlan("a2", 1, now, np.ones((6, 3)), 3.0))
    got = table.prediction_set(now, np.linspace(0, 3, 16))
    assert got.ids == ["a2"] and got.positions.shape == (1, 16, 3)
    assert np.allclose(got.positions, 1.0)
    table.mark_lost("a1", now + 0.1)
    table.mark_lost("a2", now + 0.1)
    assert table.prediction_set(now + 0.2, np.linspace(0, 3, 16)).ids == ["a2"]


def test_an_agent_offered_a_plan_of_an_unbuildable_layout_keeps_planning() -> None:
    """The audit's input (a1 near the agent, horizon 1e-300) fed straight into the running
    agent's table: 5 s later every period still published an ok plan and telemetry."""
    rt, _veh, tr, clock = make(goal=(3.0, 0.0, 1.0), wait=False)
    run_for(rt, clock, 1.0)
    n_plans, n_telemetry = len(tr.plans), len(tr.telemetry)
    rt._sink.offer(NeighbourPlan("a1", 10**12, clock(), np.full((6, 3), [2.0, 2.0, 1.0]),
                                 horizon_s=1e-300))
    run_for(rt, clock, 2.0)
    rt._sink.mark_lost("a1", clock())  # on main this raised too
    run_for(rt, clock, 3.0)
    statuses = [str(p.status) for p in tr.plans[n_plans:]]
    assert statuses == ["ok"] * 25, statuses  # on main: 8 ok, then brake in every period
    assert len(tr.telemetry) - n_telemetry == 25 and rt.step_errors == 0
    assert rt.table.dropped_layout == 1


def test_far_plans_of_new_layouts_cost_no_basis_evaluation() -> None:
    """Made-up senders 5 km away with a new layout each: the reach leaves them out, their
    count is kept, and none of their splines' bases is ever built; a near one's is."""
    table = NeighbourTable("me")
    for k in range(8):
        table.offer(NeighbourPlan(f"ghost{k}", 1, 0.0, np.full((6, 3), 5000.0), 1.0 + k / 10))
    table.offer(NeighbourPlan("a1", 1, 0.0, np.ones((6, 3)), 3.0))
    reach = Reach(np.zeros(3), np.full(3, 2.0), np.ones(3), 1.0, 1.0)
    got = table.prediction_set(0.5, np.linspace(0, 3, 16), reach)
    assert got.ids == ["a1"] and got.known == 9
    built = {blk.senders[0]: "_poly_flat" in blk.basis.__dict__ for blk in table._blocks.values()}
    assert built == {**{f"ghost{k}": False for k in range(8)}, "a1": True}, built


# --------------------------------------------------------------------------- any input


finite = st.floats(-1e4, 1e4, allow_nan=False)
vec = st.tuples(finite, finite, finite)
reading = st.tuples(st.floats(allow_nan=True, allow_infinity=True, width=32),
                    st.floats(allow_nan=True, allow_infinity=True, width=32), finite)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(goal=vec, lo=vec, size=st.tuples(*[st.floats(1e-3, 2e4)] * 3), start=vec,
       r_min=st.floats(1e-3, 20.0), command=st.sampled_from(list(Command)),
       pos=reading, vel=reading, seq=st.integers(0, 2**63 - 1))
def test_any_valid_looking_input_leaves_the_agent_planning(goal, lo, size, start, r_min,
                                                           command, pos, vel, seq) -> None:
    rt, veh, tr, clock = make(goal=(1.0, 0.0, 1.0), wait=False, volume=VOLUME)
    hi = tuple(min(a + b, 1e4) for a, b in zip(lo, size, strict=True))
    if all(a < b for a, b in zip(lo, hi, strict=True)):
        tr.mission = mission(goal=goal, lo=lo, hi=hi, start=start, r_min=r_min)
    tr.command = command
    rt.step(clock())
    rt._sink.offer(NeighbourPlan("a1", seq, clock(), np.repeat([goal], 6, 0)))
    veh.latest_state = lambda: SimpleNamespace(position=np.array(pos, float),
                                               velocity=np.array(vel, float), stamp=clock())
    clock.t += 0.2
    n = len(tr.plans)
    rep = rt.step(clock())  # must not raise, and must publish a finite plan
    assert len(tr.plans) == n + 1 and np.isfinite(tr.plans[-1].ctrl_pts_m).all()
    if rep is None:  # only once landed (a land command) or with the vehicle lost
        assert rt.landed_at is not None or rt.vehicle_lost_at is not None
        assert tr.plans[-1].status in (PlanStatus.LANDED, PlanStatus.LOST)


# --------------------------------------------------------------------------- the rogue


def test_every_rogue_message_is_refused_by_the_agent_and_it_flies_on() -> None:
    """faults.rogue's catalogue, fed into an agent's transport handlers and its runtime:
    no mission, control or plan of it is taken, each is counted, and the agent plans on."""
    from faults.rogue import INPUT_KINDS, PLAN_KINDS, PlanRecorder, round_payloads

    now = time.time()
    tr, _ = transport(now)  # the victim a0: its missions and controls
    nb, table = transport(now, "b")  # a neighbour of it: the plans
    rt, _veh, _ftr, clock = make(goal=(1.0, 1.0, 1.0), wait=False, volume=VOLUME)
    clock.t = now
    good = mission(goal=(1.0, 1.0, 1.0))
    tr._on_mission(sample(keys.mission_key(SW, "a0"), encode(good)))
    rt.transport.mission = good
    rec = PlanRecorder(SW)
    real = [plan("a0", seq, now) for seq in (seq_origin(now), seq_origin(now) + 1)]
    for p in real:  # the victim's real plans, recorded by the rogue, taken by b
        rec.on_sample(sample(keys.plan_key(SW, "a0"), encode(p)))
        nb._on_plan(sample(keys.plan_key(SW, "a0"), encode(p)))
    kinds: set[str] = set()
    rng = np.random.default_rng(1)
    for k in range(3):
        for kind, key, payload in round_payloads(SW, ["a0", "a1"], 2 * k, rng, rec):
            kinds.add(kind)
            s = sample(key, payload)
            parsed = keys.parse_key(key)
            topic = parsed.topic if parsed.kind == "agent" else parsed.kind
            handler = {"plan": nb._on_plan, "mission": tr._on_mission,
                       "control": tr._on_control}.get(topic)
            if handler is not None:
                handler(s)
    assert set(PLAN_KINDS) | set(INPUT_KINDS) <= kinds
    assert tr.latest_command() is None  # no forged control taken
    rt.transport.mission = tr.latest_mission()  # whatever the rogue left there last
    rep = rt.step(clock())
    assert rep is not None and rep.plan.status == PlanStatus.OK
    assert np.allclose(rt.goal, [1.0, 1.0, 1.0])
    assert rt.planner.config.bounds_max == (1.8, 1.8, 2.0)
    assert rt.refused.count("mission") == 1  # out_of_volume: the last mission it saw
    assert tr.drops.count("sender") == 3 * 3  # forged mission and two controls a round
    assert nb.drops.count("seq") == 3 * 2  # the huge seqs
    held = table.plan("a0")
    assert held is not None and held.seq == real[-1].seq  # none of the rogue's plans taken
    nb._on_plan(sample(keys.plan_key(SW, "a0"), encode(plan("a0", real[-1].seq + 1001, now))))
    assert table.plan("a0").seq == real[-1].seq + 1001  # the victim is heard on at once
    assert len([i for i in table.ids() if i.startswith("ghost")]) == 3


# --------------------------------------------------------------------------- other receivers


def _telemetry(seq: int, missed: int) -> SimpleNamespace:
    return SimpleNamespace(seq=seq, missed_periods=missed, deadlocks=0, qp_ms=1.0,
                           slack_max=0.0, oldest_plan_age_s=0.1, invalid_dropped=0,
                           status="ok", blocked_by="", arrived=False, conflicts=0)


def test_the_coordinator_counts_periods_across_an_agent_restart() -> None:
    from coordinator.report import AgentStats

    st = AgentStats(id="a0")
    first = seq_origin(1000.0)
    for k in range(10):
        st.add(_telemetry(first + k, missed=1 if k >= 5 else 0))
    restarted = seq_origin(1005.0)  # killed at 1002 s, back at 1005 s: a new epoch
    for k in range(4):
        st.add(_telemetry(restarted + k, missed=0))
    assert (st.periods, st.missed_periods, st.telemetry_seen) == (14, 1, 14)
    st.add(_telemetry(first + 20, missed=0))  # a late one of the dead process: dropped
    assert st.telemetry_seen == 14


def test_the_mavsdk_adapter_passes_a_non_finite_reading_on_counted() -> None:
    import asyncio

    pytest.importorskip("mavsdk")
    from agent.vehicles.mavsdk_vehicle import MavsdkVehicle

    def pv(n: float, vn: float) -> SimpleNamespace:
        return SimpleNamespace(position=SimpleNamespace(north_m=n, east_m=0.0, down_m=-1.0),
                               velocity=SimpleNamespace(north_m_s=vn, east_m_s=0.0,
                                                        down_m_s=0.0))

    class Telemetry:
        async def subscribe_position_velocity_ned(self):
            for item in (pv(1.0, 0.5), pv(1.0, float("nan")), pv(float("inf"), 0.0)):
                yield item

    veh = MavsdkVehicle("udpin://0.0.0.0:14999", origin_enu=(0.0, 0.0, 0.0),  # set by hand
                        clock=lambda: 5.0)
    asyncio.run(veh._track_telemetry(Telemetry()))  # type: ignore[arg-type]
    assert veh.bad_readings == 2
    st = veh.latest_state()
    assert st is not None and not np.isfinite(st.position).all()  # the runtime judges it
    rt, _v, _tr, clock = make(goal=(1.0, 0.0, 1.0), wait=False)
    rt.step(clock())
    rt.vehicle.latest_state = lambda: st
    clock.t += 0.2
    assert rt.step(clock()).plan.status == PlanStatus.BRAKE and rt.refused.count("state") == 1


def test_the_sim_vehicle_drops_a_state_stamped_in_the_future() -> None:
    from agent.vehicles.zenoh_sim import ZenohSimVehicle
    from protocol.messages import State

    now = time.time()
    veh = object.__new__(ZenohSimVehicle)
    veh.swarm, veh.clock, veh._state = SW, (lambda: now), None
    from protocol.codec import DropCounter

    veh.drops = DropCounter("a0")

    def state(stamp: float, x: float) -> SimpleNamespace:
        return sample(keys.state_key(SW, "a0"), encode(State(
            sender="a0", seq=1, stamp_ns=int(stamp * 1e9), position_m=np.array([x, 0.0, 1.0]),
            velocity_m_s=np.zeros(3), failsafe=False)))

    assert not veh._on_state(state(now + 3600.0, 9.0))  # would hide every true state after
    assert veh._on_state(state(now, 1.0)) and veh._state.position[0] == 1.0
    assert veh.drops.count("future") == 1


ids = st.sampled_from(["a0", "a1", "b", "coordinator", "rogue", "ghost7"])


@st.composite
def any_message(draw: st.DrawFn) -> tuple[str, bytes]:
    """A valid message of a type an agent's transport takes, on a key it listens to."""
    now = time.time()
    sender = draw(ids)
    seq = draw(st.integers(0, 2**63 - 1))
    stamp = int(now * 1e9)
    kind = draw(st.sampled_from(["plan", "mission", "control"]))
    if kind == "control":
        return keys.control_key(SW), encode(Control(sender=sender, seq=seq, stamp_ns=stamp,
                                                    command=draw(st.sampled_from(Command))))
    if kind == "mission":
        lo = np.minimum(np.array(draw(vec)), 9e3)
        hi = np.minimum(lo + np.array(draw(st.tuples(*[st.floats(1e-3, 1e3)] * 3))), 1e4)
        return keys.mission_key(SW, draw(ids)), encode(Mission(
            sender=sender, seq=seq, stamp_ns=stamp, goal_m=draw(vec), start_m=draw(vec),
            r_min_m=draw(st.floats(1e-3, 20.0)), bounds_min_m=lo, bounds_max_m=hi))
    n = draw(st.integers(4, 12))
    degree = draw(st.integers(1, min(5, n - 1)))
    ctrl = np.array(draw(st.lists(vec, min_size=n, max_size=n)))
    t0 = max(0, stamp + int(draw(st.floats(-60.0, 5.0)) * 1e9))
    return keys.plan_key(SW, sender), encode(Plan(
        sender=sender, seq=seq, stamp_ns=stamp, ctrl_pts_m=ctrl, t0_ns=t0,
        horizon_s=draw(st.floats(MIN_HORIZON_S, 60.0)), degree=degree,
        r_safe_m=draw(st.floats(1e-3, 20.0)), v_max_mps=draw(st.floats(1e-3, 50.0)),
        status=draw(st.sampled_from(PlanStatus))))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(any_message(), min_size=1, max_size=8))
def test_any_valid_message_on_the_agents_keys_leaves_the_handlers_and_the_next_step_alive(
        messages) -> None:
    now = time.time()
    tr, _ = transport(now)
    rt, _veh, _ftr, clock = make(goal=(1.0, 0.0, 1.0), wait=False, volume=VOLUME)
    clock.t = now
    tr._sink = rt._sink
    rt.transport = tr  # the runtime reads this transport's missions and commands
    tr.poll = lambda: 0  # type: ignore[method-assign]
    sent: list[bytes] = []
    tr._plan_pub = tr._tel_pub = SimpleNamespace(put=sent.append)
    tr._plan_key, tr._tel_key = keys.plan_key(SW, "a0"), keys.telemetry_key(SW, "a0")
    for key, payload in messages:
        topic = keys.parse_key(key)
        name = topic.topic if topic.kind == "agent" else topic.kind
        {"plan": tr._on_plan, "mission": tr._on_mission, "control": tr._on_control}[name](
            sample(key, payload))
    rep = rt.step(clock())  # must not raise
    assert rep is not None and np.isfinite(rep.plan.ctrl_pts_m).all() and len(sent) == 2
    from protocol.codec import decode

    controls = [decode(p, Control) for k, p in messages if k.endswith("/control")]
    taken = [c.command for c in controls if c.sender == "coordinator"]
    assert tr.latest_command() == (taken[-1] if taken else None)  # the coordinator's only


def test_the_rogues_recorder_keeps_no_forged_seq_and_its_replays_stay_in_range() -> None:
    """The rogue's own huge_seq plans come back to its recorder: it keeps only plans with a
    seq a sender can have, so the replays it bumps by 1000 stay valid messages."""
    from faults.rogue import PlanRecorder, round_payloads

    now = time.time()
    rec = PlanRecorder(SW)
    first, real = plan("a0", seq_origin(now), now), plan("a0", seq_origin(now) + 1, now)
    for p in (first, real, plan("a0", 2**63 - 1, now)):
        rec.on_sample(sample(keys.plan_key(SW, "a0"), encode(p)))
    assert rec.get("a0") == (first, real)
    kinds = [k for k, _, _ in round_payloads(SW, ["a0", "a1"], 0, np.random.default_rng(1),
                                             rec)]
    assert kinds.count("replay_old") == 1 and kinds.count("future") == 1
