"""The PX4-like autopilots as a ground station and a companion computer see them.

``swarm emulate paper-4`` runs as a real process; a pymavlink ground station listens on its
ground station port (loopback, free ports per test) and checks what four PX4s would send:
GPS in the swarm frame, local positions relative to EKF origins 30 m apart, battery, honest
health bits and PX4's parameters, with nothing on Zenoh and a truth log of its own. In
process, a MAVSDK ground station uploads a geofence with MAVSDK's geofence plugin and reads
PX4 parameters with its param plugin, while a :class:`MavsdkVehicle` flies the drone out of
the fence: the emulator holds it there (GF_ACTION). Pure parts (fence geometry, the
parameter table, the battery, the geodetic frame) have unit tests.
"""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from emulate_helpers import free_udp_ports, ground, start_emulate, stop
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from protocol.geodetic import DEFAULT_SWARM_ORIGIN, enu_to_geodetic, geodetic_to_enu
from sim.mavlink_emulator import ekf_origins
from sim.plant import PlantConfig
from sim.px4_battery import Battery, BatteryConfig
from sim.px4_fence import Fence
from sim.px4_params import ParamTable, px4_params

OFFSET_M = 30.0


@pytest.fixture
def emulate(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], Any, Path]]:
    """``swarm emulate paper-4`` with a truth log, and a pymavlink GCS on its GCS port."""
    base, gcs_port = free_udp_ports(4), free_udp_ports(1)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255,
                                     dialect="common")
    truth = tmp_path / "truth.jsonl"
    proc = start_emulate(tmp_path, base, gcs_port, "--truth-log", str(truth))
    try:
        yield proc, gcs, truth
    finally:
        stop(proc)
        gcs.close()


def collect(gcs: Any, seconds: float) -> dict[tuple[int, str], Any]:
    """The latest message of each (system id, type) heard within ``seconds``."""
    seen: dict[tuple[int, str], Any] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = gcs.recv_match(blocking=True, timeout=0.2)
        if msg is not None and msg.get_type() != "BAD_DATA":
            seen[(msg.get_srcSystem(), msg.get_type())] = msg
    return seen


def int_param(value: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


def test_emulate_streams_gps_battery_health_to_the_ground_station(emulate: Any) -> None:
    proc, gcs, truth_path = emulate
    seen = collect(gcs, 3.0)
    for i, (x, y, z) in enumerate(ground()):
        sysid = 1 + i
        hb = seen[(sysid, "HEARTBEAT")]
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        # GPS: where the drone sits, in the swarm frame (1e-7 deg is 1.1 cm)
        lat, lon, alt = enu_to_geodetic((x, y, z), DEFAULT_SWARM_ORIGIN)
        gp = seen[(sysid, "GLOBAL_POSITION_INT")]
        assert gp.lat * 1e-7 == pytest.approx(lat, abs=2e-7)
        assert gp.lon * 1e-7 == pytest.approx(lon, abs=3e-7)
        assert gp.alt * 1e-3 == pytest.approx(alt, abs=0.05) and abs(gp.relative_alt) < 50
        raw = seen[(sysid, "GPS_RAW_INT")]
        assert raw.fix_type == mav.GPS_FIX_TYPE_3D_FIX and raw.satellites_visible >= 6
        # the local frame starts at the vehicle's own EKF origin, 30 m away
        origin = ekf_origins(ground(), OFFSET_M)[i]
        lp = seen[(sysid, "LOCAL_POSITION_NED")]
        ned = np.array([y - origin[1], x - origin[0], -(z - origin[2])])
        assert np.linalg.norm([lp.x, lp.y, lp.z] - ned) < 0.05, (sysid, lp, ned)
        assert np.hypot(lp.x, lp.y) == pytest.approx(OFFSET_M, abs=0.05)
        home = seen[(sysid, "HOME_POSITION")]
        assert home.latitude == gp.lat and home.longitude == gp.lon
        assert np.linalg.norm([home.x, home.y, home.z] - ned) < 0.05
        # battery: a full 4S pack
        bat = seen[(sysid, "BATTERY_STATUS")]
        assert bat.battery_remaining == 100 and bat.voltages[4] == 65535
        assert [v * 1e-3 for v in bat.voltages[:4]] == pytest.approx([4.2] * 4, abs=0.01)
        # honest health: what it models is present, enabled, healthy; no fence, no breach
        st = seen[(sysid, "SYS_STATUS")]
        modelled = (mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | mav.MAV_SYS_STATUS_PREARM_CHECK | mav.MAV_SYS_STATUS_SENSOR_BATTERY)
        assert st.onboard_control_sensors_present & modelled == modelled
        assert st.onboard_control_sensors_health & modelled == modelled
        assert not st.onboard_control_sensors_present & mav.MAV_SYS_STATUS_GEOFENCE
        assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_GEOFENCE
        assert not st.onboard_control_sensors_present & mav.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        assert st.battery_remaining == 100 and st.voltage_battery > 16000
    # nothing on Zenoh: the process has not even loaded it
    maps = Path(f"/proc/{proc.pid}/maps").read_text()
    assert "zenoh" not in maps
    out = stop(proc)
    assert "emulate stopped: min distance 2.4" in out and "0 violations" in out, out
    records = [json.loads(line) for line in truth_path.read_text().splitlines()]
    header, ticks, summary = records[0], records[1:-1], records[-1]
    assert header["ids"] == ["a0", "a1", "a2", "a3"] and header["r_min_m"] == 0.3
    assert np.allclose(header["ekf_origins_m"], ekf_origins(ground(), OFFSET_M), atol=1e-3)
    assert len(ticks) >= 40  # 20 Hz for > 3 s
    assert np.allclose(ticks[-1]["positions_m"], ground(), atol=0.05)
    assert summary == {"summary": True, "min_distance_m": pytest.approx(2.4, abs=0.05),
                       "violations": 0}


def test_emulate_parameters_list_and_set_as_px4(emulate: Any) -> None:
    _, gcs, _ = emulate
    collect(gcs, 1.0)  # the vehicles have been heard: gcs answers to them
    gcs.mav.param_request_list_send(2, 1)
    values: dict[str, Any] = {}
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == 2:
            values[msg.param_id] = msg
            if len(values) == msg.param_count:
                break
    assert len(values) == next(iter(values.values())).param_count == 22
    plant = PlantConfig()
    assert values["MPC_XY_P"].param_value == pytest.approx(plant.kp / plant.kd, rel=1e-6)
    assert values["MPC_XY_VEL_P_ACC"].param_value == pytest.approx(plant.kd)
    assert values["MPC_ACC_HOR_MAX"].param_value == pytest.approx(plant.accel_max_mps2)
    for name, default in (("GF_ACTION", 2), ("NAV_DLL_ACT", 0), ("COM_OBL_RC_ACT", 0),
                          ("MAV_SYS_ID", 2)):
        assert values[name].param_type == mav.MAV_PARAM_TYPE_INT32
        assert int_param(values[name].param_value) == default, name
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)

    def set_and_read(name: str, wire: float, kind: int) -> float:
        gcs.mav.param_set_send(2, 1, name.encode(), wire, kind)
        msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=3.0)
        while msg is not None and (msg.get_srcSystem() != 2 or msg.param_id != name):
            msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=3.0)
        assert msg is not None, name
        return float(msg.param_value)

    as_float = struct.unpack("<f", struct.pack("<i", 5))[0]
    assert int_param(set_and_read("GF_ACTION", as_float, mav.MAV_PARAM_TYPE_INT32)) == 5
    rtl = struct.unpack("<f", struct.pack("<i", 3))[0]  # Return: not flown, refused
    assert int_param(set_and_read("GF_ACTION", rtl, mav.MAV_PARAM_TYPE_INT32)) == 5
    assert set_and_read("MPC_XY_P", 3.0, mav.MAV_PARAM_TYPE_REAL32) == pytest.approx(
        plant.kp / plant.kd, rel=1e-6)  # the plant's gain: read-only
    assert set_and_read("COM_OF_LOSS_T", 1.5, mav.MAV_PARAM_TYPE_REAL32) == 1.5


# --------------------------------------------------------------------------- pure parts


def _item(seq: int, cmd: int, p1: float, lat: float, lon: float) -> Any:
    return mav.MAVLink_mission_item_int_message(
        1, 1, seq, mav.MAV_FRAME_GLOBAL, cmd, 0, 1, p1, 0, 0, 0, round(lat * 1e7),
        round(lon * 1e7), 0.0, mav.MAV_MISSION_TYPE_FENCE)


def test_fence_polygon_circle_and_limits() -> None:
    o = DEFAULT_SWARM_ORIGIN
    corners = [(-5, -5), (5, -5), (5, 5), (-5, 5)]
    poly = [_item(k, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 4,
                  *enu_to_geodetic((x, y, 0), o)[:2]) for k, (x, y) in enumerate(corners)]
    hole = _item(4, mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 1.0, *enu_to_geodetic((2, 2, 0), o)[:2])
    fence = Fence()
    fence.load([*poly, hole], o)
    home = np.zeros(3)
    assert fence.breach(np.array([0.0, 0.0, 3.0]), home, 0, 0) is None
    assert fence.breach(np.array([4.9, -4.9, 3.0]), home, 0, 0) is None
    assert fence.breach(np.array([5.2, 0.0, 3.0]), home, 0, 0) == "outside the fence"
    assert fence.breach(np.array([2.5, 2.0, 3.0]), home, 0, 0) == "inside an exclusion area"
    assert fence.breach(np.array([0.0, 4.0, 3.0]), home, 3.0, 0) == "more than 3 m from home"
    assert fence.breach(np.array([0.0, 0.0, 3.0]), home, 0, 2.5) == "more than 2.5 m above home"
    with pytest.raises(ValueError, match="incomplete"):
        fence.load(poly[:3], o)
    assert len(fence.areas) == 2  # the old fence stays


def test_param_table_refuses_read_only_and_unflown_actions() -> None:
    t = ParamTable(px4_params(PlantConfig(), 2.5, 1.0, 0.7, 0.5, 5000, 4, 3))
    assert t["MPC_XY_P"] == pytest.approx(12 / 7) and t["MAV_SYS_ID"] == 3
    assert not t.set("MPC_XY_P", 1.0) and t["MPC_XY_P"] == pytest.approx(12 / 7)
    assert t.set("GF_ACTION", 5) and t["GF_ACTION"] == 5
    assert not t.set("GF_ACTION", 3) and not t.set("GF_ACTION", 2.5)
    assert not t.set("NO_SUCH", 1.0) and not t.set("COM_OF_LOSS_T", float("nan"))


def test_battery_drains_with_thrust() -> None:
    b = Battery(BatteryConfig(capacity_mah=1000.0, hover_a=10.0, idle_a=0.5, spin_a=1.0))
    v = np.zeros(3)
    b.update(0.0, False, False, v)
    b.update(36.0, False, False, v)  # 36 s idle at 0.5 A: 5 mAh
    assert b.consumed_mah == pytest.approx(5.0)
    b.update(72.0, True, True, v)  # 36 s hovering at 10 A: 100 mAh more
    assert b.consumed_mah == pytest.approx(105.0) and b.remaining == pytest.approx(0.895)
    full = b.voltage_v
    b.update(72.1, True, True, np.array([0.0, 0.0, 0.0980665]))  # speeding up at 0.1 g
    assert b.current_a == pytest.approx(11.0, rel=1e-6) and b.voltage_v < full


def test_geodetic_round_trip_and_scale() -> None:
    o = (47.397742, 8.545594, 488.0)
    for enu in ((30.0, -40.0, 5.0), (-1000.0, 2000.0, -3.0)):
        assert geodetic_to_enu(enu_to_geodetic(enu, o), o) == pytest.approx(enu, abs=1e-6)
    lat, lon, _ = enu_to_geodetic((0.0, 111.2, 0.0), o)  # 1e-3 deg of latitude ~ 111.2 m
    assert lat - o[0] == pytest.approx(1e-3, rel=2e-3) and lon == pytest.approx(o[1])


# --------------------------------------------------------------------------- fence in flight


async def wait_until(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(0.05)
    return cond()


def test_geofence_uploaded_by_mavsdk_holds_the_drone_at_its_edge() -> None:
    asyncio.run(asyncio.wait_for(_fence_flight(), 90.0))


async def _fence_flight() -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.geofence import (
        FenceType,
        GeofenceAsync,
        GeofenceData,
        Point,
        Polygon,
    )
    from mavsdk.asyncio.plugins.param import ParamAsync

    from agent.vehicles.mavsdk_vehicle import MavsdkVehicle
    from sim.mavlink_emulator import Px4Mode, run_emulated_swarm
    from sim.plant import Plant

    start = np.array([4.0, -2.0, 0.0])
    onboard, gcs_port = free_udp_ports(1), free_udp_ports(1)
    plant = Plant(np.array([start]))
    swarm = run_emulated_swarm(plant, 1, base_port=onboard, origins_enu=[start + [20, 0, 0]],
                               gcs_port=gcs_port)
    ground_station = Mavsdk(Configuration.create_with_component_type(
        ComponentType.GROUND_STATION))
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{onboard}", takeoff_alt_m=1.5,
                            end_action="land", connect_timeout_s=10.0, health_timeout_s=10.0)
    em = swarm.emulators[0]
    try:
        await ground_station.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        system = await ground_station.first_autopilot(timeout_s=10.0)
        assert system is not None
        params = ParamAsync(system)
        assert await params.get_param_int("GF_ACTION") == 2  # hold, PX4's default
        # a 6 m square around the start, as a ground station uploads it
        corners = [start[:2] + d for d in ((-3, -3), (3, -3), (3, 3), (-3, 3))]
        points = [Point(*enu_to_geodetic((x, y, 0.0), DEFAULT_SWARM_ORIGIN)[:2])
                  for x, y in corners]
        fence = GeofenceData(polygons=[Polygon(points, FenceType.INCLUSION)], circles=[])
        await asyncio.wait_for(GeofenceAsync(system).upload_geofence(fence), 10.0)
        assert len(em.vehicle.fence.areas) == 1 and em.vehicle.fence_enabled()
        back = await asyncio.wait_for(GeofenceAsync(system).download_geofence(), 10.0)
        assert len(back.polygons) == 1 and len(back.polygons[0].points) == 4

        await vehicle.start()  # origin from GPS: 20 m east of the start
        assert vehicle.origin_enu == pytest.approx(start + [20, 0, 0], abs=0.05)
        p0 = vehicle.latest_state().position  # type: ignore[union-attr]
        t0 = time.monotonic()

        def outward(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            s = min(max(t - t0, 0.0) / 6.0, 1.0)  # 6 m east in 6 s, across the fence at 3 m
            v = np.array([1.0, 0.0, 0.0]) if s < 1 else np.zeros(3)
            return p0 + s * np.array([6.0, 0.0, 0.0]), v, np.zeros(3)

        vehicle.follow(outward)
        assert await wait_until(lambda: em.mode is Px4Mode.LOITER, 15.0), em.mode
        assert em.vehicle.fence_breach == "outside the fence"
        await asyncio.sleep(3.0)  # the drone brakes to a hover just past the edge
        x = float(plant.positions[0][0])
        assert start[0] + 3.0 < x < start[0] + 4.5, x  # never reached +6 m
        assert float(np.linalg.norm(plant.velocities[0])) < 0.05
        assert em.vehicle.battery.consumed_mah > 1.0 and em.vehicle.battery.remaining < 1.0
    finally:
        try:
            await asyncio.wait_for(vehicle.stop(), 20.0)
        finally:
            await asyncio.get_running_loop().run_in_executor(None, ground_station.destroy)
            swarm.close()


def _flying_vehicle(**params: float) -> tuple[Any, Any, list[str]]:
    """A Px4Vehicle in the air in OFFBOARD at t = 0, on a plant it steps itself; its
    STATUSTEXTs collected."""
    from sim.plant import Plant
    from sim.px4_vehicle import EmulatorConfig, Px4Mode, Px4Vehicle

    plant = Plant(np.array([[0.0, 0.0, 0.0]]))
    said: list[str] = []
    v = Px4Vehicle(plant, 0, 1, np.zeros(3), EmulatorConfig(), False,
                   announce=lambda: None, say=lambda _s, text: said.append(text))
    for name, value in params.items():
        assert v.params.set(name, value), name
    assert v.arm() == mav.MAV_RESULT_ACCEPTED
    v.landed_state = mav.MAV_LANDED_STATE_IN_AIR
    v.offboard_setpoint((0.0, 0.0, -2.0), None, None, 0.0)
    v.set_mode(Px4Mode.OFFBOARD, 0.0)
    return v, plant, said


def test_offboard_loss_takes_px4s_action() -> None:
    from sim.px4_vehicle import Px4Mode

    v, _, said = _flying_vehicle()  # COM_OBL_RC_ACT 0 (Position): no RC here, so hold
    v.fly(0.4)
    assert v.mode is Px4Mode.OFFBOARD  # within COM_OF_LOSS_T (0.5 s)
    v.fly(0.6)
    assert v.mode is Px4Mode.LOITER and said == ["Failsafe: offboard lost, holding"]
    v, _, said = _flying_vehicle(COM_OBL_RC_ACT=4, COM_OF_LOSS_T=1.0)  # Land
    v.fly(0.9)
    assert v.mode is Px4Mode.OFFBOARD
    v.fly(1.1)
    assert v.mode is Px4Mode.LAND and said == ["Failsafe: offboard lost, landing"]


def test_ground_station_loss_takes_nav_dll_act_once_heard() -> None:
    from sim.px4_vehicle import Px4Mode

    v, _, said = _flying_vehicle(NAV_DLL_ACT=3, COM_DL_LOSS_T=5)  # Land after 5 s
    for t in np.arange(0.0, 20.0, 0.1):  # setpoints keep coming: only the GCS is missing
        v.offboard_setpoint((0.0, 0.0, -2.0), None, None, float(t))
        v.fly(float(t))
    assert v.mode is Px4Mode.OFFBOARD and said == []  # never heard a GCS: nothing to lose
    v.gcs_heard(20.0)
    for t in np.arange(20.0, 26.0, 0.1):
        v.offboard_setpoint((0.0, 0.0, -2.0), None, None, float(t))
        v.fly(float(t))
        if v.mode is Px4Mode.LAND:
            break
    assert v.mode is Px4Mode.LAND and t == pytest.approx(25.1, abs=0.15)
    assert said[0] == "Failsafe: no ground station, landing"  # (then lands: never stepped)
