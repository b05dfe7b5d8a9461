"""The sim's input handlers take anything a client may publish and the plant steps on: no
message moves a drone, commands are checked by meaning (volume, seq, start time, layouts)
and refused with a counted reason. A fake zenoh session (no network)."""

from __future__ import annotations

import threading
import time
from collections import deque
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.codec import encode
from protocol.messages import MIN_HORIZON_S, Mission, Plan, Setpoint
from protocol.scenario import resolve_scenario
from protocol.sequence import seq_origin
from sim.process import MAX_LAYOUTS, SimConfig, SimProcess

SW = "s1"


class _Decl:
    def __init__(self) -> None:
        self.queue: deque[Any] = deque()
        self.sent: list[bytes] = []

    def try_recv(self) -> Any:
        return self.queue.popleft() if self.queue else None

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)

    def undeclare(self) -> None:
        pass


class FakeSession:
    def __init__(self) -> None:
        self.subs: dict[str, _Decl] = {}

    def declare_subscriber(self, key: str, handler: Any = None, **_: Any) -> _Decl:
        self.subs[key] = d = _Decl()
        return d

    def declare_publisher(self, key: str, **_: Any) -> _Decl:
        return _Decl()


def make_sim() -> tuple[SimProcess, FakeSession]:
    session = FakeSession()
    sim = SimProcess(SimConfig(scenario="paper-4", swarm=SW), resolve_scenario("paper-4"),
                     session)  # type: ignore[arg-type]
    return sim, session


def trajectory(sim: SimProcess, session: FakeSession, msg: Plan) -> None:
    session.subs[keys.all_trajectories_key(SW)].queue.append(
        SimpleNamespace(key_expr=keys.trajectory_key(SW, msg.sender), payload=encode(msg)))
    sim._drain_trajectories()


def traj(sender: str = "a0", seq: int | None = None, ctrl: Any = None, t0: float | None = None,
         horizon: float = 3.0) -> Plan:
    now = time.time()
    return Plan(sender=sender, seq=seq_origin(now) if seq is None else seq,
                stamp_ns=int(now * 1e9),
                ctrl_pts_m=np.repeat([[0.0, 0.0, 1.0]], 6, 0) if ctrl is None else ctrl,
                t0_ns=int((now if t0 is None else t0) * 1e9), horizon_s=horizon, degree=3,
                r_safe_m=0.45, v_max_mps=1.7, status="ok")


def test_a_mission_moves_no_drone() -> None:
    sim, session = make_sim()
    before = sim.plant.positions.copy()
    assert keys.all_missions_key(SW) not in session.subs  # the sim does not listen
    assert np.allclose(before, resolve_scenario("paper-4").starts())
    _ = Mission  # on main a mission placed every drone that had not flown at its start


def test_commands_outside_the_volume_or_with_implausible_seqs_or_starts_are_refused() -> None:
    sim, session = make_sim()
    trajectory(sim, session, traj(ctrl=np.repeat([[50.0, 0.0, 1.0]], 6, 0)))
    trajectory(sim, session, traj(seq=2**63 - 1))
    trajectory(sim, session, traj(t0=time.time() + 30.0))
    assert sim.drops.as_dict() == {"volume": 1, "seq": 1, "future": 1}
    assert sim.trajectories == 0 and not sim.flown.any()
    sim._on_setpoint(SimpleNamespace(key_expr=keys.setpoint_key(SW, "a1"), payload=encode(
        Setpoint(sender="a1", seq=1, stamp_ns=1, position_m=np.array([0.0, 9.0, 1.0]),
                 velocity_m_s=np.zeros(3), accel_m_s2=np.zeros(3)))))
    assert sim.drops.count("volume") == 2 and not sim.flown.any()
    for k in range(MAX_LAYOUTS + 4):  # a layout flood: capped
        trajectory(sim, session, traj(seq=seq_origin(time.time()) + k, horizon=1.0 + k / 10))
    assert len(sim._layouts) == MAX_LAYOUTS and sim.drops.count("layout") == 4
    trajectory(sim, session, traj(sender="a0", seq=seq_origin(time.time()) + 100, horizon=1.0))
    assert sim.trajectories == MAX_LAYOUTS + 1  # a restarted agent's (higher) seq is taken


def _local_session() -> zenoh.Session:
    """A zenoh peer with no endpoints and no scouting: only this process hears it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _until(cond: Any, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return bool(cond())


def test_no_trajectory_ends_the_plant_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """SimProcess.run (the loop of `swarm sim`) keeps stepping whatever trajectory a0 may
    publish: a horizon of 1e-300 s is refused by the wire; with the wire's minimum lifted,
    by the layout check; with that lifted too, its basis raises in the drain, which drops
    it. Each is counted ``invalid``, and a good trajectory is taken afterwards. On main the
    first of them ended the loop (LinAlgError), and every drone lost its plant."""
    import protocol.codec
    import protocol.messages
    from agent.bspline import SplineBasis

    def tiny(seq: int) -> bytes:
        obj = msgpack.unpackb(encode(traj(seq=seq)))
        return msgpack.packb({**obj, "horizon_s": 1e-300})

    seq, stop, errors = seq_origin(time.time()), threading.Event(), []
    with _local_session() as session:
        sim = SimProcess(SimConfig(scenario="paper-4", swarm=SW), resolve_scenario("paper-4"),
                         session)
        ready = threading.Event()

        def run() -> None:
            try:
                sim.run(stop, ready.set)
            except BaseException as exc:  # what the test reports
                errors.append(exc)

        loop = threading.Thread(target=run, daemon=True)
        loop.start()
        try:
            assert ready.wait(10.0)
            key = keys.trajectory_key(SW, "a0")
            for k, lift in enumerate(["nothing", "wire", "layout check"]):
                if lift == "wire":
                    monkeypatch.setattr(protocol.messages, "MIN_HORIZON_S", 0.0)
                    monkeypatch.setattr(protocol.codec, "MIN_HORIZON_S", 0.0)
                if lift == "layout check":
                    monkeypatch.setattr(SplineBasis, "check", lambda self: None)
                steps = sim.steps
                session.put(key, tiny(seq + k))
                assert _until(lambda k=k: sim.drops.count("invalid") == k + 1), lift
                assert _until(lambda s=steps: sim.steps >= s + 20), lift  # 0.2 s at 100 Hz
                assert loop.is_alive() and not errors, errors
                # refused by the codec, then by the layout check, then (a layout taken)
                # by the drain when its basis raised
                assert (len(sim._layouts), sim.trajectories) == ([0, 0, 1][k], 0), lift
            session.put(key, encode(traj(seq=seq + 3)))
            assert _until(lambda: sim.trajectories == 1)
            assert sim.drops.as_dict() == {"invalid": 3} and sim.flown[0]
        finally:
            stop.set()
            loop.join(10.0)
            sim.close()
    assert not loop.is_alive() and not errors


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ctrl=st.lists(st.tuples(finite, finite, finite), min_size=4, max_size=12),
       degree=st.integers(1, 5), horizon=st.floats(MIN_HORIZON_S, 60.0),
       seq=st.integers(0, 2**63 - 1), lead=st.floats(-100.0, 5.0),
       sp=st.tuples(finite, finite, finite), vel=st.tuples(*[st.floats(-50, 50)] * 3))
def test_any_valid_looking_command_leaves_the_sim_stepping(ctrl, degree, horizon, seq, lead,
                                                           sp, vel) -> None:
    sim, session = make_sim()
    now = time.time()
    if len(ctrl) > degree:
        msg = Plan(sender="a0", seq=seq, stamp_ns=int(now * 1e9), ctrl_pts_m=ctrl,
                   t0_ns=max(0, int((now + lead) * 1e9)), horizon_s=horizon, degree=degree,
                   r_safe_m=0.45, v_max_mps=1.7, status="ok")
        trajectory(sim, session, msg)
    sim._on_setpoint(SimpleNamespace(key_expr=keys.setpoint_key(SW, "a1"), payload=encode(
        Setpoint(sender="a1", seq=seq, stamp_ns=1, position_m=np.array(sp),
                 velocity_m_s=np.array(vel), accel_m_s2=np.zeros(3)))))
    for _ in range(3):  # the next plant steps, as the loop runs them
        with sim.lock:
            sim._sample_trajectories(now)
            sim.plant.step(0.01, now)
        now += 0.01
    sim._publish_states(now)
    assert np.isfinite(sim.plant.positions).all()
