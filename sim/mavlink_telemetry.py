"""What an emulated PX4 sends unasked or on request: its telemetry streams, HOME_POSITION,
GPS_GLOBAL_ORIGIN, AUTOPILOT_VERSION and STATUSTEXT.

Each link streams what PX4's MAVLink mode for it does (``mavlink start -m``): ``"onboard"``
towards the companion computer (fast local position, the rates of the
:class:`~sim.px4_vehicle.EmulatorConfig`), ``"normal"`` towards a ground station (positions
a few times a second, battery, GPS, VFR_HUD). MAV_CMD_SET_MESSAGE_INTERVAL may change a
stream's rate; every message here can also be requested once (MAV_CMD_REQUEST_MESSAGE).

SYS_STATUS is honest about what the emulator models: gyro, accelerometer, magnetometer,
barometer, GPS, the estimator (AHRS), the battery and the pre-arm check are present, enabled
and healthy; the geofence is present and enabled while a fence or a distance limit is in
force, and unhealthy only while the vehicle breaches it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mav

from sim.mavlink_link import MavlinkLink
from sim.px4_vehicle import EmulatorConfig, Px4Vehicle

__all__ = ["PROFILES", "Telemetry"]

# MAVSDK's health reads gyro/accel/mag calibration from the 3D_GYRO/3D_ACCEL/3D_MAG bits,
# local and global position from GPS (present and healthy), and "armable" from PREARM_CHECK.
_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)

_M = mav
#: stream rates [Hz] per link mode; None: the EmulatorConfig's rate for that stream
PROFILES: dict[str, dict[int, float | None]] = {
    "onboard": {
        _M.MAVLINK_MSG_ID_HEARTBEAT: None, _M.MAVLINK_MSG_ID_SYS_STATUS: None,
        _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: None, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
        _M.MAVLINK_MSG_ID_ATTITUDE: None, _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
        _M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0, _M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
        _M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    },
    "normal": {
        _M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, _M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2.0,
        _M.MAVLINK_MSG_ID_ATTITUDE: 4.0, _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
        _M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0, _M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
        _M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, _M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    },
}

_UNKNOWN_U16 = 65535
_UNKNOWN_I16 = 32767


class Telemetry:
    """The messages ``vehicle`` sends over ``link`` on its own, as a ``profile`` link (a key
    of :data:`PROFILES`); ``t0`` [s] is its boot time."""

    def __init__(self, link: MavlinkLink, vehicle: Px4Vehicle, config: EmulatorConfig,
                 t0: float, profile: str = "onboard") -> None:
        self._link = link
        self._mav = link.mav
        self._vehicle = vehicle
        self._t0 = t0
        configured = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: config.heartbeat_hz,
            mav.MAVLINK_MSG_ID_SYS_STATUS: config.sys_status_hz,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: config.extended_sys_state_hz,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: config.local_position_hz,
            mav.MAVLINK_MSG_ID_ATTITUDE: config.attitude_hz,
        }
        self._periods = {
            k: 1.0 / (configured[k] if hz is None else hz) for k, hz in PROFILES[profile].items()
        }
        self._next_due = dict.fromkeys(self._periods, -math.inf)
        self._encoders: dict[int, Callable[[float], mav.MAVLink_message]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: lambda _now: self._heartbeat(),
            mav.MAVLINK_MSG_ID_SYS_STATUS: lambda _now: self._sys_status(),
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda _now: self._extended_sys_state(),
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: lambda _now: self._battery_status(),
            mav.MAVLINK_MSG_ID_VFR_HUD: lambda _now: self._vfr_hud(),
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda _now: self._autopilot_version(),
        }

    # ----------------------------------------------------------------- sending

    def send_due(self, now: float) -> None:
        """Send every stream whose period has elapsed at ``now`` [s]."""
        for msg_id, period in self._periods.items():
            if period <= 0 or now < self._next_due[msg_id]:
                continue
            # Keep the phase, but never burst to catch up after a stall.
            self._next_due[msg_id] = max(self._next_due[msg_id] + period, now)
            self.send(msg_id, now)

    def knows(self, msg_id: int) -> bool:
        """Whether message ``msg_id`` can be requested."""
        return msg_id in self._encoders

    def send(self, msg_id: int, now: float) -> None:
        """Send message ``msg_id`` once, now; it must be one this telemetry :meth:`knows`."""
        self._link.send(self._encoders[msg_id](now))

    def set_interval(self, msg_id: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``interval_us`` [us] < 0 stops stream ``msg_id``, 0
        keeps its rate, > 0 sets it (and streams a message that can be requested)."""
        if interval_us < 0 and msg_id in self._periods:
            self._periods[msg_id] = 0.0
        elif interval_us > 0 and self.knows(msg_id):
            self._periods[msg_id] = interval_us * 1e-6
            self._next_due.setdefault(msg_id, -math.inf)

    def heartbeat(self) -> None:
        """Publish the heartbeat now (the vehicle's mode or arming changed)."""
        self._link.send(self._heartbeat())

    def statustext(self, severity: int, text: str) -> None:
        """Send ``text`` (cut to MAVLink's 50 bytes) with MAV_SEVERITY ``severity``."""
        self._link.send(self._mav.statustext_encode(severity, text.encode()[:50]))

    # ----------------------------------------------------------------- messages

    def _boot_ms(self, now: float) -> int:
        return int((now - self._t0) * 1e3) & 0xFFFFFFFF

    def _heartbeat(self) -> mav.MAVLink_message:
        v = self._vehicle
        base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if v.armed:
            base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if v.armed else mav.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base_mode, v.mode.custom_mode, status
        )

    def _sys_status(self) -> mav.MAVLink_message:
        v, b = self._vehicle, self._vehicle.battery
        present = _SENSORS | (mav.MAV_SYS_STATUS_GEOFENCE if v.fence_enabled() else 0)
        health = _SENSORS | (0 if v.fence_breach else mav.MAV_SYS_STATUS_GEOFENCE)
        return self._mav.sys_status_encode(
            present, present, health, 300, int(b.voltage_v * 1e3), int(b.current_a * 100),
            round(b.remaining * 100), 0, 0, 0, 0, 0, 0
        )

    def _battery_status(self) -> mav.MAVLink_message:
        b = self._vehicle.battery
        cells = [int(b.cell_v * 1e3)] * b.config.cells + [_UNKNOWN_U16] * (10 - b.config.cells)
        return self._mav.battery_status_encode(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, _UNKNOWN_I16, cells,
            int(b.current_a * 100), int(b.consumed_mah), int(b.energy_j / 100),
            round(b.remaining * 100)
        )

    def _extended_sys_state(self) -> mav.MAVLink_message:
        return self._mav.extended_sys_state_encode(
            mav.MAV_VTOL_STATE_MC, self._vehicle.landed_state
        )

    def _local_position(self, now: float) -> mav.MAVLink_message:
        p, v = self._vehicle.state_ned()  # the estimate, stamped when it was measured
        return self._mav.local_position_ned_encode(
            self._boot_ms(now - self._vehicle.estimate_age_s()), *map(float, p), *map(float, v)
        )

    def _global_position(self, now: float) -> mav.MAVLink_message:
        v = self._vehicle
        (lat, lon, alt), vel = v.global_position()
        home_alt = v.geodetic(v.home_enu)[2]
        return self._mav.global_position_int_encode(
            self._boot_ms(now - v.estimate_age_s()), _e7(lat), _e7(lon), int(alt * 1e3),
            int((alt - home_alt) * 1e3), *(int(x * 100) for x in vel), _UNKNOWN_U16
        )

    def _gps_raw(self, now: float) -> mav.MAVLink_message:
        (lat, lon, alt), vel = self._vehicle.global_position()
        speed = float(np.hypot(vel[0], vel[1]))
        cog = int(math.degrees(math.atan2(vel[1], vel[0])) % 360 * 100) if speed > 0.2 else \
            _UNKNOWN_U16
        return self._mav.gps_raw_int_encode(
            int((now - self._t0) * 1e6), mav.GPS_FIX_TYPE_3D_FIX, _e7(lat), _e7(lon),
            int(alt * 1e3), 70, 110, int(speed * 100), cog, 14
        )

    def _vfr_hud(self) -> mav.MAVLink_message:
        (_, _, alt), vel = self._vehicle.global_position()
        speed = float(np.hypot(vel[0], vel[1]))
        throttle = int(min(100.0, 50.0 * self._vehicle.battery.current_a
                           / self._vehicle.battery.config.hover_a)) if self._vehicle.armed else 0
        return self._mav.vfr_hud_encode(speed, speed, 0, throttle, alt, -float(vel[2]))

    def _attitude(self, now: float) -> mav.MAVLink_message:
        return self._mav.attitude_encode(self._boot_ms(now), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _home_position(self, now: float) -> mav.MAVLink_message:
        v = self._vehicle
        lat, lon, alt = v.geodetic(v.home_enu)
        x, y, z = (float(c) for c in v.home_ned())
        return self._mav.home_position_encode(
            _e7(lat), _e7(lon), int(alt * 1e3), x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int((now - self._t0) * 1e6)
        )

    def _gps_global_origin(self, now: float) -> mav.MAVLink_message:
        v = self._vehicle
        lat, lon, alt = v.geodetic(v.origin_enu)
        return self._mav.gps_global_origin_encode(_e7(lat), _e7(lon), int(alt * 1e3),
                                                  int((now - self._t0) * 1e6))

    def _autopilot_version(self) -> mav.MAVLink_message:
        return self._mav.autopilot_version_encode(
            _CAPABILITIES,
            (1 << 24) | (15 << 16) | (0xFF),  # flight_sw_version: v1.15.0, official release
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            1000 + self._vehicle.sysid,  # uid
        )


def _e7(deg: float) -> int:
    return round(deg * 1e7)
