"""What an emulated PX4 does with MAVLink that makes no sense: real datagrams from a pymavlink
ground station on 127.0.0.1 to a running :class:`~sim.mavlink_emulator.EmulatedSwarm`.

Commands with non-finite parameters are answered MAV_RESULT_DENIED, a mission item whose
position is not finite ends its upload with MAV_MISSION_INVALID_PARAM5_X, a setpoint with a
non-finite value it uses is ignored, and a message whose handling fails is dropped: each is
counted in the emulator's drops, the loop keeps stepping the plant and answering, and the
plant stays finite.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from emulate_helpers import free_udp_ports
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from sim.mavlink_emulator import EmulatedSwarm, MavlinkEmulator, Px4Mode, run_emulated_swarm
from sim.plant import Plant

NAN, INF = float("nan"), float("inf")
OFFBOARD = 6  # PX4 custom main mode
Vehicle = tuple[EmulatedSwarm, MavlinkEmulator, Any]


@pytest.fixture
def vehicle() -> Iterator[Vehicle]:
    """One emulated PX4 on a landed drone, and a ground station on its onboard port that has
    heard its heartbeat (so it knows where to send)."""
    port = free_udp_ports(1)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                     source_component=190, dialect="common")
    swarm = run_emulated_swarm(Plant(np.array([[0.0, 0.0, 0.0]])), 1, base_port=port)
    try:
        assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0) is not None
        yield swarm, swarm.emulators[0], gcs
    finally:
        swarm.close()
        gcs.close()


def send(gcs: Any, msg: Any) -> None:
    gcs.write(msg.pack(gcs.mav))


def command(gcs: Any, cmd: int, *params: float) -> None:
    p = (list(params) + [0.0] * 7)[:7]
    send(gcs, gcs.mav.command_long_encode(1, 1, cmd, 0, *p))


def answer(gcs: Any, kind: str, match: Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
    """The first ``kind`` message that ``match`` takes within ``timeout_s``, or None."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = gcs.recv_match(type=kind, blocking=True, timeout=left)
        if msg is not None and match(msg):
            return msg
    return None


def ack(gcs: Any, cmd: int) -> int | None:
    msg = answer(gcs, "COMMAND_ACK", lambda m: m.command == cmd)
    return None if msg is None else int(msg.result)


def mission_ack(gcs: Any) -> int | None:
    msg = answer(gcs, "MISSION_ACK", lambda m: m.mission_type == mav.MAV_MISSION_TYPE_FENCE)
    return None if msg is None else int(msg.type)


def assert_serving(swarm: EmulatedSwarm, em: MavlinkEmulator, gcs: Any) -> None:
    """The loop still runs: a valid command is answered and acted on, the plant is finite."""
    assert swarm._thread.is_alive()
    command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    assert em.armed
    assert_finite(swarm)


def assert_finite(swarm: EmulatedSwarm) -> None:
    """The plant's state, and the setpoints it tracks, are numbers."""
    with swarm.lock:
        assert np.isfinite(swarm.plant.positions).all(), swarm.plant.positions
        assert np.isfinite(swarm.plant.velocities).all(), swarm.plant.velocities


# --------------------------------------------------------------------------- commands

def test_set_mode_with_nan_mode_is_denied_and_the_vehicle_keeps_answering(
        vehicle: Vehicle) -> None:
    swarm, em, gcs = vehicle
    mode = em.mode
    command(gcs, mav.MAV_CMD_DO_SET_MODE, 1.0, NAN)
    assert ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_DENIED
    assert em.mode is mode
    assert em.drops.count("invalid") == 1 and em.drops.count("error") == 0
    assert_serving(swarm, em, gcs)


@pytest.mark.parametrize(("cmd", "params"), [
    (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (INF, 1e5)),
    (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (NAN, 1e5)),
    (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (float(mav.MAVLINK_MSG_ID_ATTITUDE), NAN)),
    (mav.MAV_CMD_REQUEST_MESSAGE, (INF,)),
    (mav.MAV_CMD_REQUEST_MESSAGE, (NAN,)),
], ids=["interval-id-inf", "interval-id-nan", "interval-us-nan", "request-inf",
        "request-nan"])
def test_message_commands_with_non_finite_parameters_are_denied(
        vehicle: Vehicle, cmd: int, params: tuple[float, ...]) -> None:
    swarm, em, gcs = vehicle
    command(gcs, cmd, *params)
    assert ack(gcs, cmd) == mav.MAV_RESULT_DENIED
    assert em.drops.count("invalid") == 1
    command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert ack(gcs, mav.MAV_CMD_REQUEST_MESSAGE) == mav.MAV_RESULT_ACCEPTED
    assert answer(gcs, "AUTOPILOT_VERSION", lambda m: True) is not None
    assert_serving(swarm, em, gcs)


# --------------------------------------------------------------------------- missions

def fence_item(seq: int, lat: float, lon: float, cmd: int = mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
               param1: float = 50.0) -> Any:
    return mav.MAVLink_mission_item_message(
        1, 1, seq, mav.MAV_FRAME_GLOBAL, cmd, 0, 1, param1, 0, 0, 0, lat, lon, 0.0,
        mav.MAV_MISSION_TYPE_FENCE)


def start_fence_upload(gcs: Any, count: int) -> None:
    send(gcs, gcs.mav.mission_count_encode(1, 1, count, mav.MAV_MISSION_TYPE_FENCE))
    assert answer(gcs, "MISSION_REQUEST_INT", lambda m: m.seq == 0) is not None


def test_mission_item_with_nan_position_ends_its_upload_and_is_ignored_outside_one(
        vehicle: Vehicle) -> None:
    swarm, em, gcs = vehicle
    send(gcs, fence_item(0, NAN, 8.5))  # no upload in progress: ignored
    start_fence_upload(gcs, 1)
    send(gcs, fence_item(0, NAN, 8.5))
    assert mission_ack(gcs) == mav.MAV_MISSION_INVALID_PARAM5_X
    start_fence_upload(gcs, 1)
    send(gcs, fence_item(0, 47.4, INF))
    assert mission_ack(gcs) == mav.MAV_MISSION_INVALID_PARAM6_Y
    assert em.drops.count("invalid") == 3 and not em.vehicle.fence.present
    lat, lon = 47.397742, 8.545594  # a valid upload still goes through
    start_fence_upload(gcs, 1)
    send(gcs, fence_item(0, lat, lon))
    assert mission_ack(gcs) == mav.MAV_MISSION_ACCEPTED
    assert len(em.vehicle.fence.areas) == 1
    assert_serving(swarm, em, gcs)


def test_fence_polygon_with_nan_vertex_count_is_refused(vehicle: Vehicle) -> None:
    swarm, em, gcs = vehicle
    start_fence_upload(gcs, 1)
    send(gcs, fence_item(0, 47.4, 8.5, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAN))
    assert mission_ack(gcs) == mav.MAV_MISSION_INVALID
    assert not em.vehicle.fence.present and em.drops.count("error") == 0
    assert_serving(swarm, em, gcs)


def test_a_message_whose_handling_fails_is_dropped_and_counted(vehicle: Vehicle) -> None:
    swarm, em, gcs = vehicle

    def broken_loader(_items: list[Any]) -> str | None:
        raise RuntimeError("fence store broken")

    em.missions.on_fence = broken_loader
    start_fence_upload(gcs, 1)
    send(gcs, fence_item(0, 47.4, 8.5))
    deadline = time.monotonic() + 5.0
    while em.drops.count("error") == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert em.drops.count("error") == 1
    assert_serving(swarm, em, gcs)


# --------------------------------------------------------------------------- setpoints

def setpoint(gcs: Any, x: float, vx: float = 0.0, mask: int = 0) -> None:
    send(gcs, gcs.mav.set_position_target_local_ned_encode(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, x, 0.0, -1.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0,
        0.0, 0.0))


def test_offboard_setpoint_with_nan_position_is_ignored_and_the_plant_stays_finite(
        vehicle: Vehicle) -> None:
    swarm, em, gcs = vehicle
    for _ in range(5):
        setpoint(gcs, 0.0)
        time.sleep(0.02)
    command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    setpoint(gcs, 0.0)
    command(gcs, mav.MAV_CMD_DO_SET_MODE, 1.0, OFFBOARD)
    assert ack(gcs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    assert em.mode is Px4Mode.OFFBOARD
    received = em.setpoints_received
    for _ in range(20):  # NaN where it is used, and where the type_mask says it is not
        setpoint(gcs, 0.0, vx=NAN, mask=0b111 << 3)
        setpoint(gcs, NAN)
        time.sleep(0.02)
    deadline = time.monotonic() + 5.0
    while em.drops.total + em.setpoints_received - received < 40 \
            and time.monotonic() < deadline:
        time.sleep(0.01)
    assert_finite(swarm)
    assert em.drops.count("invalid") == 20
    assert em.setpoints_received - received == 20  # only those with the NaN unused
    assert em.mode is Px4Mode.OFFBOARD
    end = time.monotonic() + 1.5  # NaN setpoints alone do not keep OFFBOARD alive
    while time.monotonic() < end:
        setpoint(gcs, NAN)
        time.sleep(0.02)
    assert em.mode is Px4Mode.LOITER  # offboard lost after COM_OF_LOSS_T (0.5 s)
    assert em.setpoints_received - received == 20 and em.drops.count("invalid") > 40
    assert_finite(swarm)
    assert swarm._thread.is_alive()
    command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    assert ack(gcs, mav.MAV_CMD_REQUEST_MESSAGE) == mav.MAV_RESULT_ACCEPTED


# --------------------------------------------------------------------------- the log

def test_a_flood_of_refused_messages_writes_a_log_line_per_reason_and_interval(
        vehicle: Vehicle, caplog: pytest.LogCaptureFixture) -> None:
    """2,000 PARAM_SETs of a read-only parameter and 2,000 setpoints in a frame it does not
    fly, as fast as loopback takes them: each is answered or ignored as PX4 does and
    counted (reason ``refused``), and the emulator writes one log line for them all (the
    counter's 5 s interval; one line per message would be 4,000)."""
    swarm, em, gcs = vehicle
    caplog.set_level(logging.INFO)
    n = 2000
    for k in range(n):
        send(gcs, gcs.mav.param_set_encode(1, 1, b"MPC_XY_P", 3.0 + k,
                                           mav.MAV_PARAM_TYPE_REAL32))
        send(gcs, gcs.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_BODY_NED, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0))
        if k % 100 == 99:
            time.sleep(0.02)  # what one socket buffer holds between two loop passes
    deadline = time.monotonic() + 5.0
    while em.drops.count("refused") < n and time.monotonic() < deadline:
        time.sleep(0.02)
    value = answer(gcs, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_P")
    assert value is not None and value.param_value < 3.0  # refused: the plant's gain stays
    lines = [r for r in caplog.records
             if r.name.startswith("sim.") and r.levelno >= logging.WARNING]
    print(f"{em.drops.count('refused')} refused messages, {len(lines)} log lines")
    assert em.drops.count("refused") >= n  # most of the 4,000 (loopback UDP may drop some)
    assert len(lines) == 1, [r.getMessage() for r in lines[:3]]
    assert "refused" in lines[0].getMessage()
    assert em.drops.count("invalid") == 0 and em.drops.count("error") == 0
    assert_serving(swarm, em, gcs)


def test_a_ground_station_toggling_the_mode_writes_a_bounded_log(
        vehicle: Vehicle, caplog: pytest.LogCaptureFixture) -> None:
    """1,000 DO_SET_MODEs alternating POSCTL and AUTO.LOITER, as fast as loopback takes
    them: each is accepted and switches the mode (as PX4 does), and the emulator writes at
    most 10 mode lines in any 5 s, the next one saying how many it left out (a line each
    would be 1,000)."""
    swarm, em, gcs = vehicle
    caplog.set_level(logging.INFO)
    n = 1000
    t0 = time.monotonic()
    for k in range(n):
        main, sub = (3.0, 0.0) if k % 2 else (4.0, 3.0)  # POSCTL, AUTO.LOITER
        command(gcs, mav.MAV_CMD_DO_SET_MODE, 1.0, main, sub)
        if k % 100 == 99:
            time.sleep(0.02)
    time.sleep(0.5)
    windows = 1 + int((time.monotonic() - t0) // 5.0)  # a loaded machine: more than one
    mode_lines = [r.getMessage() for r in caplog.records
                  if r.name.startswith("sim.") and ": mode " in r.getMessage()]
    print(f"{n} mode commands, {len(mode_lines)} mode log lines")
    assert 2 <= len(mode_lines) <= 10 * windows, mode_lines[:12]
    assert em.mode in (Px4Mode.POSCTL, Px4Mode.LOITER)
    time.sleep(5.0)  # the window passes: the next line counts what it left out
    was = em.mode
    command(gcs, mav.MAV_CMD_DO_SET_MODE, 1.0, *((4.0, 3.0) if was is Px4Mode.POSCTL
                                                 else (3.0, 0.0)))
    deadline = time.monotonic() + 5.0
    while em.mode is was and time.monotonic() < deadline:
        time.sleep(0.02)
    every = [r.getMessage() for r in caplog.records if ": mode " in r.getMessage()]
    assert len(every) == len(mode_lines) + 1, every[-3:]
    # each mode change has its line or is counted in a later one: the flood's (the first
    # one may have been the mode it was in already), and the last
    accounted = sum(1 + (int(m.split("(")[1].split()[0]) if "left out" in m else 0)
                    for m in every)
    assert n <= accounted <= n + 1, (accounted, every[-3:])
    assert_serving(swarm, em, gcs)
