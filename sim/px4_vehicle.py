"""PX4's flight behaviour as the MAVLink emulator plays it: modes, arming, takeoff, landing
and offboard, on one drone of the :class:`~sim.plant.Plant`.

AUTO.LOITER and POSCTL mean "hold where you are", which is exactly the plant's own hover
behaviour when it receives no setpoints, so only AUTO.TAKEOFF, AUTO.LAND and OFFBOARD feed
the plant setpoints. PX4's own safety actions, each from its parameters (:mod:`sim.px4_params`):
offboard loss (``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``), ground station heartbeat loss
(``COM_DL_LOSS_T``, ``NAV_DLL_ACT``) and a geofence breach (:mod:`sim.px4_fence`,
``GF_ACTION``); the battery (:mod:`sim.px4_battery`) drains as it flies. :class:`Px4Vehicle` speaks no MAVLink itself: it announces the changes
a heartbeat shows and says its STATUSTEXTs through the two callbacks it is given
(:mod:`sim.mavlink_emulator` wires them to its telemetry).

Frames: the plant is in the world ENU frame, PX4 in the vehicle's local NED frame, whose
origin lies at ``origin_enu`` [m; world ENU]; the world frame's origin is the geodetic point
``EmulatorConfig.swarm_origin`` (:mod:`protocol.geodetic`), which gives the GPS positions.
Home is where the vehicle sat at boot, and where it was last armed.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from pymavlink.dialects.v20 import common as mav

from protocol.frames import (
    position_local_ned_to_world_enu,
    position_world_enu_to_local_ned,
    vector_enu_to_ned,
    vector_ned_to_enu,
)
from protocol.geodetic import DEFAULT_SWARM_ORIGIN, GeoPoint, enu_to_geodetic
from protocol.ratelimit import RateLimit
from sim.plant import Plant
from sim.px4_battery import Battery, BatteryConfig
from sim.px4_fence import Fence, FenceError
from sim.px4_params import (
    DLL_HOLD,
    DLL_LAND,
    GF_HOLD,
    GF_LAND,
    GF_WARN,
    OBL_LAND,
    ParamTable,
    px4_params,
)

__all__ = ["EmulatorConfig", "Px4Mode", "Px4Vehicle"]

_log = logging.getLogger(__name__)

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
    refuse_fence: bool = False  # test switch: every fence upload is refused (MAV_MISSION_INVALID)
    swarm_origin: GeoPoint = DEFAULT_SWARM_ORIGIN  # geodetic point of world ENU (0, 0, 0)
    battery: BatteryConfig = field(default_factory=BatteryConfig)


Announce = Callable[[], None]
"""Publish the heartbeat now: its content (mode, armed) just changed."""
Say = Callable[[int, str], None]
"""Send a STATUSTEXT: (MAV_SEVERITY, text)."""


class Px4Vehicle:
    """Drone ``index`` of ``plant`` flown the way PX4 flies it (MAVLink system ``sysid``).

    The command methods return the MAV_RESULT PX4 would acknowledge. ``params`` holds the PX4
    parameters (:func:`sim.px4_params.px4_params`) and is what the vehicle reads; the plant
    is stepped by its owner, never by the vehicle.
    """

    def __init__(
        self,
        plant: Plant,
        index: int,
        sysid: int,
        origin_enu: np.ndarray,
        config: EmulatorConfig,
        refuse_arming: bool,
        *,
        announce: Announce,
        say: Say,
    ) -> None:
        self.plant = plant
        self.index = index
        self.sysid = sysid
        self.origin_enu = origin_enu
        self.config = config
        self.refuse_arming = refuse_arming
        self._announce = announce
        self._say = say

        self.mode = Px4Mode.POSCTL
        self.armed = False
        self.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
        b = config.battery
        self.params = ParamTable(px4_params(
            plant.config, config.takeoff_alt_m, config.climb_m_s, config.descend_m_s,
            config.offboard_loss_s, b.capacity_mah, b.cells, sysid))
        self.setpoints_received = 0
        self.last_setpoint_time = -math.inf
        self.battery = Battery(b)
        self.fence = Fence()
        self.fence_breach: str | None = None  # what the vehicle breaches now
        self.home_enu = np.array(plant.positions[index], dtype=float)
        self.gcs_heard_at = -math.inf  # last ground station heartbeat [s]
        self._dll_acted = False
        # mode changes and fence uploads come at a ground station's say-so: a line each, up
        # to 10 in any 5 s, so that one repeating them writes a bounded log
        self._lines = RateLimit(5.0, 10)

        self._ground_z_enu = float(plant.positions[index][2])
        self._task_start = np.zeros(3)
        self._task_t0 = 0.0
        self._task_target_z = 0.0

    def state_ned(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimated position [m] and velocity [m/s] in the local NED frame: what PX4's
        estimator reports (the plant's estimate, not its truth)."""
        i = self.index
        p = position_world_enu_to_local_ned(self.plant.est_positions[i], self.origin_enu)
        v = vector_enu_to_ned(self.plant.est_velocities[i])
        return p, v

    def estimate_age_s(self) -> float:
        """How old [s] the estimate :meth:`state_ned` gives is (a lost update repeats)."""
        return float(self.plant.est_age_s[self.index])

    def geodetic(self, p_enu: np.ndarray) -> GeoPoint:
        """World ENU position [m] -> (lat [deg], lon [deg], alt [m AMSL])."""
        return enu_to_geodetic(p_enu, self.config.swarm_origin)

    def global_position(self) -> tuple[GeoPoint, np.ndarray]:
        """The estimated geodetic position and velocity [m/s, NED]: what GPS and the
        estimator report."""
        i = self.index
        return (self.geodetic(self.plant.est_positions[i]),
                vector_enu_to_ned(self.plant.est_velocities[i]))

    def home_ned(self) -> np.ndarray:
        """Home in the local NED frame [m]."""
        return position_world_enu_to_local_ned(self.home_enu, self.origin_enu)

    # ----------------------------------------------------------------- fence, ground station

    def load_fence(self, items: list[mav.MAVLink_mission_item_int_message]) -> str | None:
        """Install uploaded fence items; None, or why they make no fence (the old stays)."""
        if self.config.refuse_fence:
            return "fence uploads refused (emulator test switch)"
        try:
            self.fence.load(items, self.config.swarm_origin)
        except FenceError as e:
            return str(e)
        self._note("fence", f"fence of {len(self.fence.areas)} areas")
        return None

    def fence_enabled(self) -> bool:
        """Whether a fence or a distance limit is in force."""
        p = self.params
        return self.fence.present or p["GF_MAX_HOR_DIST"] > 0 or p["GF_MAX_VER_DIST"] > 0

    def gcs_heard(self, now: float) -> None:
        """A ground station's heartbeat arrived at ``now`` [s]."""
        self.gcs_heard_at = now
        self._dll_acted = False

    # ----------------------------------------------------------------- modes

    def set_mode(self, mode: Px4Mode, now: float) -> None:
        """Switch to ``mode`` at ``now`` [s]; its task (climb, descent) starts from here."""
        if mode is self.mode:
            return
        self.mode = mode
        self._task_start = np.array(self.plant.positions[self.index], dtype=float)
        self._task_t0 = now
        if mode is Px4Mode.LAND:
            self.landed_state = mav.MAV_LANDED_STATE_LANDING
        self._note("mode", f"mode {mode.name}")
        self._announce()  # PX4 publishes mode changes at once, not at the next tick

    def _note(self, kind: str, text: str) -> None:
        """An info line about this vehicle, rate-limited by ``kind`` (:class:`RateLimit`)."""
        n = self._lines.allow(kind)
        if n is not None:
            more = f" ({n - 1} more {kind} lines left out before it)" if n > 1 else ""
            _log.info("sysid %d: %s%s", self.sysid, text, more)

    def request_mode(self, main: int, sub: int, now: float) -> int:
        """MAV_CMD_DO_SET_MODE to PX4 custom (``main``, ``sub``) mode."""
        if main == _MAIN_OFFBOARD:
            if now - self.last_setpoint_time > self.config.offboard_entry_s:
                self._say(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoints")
                return mav.MAV_RESULT_DENIED
            self.set_mode(Px4Mode.OFFBOARD, now)
        elif main in (_MAIN_POSCTL, _MAIN_ALTCTL, _MAIN_MANUAL, _MAIN_STABILIZED):
            self.set_mode(Px4Mode.POSCTL, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_LOITER:
            self.set_mode(Px4Mode.LOITER, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_LAND:
            self.set_mode(Px4Mode.LAND, now)
        elif main == _MAIN_AUTO and sub == _SUB_AUTO_TAKEOFF:
            if not self.armed:
                return mav.MAV_RESULT_DENIED
            self.aim_takeoff(self.params["MIS_TAKEOFF_ALT"])
            self.set_mode(Px4Mode.TAKEOFF, now)
        else:
            return mav.MAV_RESULT_UNSUPPORTED
        return mav.MAV_RESULT_ACCEPTED

    def aim_takeoff(self, alt_m: float) -> None:
        """Aim a takeoff ``alt_m`` [m] above here; entering :attr:`Px4Mode.TAKEOFF` flies it."""
        self._task_target_z = float(self.plant.positions[self.index][2]) + alt_m
        self.landed_state = mav.MAV_LANDED_STATE_TAKEOFF

    # ----------------------------------------------------------------- arming

    def arm(self) -> int:
        """Arm, unless told to refuse (then PX4's reason goes out as a STATUSTEXT)."""
        if self.armed:
            return mav.MAV_RESULT_ACCEPTED
        if self.refuse_arming:
            self._say(mav.MAV_SEVERITY_CRITICAL, self.config.refusal_reason)
            return mav.MAV_RESULT_DENIED
        self.armed = True
        self._ground_z_enu = float(self.plant.positions[self.index][2])
        self.home_enu = np.array(self.plant.positions[self.index], dtype=float)
        self._announce()
        return mav.MAV_RESULT_ACCEPTED

    def disarm(self, forced: bool) -> int:
        """Disarm: on the ground only, unless ``forced``."""
        if self.landed_state != mav.MAV_LANDED_STATE_ON_GROUND and not forced:
            self._say(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mav.MAV_RESULT_DENIED
        self.armed = False
        self._announce()
        return mav.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------- setpoints

    def offboard_setpoint(
        self,
        p_ned: tuple[float, float, float] | None,
        v_ned: tuple[float, float, float] | None,
        a_ned: tuple[float, float, float] | None,
        now: float,
    ) -> None:
        """A local NED setpoint received at ``now`` [s]; None: that part is ignored (position
        stays here, velocity and acceleration zero). Outside OFFBOARD it only counts as
        "offboard available", as in PX4."""
        self.setpoints_received += 1
        self.last_setpoint_time = now
        if self.mode is not Px4Mode.OFFBOARD:
            return
        i = self.index
        if p_ned is None:
            p = np.array(self.plant.positions[i], dtype=float)
        else:
            p = position_local_ned_to_world_enu(p_ned, self.origin_enu)
        v = np.zeros(3) if v_ned is None else vector_ned_to_enu(v_ned)
        a = np.zeros(3) if a_ned is None else vector_ned_to_enu(a_ned)
        self.plant.set_setpoint(i, p, v, a, now)

    # ----------------------------------------------------------------- flying

    def fly(self, now: float) -> None:
        """Run the current mode's task and PX4's safety checks at ``now`` [s]."""
        flying = self.landed_state != mav.MAV_LANDED_STATE_ON_GROUND
        self.battery.update(now, self.armed, flying, self.plant.velocities[self.index])
        if self.armed:
            self._watch_fence(now)
            self._watch_data_link(now)
        if self.mode is Px4Mode.OFFBOARD:
            self._watch_offboard(now)
        elif self.mode is Px4Mode.TAKEOFF:
            self._climb(now)
        elif self.mode is Px4Mode.LAND and self.armed:
            self._descend(now)

    def _failsafe(self, why: str, land: bool, now: float) -> None:
        """PX4's failsafe action: land, or hold where it is (the plant brakes to a hover by
        itself once setpoints stop)."""
        if land:
            self._say(mav.MAV_SEVERITY_WARNING, f"Failsafe: {why}, landing")
            self.set_mode(Px4Mode.LAND, now)
        else:
            self._say(mav.MAV_SEVERITY_WARNING, f"Failsafe: {why}, holding")
            self.set_mode(Px4Mode.LOITER, now)

    def _watch_offboard(self, now: float) -> None:
        if now - self.last_setpoint_time > self.params["COM_OF_LOSS_T"]:
            # Position, Altitude and Manual need RC, which the emulator has none of: hold.
            self._failsafe("offboard lost", self.params["COM_OBL_RC_ACT"] == OBL_LAND, now)

    def _watch_data_link(self, now: float) -> None:
        action = int(self.params["NAV_DLL_ACT"])
        if action not in (DLL_HOLD, DLL_LAND) or self._dll_acted \
                or not math.isfinite(self.gcs_heard_at):
            return
        if now - self.gcs_heard_at > self.params["COM_DL_LOSS_T"]:
            self._dll_acted = True
            if self.mode is not Px4Mode.LAND:
                self._failsafe("no ground station", action == DLL_LAND, now)

    def _watch_fence(self, now: float) -> None:
        p = self.params
        breach = self.fence.breach(self.plant.est_positions[self.index], self.home_enu,
                                   p["GF_MAX_HOR_DIST"], p["GF_MAX_VER_DIST"])
        new = breach is not None and self.fence_breach is None
        self.fence_breach = breach
        if not new or self.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
            return
        action = int(p["GF_ACTION"])
        if action == GF_WARN:
            self._say(mav.MAV_SEVERITY_CRITICAL, f"Geofence violated: {breach}")
        elif action in (GF_HOLD, GF_LAND) and self.mode is not Px4Mode.LAND:
            _log.warning("sysid %d: geofence breached: %s", self.sysid, breach)
            self._failsafe("geofence breach", action == GF_LAND, now)

    def _climb(self, now: float) -> None:
        c, i = self.config, self.index
        climb = self.params["MPC_TKO_SPEED"]
        z = min(self._task_target_z, self._task_start[2] + climb * (now - self._task_t0))
        # Done once there and settled, so AUTO.LOITER (the plant's hold) keeps it there.
        done = (
            abs(self.plant.positions[i][2] - self._task_target_z) <= c.arrive_tol_m
            and float(np.linalg.norm(self.plant.velocities[i])) < 0.1
        )
        self._track_z(z, 0.0 if z >= self._task_target_z else climb, now)
        if done:
            self.landed_state = mav.MAV_LANDED_STATE_IN_AIR
            self.set_mode(Px4Mode.LOITER, now)

    def _descend(self, now: float) -> None:
        c, i = self.config, self.index
        sink = self.params["MPC_LAND_SPEED"]
        z = max(self._ground_z_enu, self._task_start[2] - sink * (now - self._task_t0))
        self._track_z(z, 0.0 if z <= self._ground_z_enu else -sink, now)
        on_ground = self.plant.positions[i][2] <= self._ground_z_enu + c.arrive_tol_m
        if on_ground and abs(self.plant.velocities[i][2]) < 0.1:
            self._track_z(self._ground_z_enu, 0.0, now)  # at rest on the ground, not sinking
            self.landed_state = mav.MAV_LANDED_STATE_ON_GROUND
            self.armed = False
            self._say(mav.MAV_SEVERITY_INFO, "Landing detected, disarmed")
            self._announce()

    def _track_z(self, z: float, vz: float, now: float) -> None:
        """Setpoint straight above or below where the task started: height ``z`` [m, ENU],
        vertical speed ``vz`` [m/s]."""
        p = np.array([self._task_start[0], self._task_start[1], z])
        self.plant.set_setpoint(self.index, p, np.array([0.0, 0.0, vz]), np.zeros(3), now)
