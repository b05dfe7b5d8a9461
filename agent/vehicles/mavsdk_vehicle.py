"""PX4 through MAVSDK 4.x: a :class:`~agent.vehicles.base.Vehicle` over MAVLink.

MAVSDK 4 is a ctypes wrapper of the C library (no ``mavsdk_server`` process): a
``Mavsdk(Configuration)`` instance owns the MAVLink connections and their threads, and its
asyncio facade (``mavsdk.asyncio``) runs each blocking C call in the loop's default executor
and turns subscriptions into async generators. This is the only module that imports mavsdk;
the agent core reaches it through a factory.

Frames: the agent works in the world ENU frame [m]; PX4 in its local NED frame, whose origin
lies at ``origin_enu`` [m; world ENU]. All conversions go through :mod:`agent.vehicles.frames`.
The world frame is the swarm's: an ENU tangent plane at the geodetic ``swarm_origin``
(:mod:`protocol.geodetic`). At start the vehicle finds where its local origin lies in it from
GPS: PX4's estimator origin (GPS_GLOBAL_ORIGIN) relative to the swarm origin, checked against
its global position (GLOBAL_POSITION_INT) and local position (LOCAL_POSITION_NED), which must
put it in the same place within ``frame_tolerance_m``. A hand-set ``origin_enu`` overrides it
(a vehicle whose GPS does not give the frame: indoors, a motion-capture frame); a global
position that disagrees with it is then only reported.
Time: trajectories are sampled and states stamped on the injected ``clock`` [s].
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Literal

import numpy as np
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError, System
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardAsync,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync, TelemetryError

from agent.vehicles.base import BatteryReading, TrajectoryFn, VehicleError, VehicleState
from agent.vehicles.frames import (
    Vec3,
    as_vec3,
    position_local_ned_to_world_enu,
    setpoint_world_enu_to_local_ned,
    vector_ned_to_enu,
)
from agent.vehicles.px4_safety import (
    FailsafeLimits,
    FenceSpec,
    apply_failsafe,
    upload_fence,
)
from protocol.geodetic import DEFAULT_SWARM_ORIGIN, GeoPoint, geodetic_to_enu
from protocol.messages import Plan

EndAction = Literal["land", "hold"]


class MavsdkVehicle:
    """One PX4 vehicle at MAVSDK connection ``url`` (e.g. ``"udpin://0.0.0.0:14540"``).

    ``origin_enu`` [m]: world ENU position of the vehicle's local NED origin; None: found
    from GPS at start, relative to ``swarm_origin`` (lat [deg], lon [deg], alt [m AMSL]).
    ``takeoff_alt_m`` [m]: climb this much with PX4's takeoff before offboard; None keeps the
    vehicle where it is (Hold). ``end_action``: what :meth:`stop` leaves the vehicle doing.
    ``setpoint_hz``: rate of the position+velocity+acceleration setpoint stream.
    ``clock`` [s]: the agent's clock, for trajectory sampling, state stamps and link health.
    Before arming (:mod:`agent.vehicles.px4_safety`): ``fence`` (None: none) is uploaded as
    the vehicle's geofence with its breach action, and PX4's failsafe parameters are read
    (with ``fix_failsafe`` set where they would leave the drone flying unplanned) and
    checked against ``failsafe_limits``; arming is refused, with the reason, if either fails.

    ``setpoints_sent`` counts setpoints handed to MAVSDK, so tests can measure the rate.
    """

    def __init__(
        self,
        url: str,
        origin_enu: Vec3 | None = None,
        takeoff_alt_m: float | None = 2.0,
        end_action: EndAction = "land",
        setpoint_hz: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        connect_timeout_s: float = 20.0,
        log: logging.Logger | None = None,
        *,
        health_timeout_s: float = 20.0,
        takeoff_timeout_s: float = 30.0,
        command_timeout_s: float = 10.0,
        telemetry_timeout_s: float = 1.0,
        offboard_retries: int = 3,
        offboard_backoff_s: float = 0.25,
        yaw_deg: float | None = None,
        swarm_origin: GeoPoint = DEFAULT_SWARM_ORIGIN,
        frame_tolerance_m: float = 3.0,
        fence: FenceSpec | None = None,
        fix_failsafe: bool = True,
        failsafe_limits: FailsafeLimits = FailsafeLimits(),
    ) -> None:
        if end_action not in ("land", "hold"):
            raise ValueError(f"end_action must be 'land' or 'hold', got {end_action!r}")
        if setpoint_hz < 2.0:
            raise ValueError(f"setpoint_hz must be >= 2 (PX4 offboard minimum), got {setpoint_hz}")
        if takeoff_alt_m is not None and not takeoff_alt_m > 0:
            raise ValueError(f"takeoff_alt_m must be > 0 or None, got {takeoff_alt_m}")
        self.url = url
        self.origin_set = origin_enu is not None
        self.origin_enu = None if origin_enu is None else as_vec3(origin_enu, "origin_enu")
        self.swarm_origin = swarm_origin
        self.frame_tolerance_m = frame_tolerance_m
        self.takeoff_alt_m = takeoff_alt_m
        self.end_action: EndAction = end_action
        self.setpoint_hz = setpoint_hz
        self.connect_timeout_s = connect_timeout_s
        self.health_timeout_s = health_timeout_s
        self.takeoff_timeout_s = takeoff_timeout_s
        self.command_timeout_s = command_timeout_s
        self.telemetry_timeout_s = telemetry_timeout_s
        self.offboard_retries = offboard_retries
        self.offboard_backoff_s = offboard_backoff_s
        self.yaw_deg = yaw_deg
        self.fence = fence
        self.fix_failsafe = fix_failsafe
        self.failsafe_limits = failsafe_limits
        self.failsafe_params: dict[str, float] = {}  # as read before arming
        self._clock = clock
        self._log = log or logging.getLogger(__name__)

        self.setpoints_sent = 0
        self.bad_readings = 0  # telemetry with a non-finite position or velocity
        self._bad_logged = -math.inf
        self._mavsdk: Mavsdk | None = None
        self._system: System | None = None
        self._telemetry: TelemetryAsync | None = None
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._setpoint_task: asyncio.Task[None] | None = None
        self._streaming = False
        self._offboard_active = False
        self._started = False
        self._landing = False
        self._connected = False
        self._state: VehicleState | None = None
        self._last_telemetry = -math.inf
        self._ned: tuple[np.ndarray, np.ndarray] | None = None  # latest local p, v [NED]
        self._global: tuple[float, float, float] | None = None  # latest lat, lon, alt AMSL
        self._battery: BatteryReading | None = None
        self._trajectory: TrajectoryFn | None = None
        self._hold_setpoint: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._status_texts: deque[tuple[float, str]] = deque(maxlen=20)
        self._updated: asyncio.Condition | None = None  # notified on telemetry and STATUSTEXT

    # ----------------------------------------------------------------- Vehicle protocol

    async def start(self) -> None:
        """Connect, wait for health, arm, take off or hold, enter offboard, stream setpoints.

        Raises :class:`VehicleError` naming the reason when any step is refused or times out;
        everything acquired so far is released first."""
        if self._started:
            return
        try:
            await self._connect()
            await self._locate()
            await self._wait_healthy()
            await self._prepare_autopilot()
            await self._arm()
            if self.takeoff_alt_m is not None:
                await self._take_off(self.takeoff_alt_m)
            else:
                await self._hold()
            await self._enter_offboard()
        except BaseException:
            await self._release()
            raise
        self._started = True
        self._log.info(
            "%s: in offboard, streaming setpoints at %.0f Hz", self.url, self.setpoint_hz
        )

    def latest_state(self) -> VehicleState | None:
        return self._state

    def follow(self, trajectory: TrajectoryFn, plan: Plan | None = None) -> None:
        """Track ``trajectory`` (t [s, agent clock] -> ENU p, v, a) from now on; latest wins.
        PX4 takes setpoints, so ``plan`` is not used: the trajectory is sampled here."""
        if not self._landing:
            self._trajectory = trajectory

    def battery(self) -> BatteryReading | None:
        return self._battery

    def healthy(self) -> bool:
        """False once MAVSDK reports the system disconnected or telemetry is older than
        ``telemetry_timeout_s``."""
        return (
            self._started
            and self._connected
            and self._clock() - self._last_telemetry <= self.telemetry_timeout_s
        )

    def land(self) -> None:
        """Hand the drone to PX4's land mode (AUTO.LAND: it descends where it is and disarms
        on touchdown); setpoints stop and :meth:`follow` is ignored from now on."""
        if not self._started or self._landing or self._action is None:
            return
        self._landing = True
        if self._state is not None:  # until PX4 takes over: stay here, not on the old plan
            here = np.array(self._state.position, dtype=float)
            self._hold_setpoint = (here, np.zeros(3), np.zeros(3))
        self._trajectory = None
        self._spawn(self._land(), "land")

    async def _land(self) -> None:
        assert self._action is not None
        self._log.warning("%s: landing (PX4 land mode)", self.url)
        await self._try("land", self._action.land())
        await self._stop_streaming()
        self._offboard_active = False

    async def stop(self) -> None:
        """Stop streaming, leave offboard, land or hold, and release MAVSDK. Idempotent; never
        raises for a vehicle that no longer answers (the failures are logged)."""
        await self._stop_streaming()
        link_ok = (
            self._connected and self._clock() - self._last_telemetry <= self.telemetry_timeout_s
        )
        if self._started and link_ok:
            if self._offboard_active and self._offboard is not None:
                await self._try("offboard stop", self._offboard.stop())
            if self._action is not None:
                if self.end_action == "land" or self._landing:
                    await self._try("land", self._action.land())
                elif not self._offboard_active:
                    await self._try("hold", self._action.hold())
        elif self._started:
            self._log.warning("%s: link lost, leaving the vehicle to its failsafe", self.url)
        self._offboard_active = False
        self._started = self._landing = False
        await self._release()

    # ----------------------------------------------------------------- start steps

    async def _connect(self) -> None:
        self._updated = asyncio.Condition()
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as e:
            raise VehicleError(f"cannot open MAVLink connection {self.url}: {e}") from e
        system = await self._mavsdk.first_autopilot(timeout_s=self.connect_timeout_s)
        if system is None:
            raise VehicleError(
                f"no autopilot heard on {self.url} within {self.connect_timeout_s:g} s"
            )
        self._system = system
        self._connected = True
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._spawn(self._watch_connection(system), "connection")
        self._spawn(self._collect_status_texts(self._telemetry), "statustext")
        self._spawn(self._track_telemetry(self._telemetry), "telemetry")
        self._spawn(self._track_global(self._telemetry), "global position")
        self._spawn(self._track_battery(self._telemetry), "battery")
        self._log.info("%s: autopilot %d connected", self.url, await system.get_system_id())

    async def _locate(self) -> None:
        """Where the local NED origin lies in the swarm frame: from GPS, or the hand-set
        ``origin_enu`` checked against GPS (see the module's description)."""
        if self.origin_enu is None:
            lat, lon, alt = await self._gps_global_origin()
            self.origin_enu = geodetic_to_enu((lat, lon, alt), self.swarm_origin)
            self._log.info("%s: EKF origin %.7f, %.7f, %.2f m: world ENU (%.2f, %.2f, %.2f) m",
                           self.url, lat, lon, alt, *self.origin_enu)
        gap = await self._frame_gap()
        if gap is None or gap <= self.frame_tolerance_m:
            return
        what = (f"{self.url}: global and local position disagree by {gap:.1f} m in the swarm "
                f"frame (origin {tuple(round(float(x), 2) for x in self.origin_enu)} m)")
        if not self.origin_set:
            raise VehicleError(what)
        self._log.warning("%s; the hand-set origin is used", what)

    async def _gps_global_origin(self) -> tuple[float, float, float]:
        """PX4's estimator origin (lat, lon, alt AMSL), asked for until health_timeout_s."""
        assert self._telemetry is not None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.health_timeout_s
        last = "no answer"
        while loop.time() < deadline:
            try:
                o = await asyncio.wait_for(self._telemetry.get_gps_global_origin(),
                                           self.command_timeout_s)
            except (TelemetryError, TimeoutError) as e:
                last = str(e) or type(e).__name__
            else:
                if all(math.isfinite(x) for x in (o.latitude_deg, o.longitude_deg,
                                                   o.altitude_m)):
                    return (o.latitude_deg, o.longitude_deg, o.altitude_m)
                last = "not finite"
            await asyncio.sleep(0.5)
        raise VehicleError(f"{self.url}: no GPS global origin within {self.health_timeout_s:g}"
                           f" s ({last}); without GPS, give the origin by hand (--origin)")

    async def _frame_gap(self, wait_s: float = 3.0) -> float | None:
        """How far apart [m] the global position and the local one (through the origin) put
        the vehicle in the swarm frame; None without a global position within ``wait_s``."""
        assert self.origin_enu is not None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                await self._wait_for(lambda: self._global is not None and self._ned is not None)
        if self._global is None or self._ned is None:
            return None
        by_gps = geodetic_to_enu(self._global, self.swarm_origin)
        by_local = position_local_ned_to_world_enu(self._ned[0], self.origin_enu)
        return float(np.linalg.norm(by_gps - by_local))

    async def _wait_healthy(self) -> None:
        assert self._telemetry is not None
        last = None
        try:
            async with asyncio.timeout(self.health_timeout_s):
                async for health in self._telemetry.subscribe_health():
                    last = health
                    if health.is_local_position_ok and health.is_armable:
                        break
                # Position telemetry must flow too: takeoff and hold start from it.
                await self._wait_for(lambda: self._state is not None)
        except TimeoutError:
            detail = (
                "no health report"
                if last is None
                else f"local position ok={last.is_local_position_ok}, armable={last.is_armable}"
            )
            if self._state is None:
                detail += ", no position telemetry"
            raise VehicleError(
                f"{self.url}: not ready within {self.health_timeout_s:g} s ({detail})"
            ) from None

    async def _prepare_autopilot(self) -> None:
        """The fence and the failsafe parameters, before arming (see the class doc)."""
        assert self._system is not None and self._state is not None
        try:
            if self.fence is not None:
                await upload_fence(self._system, self.fence, self.swarm_origin,
                                   float(self._state.position[2]), self.command_timeout_s,
                                   self._log, self.url)
            else:
                self._log.warning("%s: no flight volume given: no geofence uploaded", self.url)
            action = self.fence.action if self.fence is not None else "hold"
            self.failsafe_params = await apply_failsafe(
                self._system, action, self.fix_failsafe, self.command_timeout_s, self._log,
                self.url, self.failsafe_limits)
        except VehicleError as e:
            raise VehicleError(f"{self.url}: arming refused: {e}") from None

    async def _arm(self) -> None:
        assert self._action is not None
        asked = self._clock()
        try:
            await self._command("arm", self._action.arm())
        except ActionError as e:
            reason = await self._status_text_since(asked)
            raise VehicleError(
                f"{self.url}: arming refused: {e.result.name}" + (f" ({reason})" if reason else "")
            ) from e

    async def _take_off(self, alt_m: float) -> None:
        assert self._action is not None
        state = self._state
        assert state is not None
        try:
            await self._command("set takeoff altitude", self._action.set_takeoff_altitude(alt_m))
        except ActionError as e:
            self._log.warning(
                "%s: takeoff altitude not set (%s); PX4's default applies", self.url, e
            )
        asked = self._clock()
        try:
            await self._command("takeoff", self._action.takeoff())
        except ActionError as e:
            reason = await self._status_text_since(asked)
            raise VehicleError(
                f"{self.url}: takeoff refused: {e.result.name}" + (f" ({reason})" if reason else "")
            ) from e
        target_z = float(state.position[2]) + 0.9 * alt_m
        try:
            async with asyncio.timeout(self.takeoff_timeout_s):
                await self._wait_for(
                    lambda: self._state is not None and self._state.position[2] >= target_z
                )
        except TimeoutError:
            z = None if self._state is None else float(self._state.position[2])
            raise VehicleError(
                f"{self.url}: takeoff to {alt_m:g} m not reached within "
                f"{self.takeoff_timeout_s:g} s (z={z})"
            ) from None

    async def _hold(self) -> None:
        assert self._action is not None
        try:
            await self._command("hold", self._action.hold())
        except ActionError as e:
            self._log.warning("%s: hold refused (%s); entering offboard from here", self.url, e)

    async def _enter_offboard(self) -> None:
        assert self._offboard is not None and self._state is not None
        if self.yaw_deg is None:
            self.yaw_deg = await self._current_yaw_deg()
        here = np.array(self._state.position, dtype=float)
        self._hold_setpoint = (here, np.zeros(3), np.zeros(3))
        # PX4 only accepts OFFBOARD once setpoints are flowing: prime one, then stream.
        await self._send_setpoint(*self._sample())
        self._streaming = True
        self._setpoint_task = self._spawn(self._stream_setpoints(), "setpoints")
        attempts = 1 + self.offboard_retries
        last: OffboardError | None = None
        for k in range(attempts):
            asked = self._clock()
            try:
                await self._command("offboard start", self._offboard.start())
            except OffboardError as e:
                last = e
                reason = await self._status_text_since(asked)
                self._log.warning(
                    "%s: offboard rejected (%s%s), attempt %d/%d",
                    self.url,
                    e.result.name,
                    f": {reason}" if reason else "",
                    k + 1,
                    attempts,
                )
                if k + 1 < attempts:
                    await asyncio.sleep(self.offboard_backoff_s * 2**k)
                continue
            self._offboard_active = True
            return
        assert last is not None
        reason = self._latest_status_text()
        raise VehicleError(
            f"{self.url}: offboard rejected: {last.result.name}"
            + (f" ({reason})" if reason else "")
        ) from last

    async def _current_yaw_deg(self) -> float:
        """Heading [deg, NED yaw] to keep in offboard, so entering it does not turn the drone."""
        assert self._telemetry is not None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                async for euler in self._telemetry.subscribe_attitude_euler():
                    return float(euler.yaw_deg)
        return 0.0

    # ----------------------------------------------------------------- background tasks

    def _spawn(self, coro: object, name: str) -> asyncio.Task[None]:
        task: asyncio.Task[None] = asyncio.create_task(coro, name=f"{self.url} {name}")  # type: ignore[arg-type]
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self._log.error(
                "%s: task %s failed", self.url, task.get_name(), exc_info=task.exception()
            )

    async def _watch_connection(self, system: System) -> None:
        async for connected in system.is_connected_state():
            if connected != self._connected:
                self._log.warning(
                    "%s: %s", self.url, "reconnected" if connected else "disconnected"
                )
            self._connected = connected

    async def _collect_status_texts(self, telemetry: TelemetryAsync) -> None:
        async for st in telemetry.subscribe_status_text():
            self._status_texts.append((self._clock(), st.text))
            self._log.info("%s: autopilot says: %s", self.url, st.text)
            await self._notify()

    async def _track_telemetry(self, telemetry: TelemetryAsync) -> None:
        async for pv in telemetry.subscribe_position_velocity_ned():
            p_ned = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
            v_ned = (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
            now = self._clock()
            if not all(math.isfinite(x) for x in (*p_ned, *v_ned)):
                # passed on as read: the runtime refuses it and brakes from the last good
                # state (agent.runtime); counted and said here, at most every 5 s
                self.bad_readings += 1
                if now - self._bad_logged >= 5.0:
                    self._bad_logged = now
                    self._log.warning("%s: non-finite telemetry (position %s m NED, velocity "
                                      "%s m/s NED; %d so far)", self.url, p_ned, v_ned,
                                      self.bad_readings)
            self._ned = (np.array(p_ned, dtype=float), np.array(v_ned, dtype=float))
            if self.origin_enu is not None:  # no world position before the frame is known
                with np.errstate(invalid="ignore"):  # a NaN or inf stays one, quietly
                    self._state = VehicleState(
                        position=position_local_ned_to_world_enu(p_ned, self.origin_enu),
                        velocity=vector_ned_to_enu(v_ned),
                        stamp=now,
                    )
            self._last_telemetry = now
            await self._notify()

    async def _track_global(self, telemetry: TelemetryAsync) -> None:
        async for pos in telemetry.subscribe_position():
            g = (pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m)
            if all(math.isfinite(x) for x in g):
                self._global = g
                await self._notify()

    async def _track_battery(self, telemetry: TelemetryAsync) -> None:
        """MAVSDK's battery reports (PX4's BATTERY_STATUS and SYS_STATUS), as read: the
        charge left [%] as a fraction, the voltage [V]; the agent checks them."""
        async for b in telemetry.subscribe_battery():
            self._battery = BatteryReading(remaining=b.remaining_percent / 100.0,
                                           voltage_v=b.voltage_v, stamp=self._clock())

    def _sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The setpoint for now [world ENU]: the trajectory's, or the hold point before one."""
        traj = self._trajectory
        if traj is not None:
            p, v, a = traj(self._clock())
            return as_vec3(p, "p"), as_vec3(v, "v"), as_vec3(a, "a")
        assert self._hold_setpoint is not None
        return self._hold_setpoint

    async def _send_setpoint(self, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        assert self._offboard is not None and self.origin_enu is not None
        p_ned, v_ned, a_ned = setpoint_world_enu_to_local_ned(p, v, a, self.origin_enu)
        yaw = float(self.yaw_deg or 0.0)
        await self._offboard.set_position_velocity_acceleration_ned(
            PositionNedYaw(float(p_ned[0]), float(p_ned[1]), float(p_ned[2]), yaw),
            VelocityNedYaw(float(v_ned[0]), float(v_ned[1]), float(v_ned[2]), yaw),
            AccelerationNed(float(a_ned[0]), float(a_ned[1]), float(a_ned[2])),
        )
        self.setpoints_sent += 1

    async def _stream_setpoints(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.setpoint_hz
        next_t = loop.time()
        failures = 0
        while self._streaming:
            next_t += period
            try:
                sp = self._sample()
            except Exception:
                self._log.exception(
                    "%s: trajectory failed; keeping the previous setpoint", self.url
                )
            else:
                try:
                    await self._send_setpoint(*sp)
                    failures = 0
                except Exception as e:  # OffboardError, or MAVSDK's link: the stream goes on
                    failures += 1
                    if failures in (1, 30) or failures % 300 == 0:
                        self._log.warning(
                            "%s: setpoint not sent (%s), %d in a row",
                            self.url,
                            e.result.name if isinstance(e, OffboardError) else repr(e),
                            failures,
                        )
            delay = next_t - loop.time()
            if delay < -period:  # fell behind (a stall): restart the schedule, no burst
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    # ----------------------------------------------------------------- helpers

    async def _command(self, what: str, call: object) -> None:
        """Await a MAVSDK call with a bound; a timeout becomes a VehicleError."""
        try:
            await asyncio.wait_for(call, self.command_timeout_s)  # type: ignore[arg-type]
        except TimeoutError:
            raise VehicleError(
                f"{self.url}: {what}: no answer within {self.command_timeout_s:g} s"
            ) from None

    async def _try(self, what: str, call: object) -> None:
        try:
            await self._command(what, call)
        except (ActionError, OffboardError, VehicleError) as e:
            self._log.warning("%s: %s failed: %s", self.url, what, e)

    def _latest_status_text(self, since: float = -math.inf) -> str | None:
        texts = [text for t, text in self._status_texts if t >= since]
        return texts[-1] if texts else None

    async def _status_text_since(self, since: float, wait_s: float = 0.3) -> str | None:
        """The autopilot's newest STATUSTEXT since ``since`` [s, clock]; PX4 sends the reason
        for a refusal next to the COMMAND_ACK, so give it ``wait_s`` to arrive."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                await self._wait_for(lambda: self._latest_status_text(since) is not None)
        return self._latest_status_text(since)

    async def _notify(self) -> None:
        if self._updated is not None:
            async with self._updated:
                self._updated.notify_all()

    async def _wait_for(self, predicate: Callable[[], bool]) -> None:
        """Until ``predicate()`` holds, re-checked on each telemetry or STATUSTEXT arrival."""
        assert self._updated is not None
        async with self._updated:
            await self._updated.wait_for(predicate)

    async def _stop_streaming(self) -> None:
        self._streaming = False
        task, self._setpoint_task = self._setpoint_task, None
        if task is not None and not task.done():
            # Let the loop finish its current send, so no C call is running at release.
            done, _ = await asyncio.wait({task}, timeout=1.0)
            if not done:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task

    async def _release(self) -> None:
        """Cancel every task and destroy the MAVSDK instance (its connections and threads)."""
        self._streaming = False
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
        self._setpoint_task = None
        self._telemetry = self._action = self._offboard = None
        self._system = None
        self._connected = False
        self._ned = self._global = None
        if not self.origin_set:
            self.origin_enu = None  # found again at the next start: the vehicle may reboot
        mavsdk, self._mavsdk = self._mavsdk, None
        if mavsdk is not None:
            await asyncio.get_running_loop().run_in_executor(None, mavsdk.destroy)
