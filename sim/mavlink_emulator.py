"""A PX4-like MAVLink vehicle over UDP, flying one drone of the :class:`~sim.plant.Plant`.

It speaks just enough of PX4's MAVLink dialect for MAVSDK to accept it as a PX4 autopilot:
heartbeat with PX4 custom modes, the telemetry MAVSDK's health and position need, the
command, parameter and offboard protocols. It is a test and simulation double, not a PX4
model: AUTO.LOITER and POSCTL mean "hold where you are", which is exactly the plant's own
hover behaviour when it receives no setpoints, so the emulator feeds the plant only in
AUTO.TAKEOFF, AUTO.LAND and OFFBOARD.

Transport: a UDP socket bound to an ephemeral port on 127.0.0.1 that sends to
``127.0.0.1:<port>``, i.e. pymavlink's ``udpout:127.0.0.1:<port>``. MAVSDK listens there
with ``udpin://0.0.0.0:<port>`` (or ``udpin://127.0.0.1:<port>``) and answers to the address
our packets came from; this is PX4 SITL's direction (the autopilot sends first, the ground
station listens) and the one the tests use. The reverse (MAVSDK ``udpout://`` to a bound
emulator) is not supported.

The emulator speaks MAVLink 2 through pymavlink's v2.0 ``common`` dialect objects directly,
so it does not depend on (or change) pymavlink's process-wide ``MAVLINK20`` setting.

Frames: MAVLink positions are in the vehicle's local NED frame; the plant is in the world
ENU frame; ``origin_enu`` [m] is the world ENU position of the local NED origin.

Threading: the owner either calls :meth:`MavlinkEmulator.poll` from the loop that steps the
plant (see :func:`run_emulated_swarm`, one thread for the plant and every emulator), or
calls :meth:`MavlinkEmulator.start` for a thread of its own and passes the ``lock`` it holds
while stepping the plant.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from types import TracebackType

import numpy as np
from pymavlink.dialects.v20 import common as mav

from protocol.frames import (
    Vec3,
    position_local_ned_to_world_enu,
    position_world_enu_to_local_ned,
    vector_enu_to_ned,
    vector_ned_to_enu,
)
from sim.plant import Plant

_log = logging.getLogger(__name__)

Clock = Callable[[], float]

# PX4 custom mode encoding (px4_custom_mode.h): main mode in byte 2, sub mode in byte 3.
_MAIN_MANUAL, _MAIN_ALTCTL, _MAIN_POSCTL, _MAIN_AUTO = 1, 2, 3, 4
_MAIN_OFFBOARD, _MAIN_STABILIZED = 6, 7
_SUB_AUTO_TAKEOFF, _SUB_AUTO_LOITER, _SUB_AUTO_LAND = 2, 3, 6


class Px4Mode(Enum):
    """The PX4 flight modes the emulator flies: value is (main mode, sub mode)."""

    POSCTL = (_MAIN_POSCTL, 0)
    TAKEOFF = (_MAIN_AUTO, _SUB_AUTO_TAKEOFF)
    LOITER = (_MAIN_AUTO, _SUB_AUTO_LOITER)
    OFFBOARD = (_MAIN_OFFBOARD, 0)
    LAND = (_MAIN_AUTO, _SUB_AUTO_LAND)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode for this mode."""
        main, sub = self.value
        return (main << 16) | (sub << 24)


# Setpoint type_mask bits of SET_POSITION_TARGET_LOCAL_NED.
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6

# What SYS_STATUS reports present, enabled and healthy. MAVSDK's telemetry health reads:
# gyro/accel/mag calibration from the 3D_GYRO/3D_ACCEL/3D_MAG bits, local position from
# GPS or OPTICAL_FLOW or VISION_POSITION (present and healthy), global position from GPS,
# and "armable" from the PREARM_CHECK bit of the health field.
_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)

_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)

# Where HOME_POSITION says the local origin is (PX4 SITL's default, Zurich).
_HOME_LAT_DEG, _HOME_LON_DEG, _HOME_ALT_M = 47.397742, 8.545594, 488.0


@dataclass(frozen=True)
class EmulatorConfig:
    """Rates and PX4 behaviour of an emulated vehicle."""

    heartbeat_hz: float = 1.0
    sys_status_hz: float = 2.0
    extended_sys_state_hz: float = 2.0
    local_position_hz: float = 40.0
    attitude_hz: float = 10.0
    offboard_loss_s: float = 0.5  # setpoint age that drops OFFBOARD (PX4 COM_OF_LOSS_T)
    offboard_entry_s: float = 0.5  # setpoints must be younger than this to enter OFFBOARD
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT default
    climb_m_s: float = 1.0
    descend_m_s: float = 0.7
    arrive_tol_m: float = 0.05
    refusal_reason: str = "Arming denied: preflight check failed (emulated)"


class MavlinkEmulator:
    """Drone ``index`` of ``plant`` as a PX4-like MAVLink system ``sysid`` on UDP ``port``.

    ``clock`` [s] must be the clock the plant is stepped with. The plant is stepped by the
    owner, never by the emulator.
    """

    def __init__(
        self,
        plant: Plant,
        index: int,
        port: int,
        sysid: int,
        clock: Clock = time.monotonic,
        origin_enu: Vec3 = (0.0, 0.0, 0.0),
        refuse_arming: bool = False,
        *,
        config: EmulatorConfig | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        host: str = "127.0.0.1",
    ) -> None:
        self.plant = plant
        self.index = index
        self.port = port
        self.sysid = sysid
        self.clock = clock
        self.origin_enu = np.array(origin_enu, dtype=float).reshape(3)
        self.refuse_arming = refuse_arming
        self.config = config or EmulatorConfig()
        self._lock = lock or threading.RLock()
        self._dest = (host, port)

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self._mav.robust_parsing = True  # MAVSDK sends messages outside the common dialect

        self.mode = Px4Mode.POSCTL
        self.armed = False
        self.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
        self.params: dict[str, float] = {
            "MIS_TAKEOFF_ALT": self.config.takeoff_alt_m,
            "COM_OF_LOSS_T": self.config.offboard_loss_s,
        }
        self.setpoints_received = 0
        self.last_setpoint_time = -math.inf
        self.link_up = True
        self.commands_received: list[int] = []

        self._t0 = clock()
        self._ground_z_enu = float(self.plant.positions[index][2])
        self._task_start = np.zeros(3)
        self._task_t0 = 0.0
        self._task_target_z = 0.0
        c = self.config
        self._periods = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0 / c.heartbeat_hz,
            mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0 / c.sys_status_hz,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0 / c.extended_sys_state_hz,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / c.local_position_hz,
            mav.MAVLINK_MSG_ID_ATTITUDE: 1.0 / c.attitude_hz,
        }
        self._next_due = dict.fromkeys(self._periods, -math.inf)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ----------------------------------------------------------------- lifecycle

    def start(self, poll_hz: float = 200.0) -> None:
        """Serve on a thread of our own; the plant's owner must hold ``lock`` while stepping."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run,
            args=(1.0 / poll_hz,),
            name=f"mavlink-emulator-{self.sysid}",
            daemon=True,
        )
        self._thread.start()

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            with self._lock:
                self.poll(self.clock())

    def close(self) -> None:
        """Stop serving and close the socket. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._sock.close()

    def __enter__(self) -> MavlinkEmulator:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def drop_link(self) -> None:
        """Lose the link: from now on nothing is sent and everything received is dropped."""
        self.link_up = False

    def restore_link(self) -> None:
        """Bring the link back after :meth:`drop_link`."""
        self.link_up = True

    # ----------------------------------------------------------------- the loop

    def poll(self, now: float) -> None:
        """Handle everything received, run the flight mode, send what is due. ``now`` [s]."""
        self._receive(now)
        self._fly(now)
        self._send_due(now)

    def _receive(self, now: float) -> None:
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable before the ground station listens
                return
            if not self.link_up:
                continue
            for msg in self._mav.parse_buffer(data) or []:
                self._handle(msg, now)

    def _send(self, msg: mav.MAVLink_message) -> None:
        if not self.link_up:
            return
        try:
            self._sock.sendto(msg.pack(self._mav), self._dest)
        except OSError:
            pass  # nobody listening yet: UDP, like a radio

    def _send_due(self, now: float) -> None:
        for msg_id, period in self._periods.items():
            if period <= 0 or now < self._next_due[msg_id]:
                continue
            # Keep the phase, but never burst to catch up after a stall.
            self._next_due[msg_id] = max(self._next_due[msg_id] + period, now)
            self._send_stream(msg_id, now)

    def _send_stream(self, msg_id: int, now: float) -> bool:
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS
            self._send(
                self._mav.sys_status_encode(
                    _SENSORS, _SENSORS, health, 300, 16000, 500, 90, 0, 0, 0, 0, 0, 0
                )
            )
        elif msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(
                self._mav.extended_sys_state_encode(mav.MAV_VTOL_STATE_MC, self.landed_state)
            )
        elif msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = self._state_ned()
            self._send(
                self._mav.local_position_ned_encode(
                    self._boot_ms(now), *map(float, p), *map(float, v)
                )
            )
        elif msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
            self._send(self._mav.attitude_encode(self._boot_ms(now), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        elif msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self._send(
                self._mav.home_position_encode(
                    int(_HOME_LAT_DEG * 1e7),
                    int(_HOME_LON_DEG * 1e7),
                    int(_HOME_ALT_M * 1e3),
                    0.0,
                    0.0,
                    0.0,
                    [1.0, 0.0, 0.0, 0.0],
                    0.0,
                    0.0,
                    0.0,
                )
            )
        elif msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(
                self._mav.autopilot_version_encode(
                    _CAPABILITIES,
                    (1 << 24) | (15 << 16) | (0xFF),
                    0,
                    0,
                    0,
                    [0] * 8,
                    [0] * 8,
                    [0] * 8,
                    0,
                    0,
                    1000 + self.sysid,
                )
            )
        else:
            return False
        return True

    def _send_heartbeat(self) -> None:
        base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        self._send(
            self._mav.heartbeat_encode(
                mav.MAV_TYPE_QUADROTOR,
                mav.MAV_AUTOPILOT_PX4,
                base_mode,
                self.mode.custom_mode,
                status,
            )
        )

    def _statustext(self, severity: int, text: str) -> None:
        self._send(self._mav.statustext_encode(severity, text.encode()[:50]))

    def _boot_ms(self, now: float) -> int:
        return int((now - self._t0) * 1e3) & 0xFFFFFFFF

    def _state_ned(self) -> tuple[np.ndarray, np.ndarray]:
        p = position_world_enu_to_local_ned(self.plant.positions[self.index], self.origin_enu)
        v = vector_enu_to_ned(self.plant.velocities[self.index])
        return p, v

    # ----------------------------------------------------------------- modes

    def _set_mode(self, mode: Px4Mode, now: float) -> None:
        if mode is self.mode:
            return
        self.mode = mode
        p = np.array(self.plant.positions[self.index], dtype=float)
        self._task_start = p
        self._task_t0 = now
        if mode is Px4Mode.LAND:
            self.landed_state = mav.MAV_LANDED_STATE_LANDING
        _log.info("sysid %d: mode %s", self.sysid, mode.name)
        self._send_heartbeat()  # PX4 publishes mode changes at once, not at the next tick

    def _fly(self, now: float) -> None:
        c = self.config
        i = self.index
        if self.mode is Px4Mode.OFFBOARD:
            if now - self.last_setpoint_time > c.offboard_loss_s:
                # The plant brakes to a hover by itself once setpoints stop (its failsafe).
                self._statustext(mav.MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding")
                self._set_mode(Px4Mode.LOITER, now)
        elif self.mode is Px4Mode.TAKEOFF:
            z0 = self._task_start[2]
            z = min(self._task_target_z, z0 + c.climb_m_s * (now - self._task_t0))
            # Done once there and settled, so AUTO.LOITER (the plant's hold) keeps it there.
            done = (
                abs(self.plant.positions[i][2] - self._task_target_z) <= c.arrive_tol_m
                and float(np.linalg.norm(self.plant.velocities[i])) < 0.1
            )
            vz = 0.0 if z >= self._task_target_z else c.climb_m_s
            p = np.array([self._task_start[0], self._task_start[1], z])
            self.plant.set_setpoint(i, p, np.array([0.0, 0.0, vz]), np.zeros(3), now)
            if done:
                self.landed_state = mav.MAV_LANDED_STATE_IN_AIR
                self._set_mode(Px4Mode.LOITER, now)
        elif self.mode is Px4Mode.LAND and self.armed:
            z0 = self._task_start[2]
            z = max(self._ground_z_enu, z0 - c.descend_m_s * (now - self._task_t0))
            vz = 0.0 if z <= self._ground_z_enu else -c.descend_m_s
            p = np.array([self._task_start[0], self._task_start[1], z])
            self.plant.set_setpoint(i, p, np.array([0.0, 0.0, vz]), np.zeros(3), now)
            on_ground = self.plant.positions[i][2] <= self._ground_z_enu + c.arrive_tol_m
            if on_ground and abs(self.plant.velocities[i][2]) < 0.1:
                self.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
                self.armed = False
                self._statustext(mav.MAV_SEVERITY_INFO, "Landing detected, disarmed")
                self._send_heartbeat()

    # ----------------------------------------------------------------- messages

    def _handle(self, msg: mav.MAVLink_message, now: float) -> None:
        t = msg.get_type()
        if t == "COMMAND_LONG":
            if msg.target_system in (0, self.sysid):
                params = (
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    msg.param5,
                    msg.param6,
                    msg.param7,
                )
                self._command(msg, msg.command, params, now)
        elif t == "COMMAND_INT":
            if msg.target_system in (0, self.sysid):
                params = (
                    msg.param1,
                    msg.param2,
                    msg.param3,
                    msg.param4,
                    float(msg.x),
                    float(msg.y),
                    msg.z,
                )
                self._command(msg, msg.command, params, now)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, self.sysid):
                self._setpoint(msg, now)
        elif t == "PARAM_REQUEST_READ":
            if msg.target_system in (0, self.sysid):
                self._param_read(msg)
        elif t == "PARAM_REQUEST_LIST":
            if msg.target_system in (0, self.sysid):
                for k in range(len(self.params)):
                    self._param_value(k)
        elif t == "PARAM_SET":
            if msg.target_system in (0, self.sysid):
                self._param_set(msg)

    def _setpoint(self, msg: mav.MAVLink_message, now: float) -> None:
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            _log.warning("sysid %d: setpoint frame %d ignored", self.sysid, msg.coordinate_frame)
            return
        self.setpoints_received += 1
        self.last_setpoint_time = now
        if self.mode is not Px4Mode.OFFBOARD:
            return  # PX4 only counts them as "offboard available" outside OFFBOARD
        mask = msg.type_mask
        i = self.index
        if mask & _IGNORE_POS:
            p = np.array(self.plant.positions[i], dtype=float)
        else:
            p = position_local_ned_to_world_enu((msg.x, msg.y, msg.z), self.origin_enu)
        v = np.zeros(3) if mask & _IGNORE_VEL else vector_ned_to_enu((msg.vx, msg.vy, msg.vz))
        a = np.zeros(3) if mask & _IGNORE_ACC else vector_ned_to_enu((msg.afx, msg.afy, msg.afz))
        self.plant.set_setpoint(i, p, v, a, now)

    def _ack(self, msg: mav.MAVLink_message, command: int, result: int) -> None:
        self._send(
            self._mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _command(
        self, msg: mav.MAVLink_message, command: int, params: tuple[float, ...], now: float
    ) -> None:
        self.commands_received.append(command)
        accepted, denied = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(msg, command, self._arm_disarm(params, now))
        elif command == mav.MAV_CMD_DO_SET_MODE:
            self._ack(msg, command, self._do_set_mode(params, now))
        elif command == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                self._statustext(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
                self._ack(msg, command, denied)
                return
            alt = params[6]
            if not math.isfinite(alt) or alt <= 0:
                alt = self.params["MIS_TAKEOFF_ALT"]
            self._task_target_z = float(self.plant.positions[self.index][2]) + alt
            self.landed_state = mav.MAV_LANDED_STATE_TAKEOFF
            self._ack(msg, command, accepted)
            self._set_mode(Px4Mode.TAKEOFF, now)
        elif command == mav.MAV_CMD_NAV_LAND:
            self._ack(msg, command, accepted)
            self._set_mode(Px4Mode.LAND, now)
        elif command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(params[0]), params[1]
            if msg_id in self._periods:
                if interval_us < 0:
                    self._periods[msg_id] = 0.0
                elif interval_us > 0:
                    self._periods[msg_id] = interval_us * 1e-6
            self._ack(msg, command, accepted)
        elif command == mav.MAV_CMD_REQUEST_MESSAGE:
            # Ack first, then the message, as PX4 does.
            msg_id = int(params[0])
            known = msg_id in self._periods or msg_id in (
                mav.MAVLINK_MSG_ID_HOME_POSITION,
                mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            )
            self._ack(msg, command, accepted if known else mav.MAV_RESULT_UNSUPPORTED)
            if known:
                self._send_stream(msg_id, now)
        elif command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, command, accepted)
            self._send_stream(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
        else:
            self._ack(msg, command, mav.MAV_RESULT_UNSUPPORTED)

    def _arm_disarm(self, params: tuple[float, ...], now: float) -> int:
        if params[0] >= 0.5:  # arm
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            if self.refuse_arming:
                self._statustext(mav.MAV_SEVERITY_CRITICAL, self.config.refusal_reason)
                return mav.MAV_RESULT_DENIED
            self.armed = True
            self._ground_z_enu = float(self.plant.positions[self.index][2])
            self._send_heartbeat()
            return mav.MAV_RESULT_ACCEPTED
        forced = abs(params[1] - 21196.0) < 0.5
        if self.landed_state != mav.MAV_LANDED_STATE_ON_GROUND and not forced:
            self._statustext(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mav.MAV_RESULT_DENIED
        self.armed = False
        self._send_heartbeat()
        return mav.MAV_RESULT_ACCEPTED

    def _do_set_mode(self, params: tuple[float, ...], now: float) -> int:
        main, sub = int(params[1]), int(params[2])
        if main == _MAIN_OFFBOARD:
            if now - self.last_setpoint_time > self.config.offboard_entry_s:
                self._statustext(
                    mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoints"
                )
                return mav.MAV_RESULT_DENIED
            self._set_mode(Px4Mode.OFFBOARD, now)
        elif main in (_MAIN_POSCTL, _MAIN_ALTCTL, _MAIN_MANUAL, _MAIN_STABILIZED):
            self._set_mode(Px4Mode.POSCTL, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_LOITER:
            self._set_mode(Px4Mode.LOITER, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_LAND:
            self._set_mode(Px4Mode.LAND, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_TAKEOFF:
            if not self.armed:
                return mav.MAV_RESULT_DENIED
            self._task_target_z = (
                float(self.plant.positions[self.index][2]) + self.params["MIS_TAKEOFF_ALT"]
            )
            self.landed_state = mav.MAV_LANDED_STATE_TAKEOFF
            self._set_mode(Px4Mode.TAKEOFF, now)
        else:
            return mav.MAV_RESULT_UNSUPPORTED
        return mav.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- parameters

    def _param_value(self, index: int) -> None:
        name = list(self.params)[index]
        self._send(
            self._mav.param_value_encode(
                name.encode(),
                float(self.params[name]),
                mav.MAV_PARAM_TYPE_REAL32,
                len(self.params),
                index,
            )
        )

    @staticmethod
    def _param_name(raw: bytes | str) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode(errors="replace")
        return raw.split("\x00", 1)[0]

    def _param_read(self, msg: mav.MAVLink_message) -> None:
        names = list(self.params)
        name = self._param_name(msg.param_id)
        if msg.param_index >= 0 and msg.param_index < len(names):
            self._param_value(msg.param_index)
        elif name in self.params:
            self._param_value(names.index(name))

    def _param_set(self, msg: mav.MAVLink_message) -> None:
        name = self._param_name(msg.param_id)
        if name not in self.params:
            return  # PX4 stays silent for unknown parameters; the client times out
        self.params[name] = float(msg.param_value)
        self._param_value(list(self.params).index(name))


class EmulatedSwarm:
    """``n`` emulators serving drones 0..n-1 of ``plant``, and the plant stepped at
    ``step_hz`` in real time on ``clock``, all on one thread. Use :func:`run_emulated_swarm`."""

    def __init__(
        self,
        plant: Plant,
        n: int,
        base_port: int = 14540,
        clock: Clock = time.monotonic,
        origins_enu: Sequence[Vec3] | None = None,
        refuse_arming: Sequence[bool] | bool = False,
        step_hz: float = 100.0,
        config: EmulatorConfig | None = None,
    ) -> None:
        if n > plant.n:
            raise ValueError(f"n={n} emulators but the plant has {plant.n} drones")
        refuse = [refuse_arming] * n if isinstance(refuse_arming, bool) else list(refuse_arming)
        origins = origins_enu if origins_enu is not None else [(0.0, 0.0, 0.0)] * n
        self.plant = plant
        self.clock = clock
        self.dt = 1.0 / step_hz
        self.lock = threading.RLock()
        self.emulators = [
            MavlinkEmulator(
                plant,
                i,
                base_port + i,
                1 + i,
                clock,
                origins[i],
                refuse[i],
                config=config,
                lock=self.lock,
            )
            for i in range(n)
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="emulated-swarm", daemon=True)

    def start(self) -> EmulatedSwarm:
        self._thread.start()
        return self

    def _run(self) -> None:
        sim_t = self.clock()
        while not self._stop.is_set():
            now = self.clock()
            with self.lock:
                steps = 0
                while sim_t + self.dt <= now and steps < 10:
                    self.plant.step(self.dt, sim_t)
                    sim_t += self.dt
                    steps += 1
                if steps == 10:
                    sim_t = now  # fell behind: drop time rather than spiral
                for emulator in self.emulators:
                    emulator.poll(now)
            self._stop.wait(max(0.0, sim_t + self.dt - self.clock()))

    def close(self) -> None:
        """Stop the loop and close every emulator. Idempotent."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for emulator in self.emulators:
            emulator.close()

    def __enter__(self) -> EmulatedSwarm:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def run_emulated_swarm(
    plant: Plant,
    n: int,
    base_port: int = 14540,
    clock: Clock = time.monotonic,
    origins_enu: Sequence[Vec3] | None = None,
    refuse_arming: Sequence[bool] | bool = False,
    step_hz: float = 100.0,
    config: EmulatorConfig | None = None,
) -> EmulatedSwarm:
    """Start serving ``n`` emulators (sysid 1+i on UDP port base_port+i) and stepping the
    plant at ``step_hz`` in real time. Returns the running swarm; close it (or use it as a
    context manager) to stop."""
    return EmulatedSwarm(
        plant, n, base_port, clock, origins_enu, refuse_arming, step_hz, config
    ).start()
