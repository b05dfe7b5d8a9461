"""What an emulated PX4 does with the MAVLink messages it receives on one link: the command
protocol (COMMAND_LONG / COMMAND_INT, answered with COMMAND_ACK), offboard setpoints
(SET_POSITION_TARGET_LOCAL_NED), the parameter protocol, the mission protocol
(:mod:`sim.mavlink_mission`: fences), a ground station's heartbeat, and MAVLink FTP, which
it refuses (a NAK: file not found), so a ground station falls back to the parameter
protocol at once.

Parameters: REAL32 values as floats, INT32 ones encoded bytewise in the float field, as PX4
sends them (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).

Messages addressed to another system are ignored; so is every message type not named here.
Input that is no number the vehicle can use is refused as PX4 refuses invalid input, and
counted in the emulator's :class:`~protocol.codec.DropCounter` (reason ``invalid``): a
command whose parameters are not finite is answered MAV_RESULT_DENIED, a setpoint with a
non-finite value in a part its type_mask uses is ignored (it neither moves the drone nor
keeps OFFBOARD alive). A well-formed message it does not take (a PARAM_SET of a read-only
parameter or of a value it does not fly, a setpoint in a frame other than LOCAL_NED) counts
as ``refused``. The counter logs rate-limited: no message writes a log line of its own.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mav

from protocol.codec import DropCounter
from sim.mavlink_link import MavlinkLink
from sim.mavlink_mission import MissionServer, MissionStore
from sim.mavlink_telemetry import Telemetry
from sim.px4_params import ParamTable
from sim.px4_vehicle import Px4Mode, Px4Vehicle

__all__ = ["MessageHandler"]


# Setpoint type_mask bits of SET_POSITION_TARGET_LOCAL_NED.
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6

# MAV_CMD_COMPONENT_ARM_DISARM param2 that forces a disarm in the air.
_FORCE_DISARM = 21196.0

# MAVLink FTP: the NAK opcode and its "file not found" error.
_FTP_NAK, _FTP_ERR_FILE_NOT_FOUND = 129, 10

Params = tuple[float, ...]
"""A command's param1..param7 (COMMAND_INT's x and y as floats)."""


class MessageHandler:
    """Handles the messages ``link`` receives for ``vehicle``; answers go out over ``link``.

    ``commands_received`` lists every command id addressed to us, in arrival order. Refused
    input is counted in ``drops``.
    """

    def __init__(self, link: MavlinkLink, vehicle: Px4Vehicle, telemetry: Telemetry,
                 missions: MissionStore, drops: DropCounter) -> None:
        self._link = link
        self._drops = drops
        self._mav = link.mav
        self._vehicle = vehicle
        self._telemetry = telemetry
        self._params = ParamServer(link, vehicle.params, drops)
        self.missions = MissionServer(link, missions, drops)
        self.commands_received: list[int] = []
        self._by_type: dict[str, Callable[[mav.MAVLink_message, float], None]] = {
            "HEARTBEAT": self._heartbeat,
            "COMMAND_LONG": self._command_long,
            "COMMAND_INT": self._command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._setpoint,
            "PARAM_REQUEST_READ": lambda msg, _now: self._params.read(msg),
            "PARAM_REQUEST_LIST": lambda _msg, _now: self._params.send_all(),
            "PARAM_SET": lambda msg, _now: self._params.set(msg),
            "FILE_TRANSFER_PROTOCOL": lambda msg, _now: self._ftp(msg),
            **self.missions.handlers(),
        }
        self._by_command: dict[int, Callable[[mav.MAVLink_message, Params, float], None]] = {
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mav.MAV_CMD_DO_SET_MODE: self._do_set_mode,
            mav.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mav.MAV_CMD_NAV_LAND: self._land,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_message_interval,
            mav.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
        }

    def handle(self, msg: mav.MAVLink_message, now: float) -> None:
        """Act on ``msg``, received at ``now`` [s]."""
        handler = self._by_type.get(msg.get_type())
        if handler is not None and getattr(msg, "target_system", 0) in (0, self._vehicle.sysid):
            handler(msg, now)

    def _heartbeat(self, msg: mav.MAVLink_message, now: float) -> None:
        if msg.type == mav.MAV_TYPE_GCS:
            self._vehicle.gcs_heard(now)

    def _ftp(self, msg: mav.MAVLink_message) -> None:
        """Every MAVLink FTP request gets a NAK (file not found): no file system here."""
        payload = bytes(msg.payload)
        if len(payload) < 12:
            return
        seq, session, opcode = struct.unpack_from("<HBB", payload)
        nak = bytearray(251)
        struct.pack_into("<HBBBBBBI", nak, 0, (seq + 1) & 0xFFFF, session, _FTP_NAK, 1, opcode,
                         0, 0, 0)
        nak[12] = _FTP_ERR_FILE_NOT_FOUND
        self._link.send(self._mav.file_transfer_protocol_encode(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(nak)))

    # ----------------------------------------------------------------- setpoints

    def _setpoint(self, msg: mav.MAVLink_message, now: float) -> None:
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self._drops.drop("refused", f"setpoint frame {msg.coordinate_frame} ignored")
            return
        mask = msg.type_mask
        p = None if mask & _IGNORE_POS else (msg.x, msg.y, msg.z)
        v = None if mask & _IGNORE_VEL else (msg.vx, msg.vy, msg.vz)
        a = None if mask & _IGNORE_ACC else (msg.afx, msg.afy, msg.afz)
        used = [x for part in (p, v, a) if part is not None for x in part]
        if not _finite(*used):
            self._drops.drop("invalid", f"setpoint ignored: {used} not finite")
            return
        self._vehicle.offboard_setpoint(p, v, a, now)

    # ----------------------------------------------------------------- commands

    def _command_long(self, msg: mav.MAVLink_message, now: float) -> None:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        self._command(msg, params, now)

    def _command_int(self, msg: mav.MAVLink_message, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, params, now)

    def _command(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        self.commands_received.append(msg.command)
        run = self._by_command.get(msg.command)
        if run is None:
            self._ack(msg, mav.MAV_RESULT_UNSUPPORTED)
        else:
            run(msg, params, now)

    def _deny(self, msg: mav.MAVLink_message, why: str) -> None:
        """Refuse a command whose parameters it cannot use: MAV_RESULT_DENIED, PX4's answer
        to invalid parameters."""
        self._drops.drop("invalid", f"command {msg.command} denied: {why}")
        self._ack(msg, mav.MAV_RESULT_DENIED)

    def _ack(self, msg: mav.MAVLink_message, result: int) -> None:
        self._link.send(
            self._mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _arm_disarm(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        if params[0] >= 0.5:
            self._ack(msg, self._vehicle.arm())
        else:
            self._ack(msg, self._vehicle.disarm(forced=abs(params[1] - _FORCE_DISARM) < 0.5))

    def _do_set_mode(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        if not _finite(*params[:3]):
            self._deny(msg, f"mode {params[:3]} not finite")
            return
        self._ack(msg, self._vehicle.request_mode(int(params[1]), int(params[2]), now))

    def _takeoff(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        v = self._vehicle
        if not v.armed:
            self._telemetry.statustext(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            self._ack(msg, mav.MAV_RESULT_DENIED)
            return
        alt = params[6]
        if not math.isfinite(alt) or alt <= 0:
            alt = v.params["MIS_TAKEOFF_ALT"]
        v.aim_takeoff(alt)
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)
        v.set_mode(Px4Mode.TAKEOFF, now)

    def _land(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)
        self._vehicle.set_mode(Px4Mode.LAND, now)

    def _set_message_interval(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        if not _finite(*params[:2]):
            self._deny(msg, f"message {params[0]} interval {params[1]} us not finite")
            return
        self._telemetry.set_interval(int(params[0]), params[1])
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)

    def _request_message(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        if not _finite(params[0]):
            self._deny(msg, f"message id {params[0]} not finite")
            return
        # Ack first, then the message, as PX4 does.
        msg_id = int(params[0])
        known = self._telemetry.knows(msg_id)
        self._ack(msg, mav.MAV_RESULT_ACCEPTED if known else mav.MAV_RESULT_UNSUPPORTED)
        if known:
            self._telemetry.send(msg_id, now)

    def _request_capabilities(self, msg: mav.MAVLink_message, params: Params, now: float) -> None:
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)
        self._telemetry.send(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)


class ParamServer:
    """The parameter protocol over ``link`` for ``params``, in their listing order; a
    refused PARAM_SET is counted in ``drops`` (reason ``refused``, logged rate-limited)."""

    def __init__(self, link: MavlinkLink, params: ParamTable, drops: DropCounter) -> None:
        self._link = link
        self._params = params
        self._drops = drops

    def read(self, msg: mav.MAVLink_message) -> None:
        """PARAM_REQUEST_READ: by index if it is valid, else by name."""
        names = self._params.names
        name = _param_name(msg.param_id)
        if 0 <= msg.param_index < len(names):
            self._send_value(msg.param_index)
        elif name in self._params:
            self._send_value(names.index(name))

    def send_all(self) -> None:
        """PARAM_REQUEST_LIST: every parameter's PARAM_VALUE."""
        for k in range(len(self._params)):
            self._send_value(k)

    def set(self, msg: mav.MAVLink_message) -> None:
        """PARAM_SET, answered with the value the parameter has afterwards (unchanged when
        refused: read-only, or an action the emulator does not fly). PX4 stays silent for an
        unknown parameter; the client times out."""
        name = _param_name(msg.param_id)
        if name not in self._params:
            return
        spec = self._params.specs[name]
        value = _decode(msg.param_value) if spec.integer else float(msg.param_value)
        if not self._params.set(name, value):
            self._drops.drop("refused", f"PARAM_SET {name} = {value:g} refused")
        self._send_value(self._params.names.index(name))

    def _send_value(self, index: int) -> None:
        name = self._params.names[index]
        spec = self._params.specs[name]
        value = self._params[name]
        wire, kind = ((_encode(int(value)), mav.MAV_PARAM_TYPE_INT32) if spec.integer
                      else (value, mav.MAV_PARAM_TYPE_REAL32))
        self._link.send(self._link.mav.param_value_encode(
            name.encode(), wire, kind, len(self._params), index))


def _finite(*values: float) -> bool:
    return all(math.isfinite(x) for x in values)


def _encode(value: int) -> float:
    """An INT32 in the float field, bytewise."""
    return float(struct.unpack("<f", struct.pack("<i", value))[0])


def _decode(wire: float) -> float:
    return float(struct.unpack("<i", struct.pack("<f", wire))[0])


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]
