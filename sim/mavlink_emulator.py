"""A PX4-like MAVLink vehicle over UDP, flying one drone of the :class:`~sim.plant.Plant`.

It speaks enough of PX4's MAVLink dialect for MAVSDK to fly it as a PX4 autopilot and for a
ground station (MAVProxy, QGroundControl) to watch it: heartbeat with PX4 custom modes, the
telemetry MAVSDK's health and position need, GPS, battery, the command, parameter, mission
(geofence) and offboard protocols. It is a test and simulation double, not a PX4 model. Its
parts, each in a module of its own:

- :mod:`sim.px4_vehicle`: the flight side (:class:`Px4Mode`, arming, takeoff, landing,
  offboard, PX4's failsafes) on the plant; AUTO.LOITER and POSCTL hold where the drone is,
  the plant's own hover behaviour when it receives no setpoints; with
  :mod:`sim.px4_params`, :mod:`sim.px4_fence` and :mod:`sim.px4_battery`.
- :mod:`sim.mavlink_link`: the UDP socket and MAVLink 2 framing.
- :mod:`sim.mavlink_telemetry`: the streams and the messages sent on request.
- :mod:`sim.mavlink_handlers`: what is done with each message received, with
  :mod:`sim.mavlink_mission` for the mission protocol.

Transport, as PX4 SITL's (the autopilot sends first, the ground station listens):

- the *onboard* link to the drone's own computer: a UDP socket bound to an ephemeral port on
  127.0.0.1 that sends to ``127.0.0.1:<port>``, i.e. pymavlink's ``udpout:127.0.0.1:<port>``.
  MAVSDK listens there with ``udpin://0.0.0.0:<port>`` (or ``udpin://127.0.0.1:<port>``) and
  answers to the address our packets came from. The reverse (MAVSDK ``udpout://`` to a bound
  emulator) is not supported.
- with ``gcs_port``, a *normal* link to a ground station listening on ``127.0.0.1:<gcs_port>``
  (14550: MAVProxy ``--master=udpin:127.0.0.1:14550``, QGroundControl's default), over a
  :class:`~sim.mavlink_link.Radio` the vehicles of an :class:`EmulatedSwarm` share.

Both links take every command; :meth:`MavlinkEmulator.drop_link` drops the onboard one.

Frames: MAVLink positions are in the vehicle's local NED frame; the plant is in the world
ENU frame; ``origin_enu`` [m] is the world ENU position of the local NED origin. The position
and velocity it reports are the plant's estimate (:attr:`sim.plant.Plant.est_positions`:
noise, bias and dropouts as its :class:`~sim.plant.PlantConfig` says), not its truth.

Input: every datagram to a vehicle's socket is taken, from any sender. Invalid input is
refused as PX4 refuses it (:mod:`sim.mavlink_handlers`, :mod:`sim.mavlink_mission`), and a
message whose handling fails all the same is dropped; each is counted in
:attr:`MavlinkEmulator.drops` (reasons ``invalid``: not finite or out of order; ``refused``:
well formed, not taken: a read-only parameter, a setpoint frame it does not fly, a fence it
cannot hold; ``error``), logged at most once per reason every 5 s with the count since, so
a ground station that sends thousands a second writes a line every 5 s; no message stops
the loop.

Threading: the owner either calls :meth:`MavlinkEmulator.poll` from the loop that steps the
plant (see :func:`run_emulated_swarm`, one thread for the plant and every emulator), or
calls :meth:`MavlinkEmulator.start` for a thread of its own and passes the ``lock`` it holds
while stepping the plant.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from types import TracebackType

import numpy as np
from pymavlink.dialects.v20 import common as mav

from protocol.codec import DropCounter
from protocol.frames import Vec3
from sim.mavlink_handlers import MessageHandler
from sim.mavlink_link import MavlinkLink, Radio
from sim.mavlink_mission import MissionStore
from sim.mavlink_telemetry import Telemetry
from sim.plant import Plant
from sim.px4_params import ParamTable
from sim.px4_vehicle import EmulatorConfig, Px4Mode, Px4Vehicle

__all__ = [
    "EmulatedSwarm",
    "EmulatorConfig",
    "MavlinkEmulator",
    "Px4Mode",
    "Px4Vehicle",
    "ekf_origins",
    "run_emulated_swarm",
]

_log = logging.getLogger(__name__)

Clock = Callable[[], float]


def ekf_origins(ground_enu: np.ndarray, offset_m: float) -> np.ndarray:
    """Where each vehicle's estimator starts its local frame [m, world ENU], shape (n, 3):
    ``offset_m`` from where it sits (``ground_enu``, (n, 3)), vehicle i towards 360 i / n
    degrees (0: east), as if each had been switched on elsewhere and carried to its start
    (0: where it sits, as PX4 at boot)."""
    ground = np.asarray(ground_enu, dtype=float).reshape(-1, 3)
    angle = 2.0 * np.pi * np.arange(len(ground)) / max(1, len(ground))
    return ground + offset_m * np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], 1)


class MavlinkEmulator:
    """Drone ``index`` of ``plant`` as a PX4-like MAVLink system ``sysid`` on UDP ``port``.

    ``clock`` [s] must be the clock the plant is stepped with. The plant is stepped by the
    owner, never by the emulator. The flight state (:attr:`mode`, :attr:`armed`, ...) is
    :attr:`vehicle`'s. ``gcs_port``: also stream to a ground station there, over ``radio``
    (a socket of its own when None). ``drops`` counts the messages refused or dropped (one
    of its own, named after the system id, when None).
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
        gcs_port: int | None = None,
        radio: Radio | None = None,
        drops: DropCounter | None = None,
    ) -> None:
        self.plant = plant
        self.index = index
        self.port = port
        self.sysid = sysid
        self.clock = clock
        self.origin_enu = np.array(origin_enu, dtype=float).reshape(3)
        self.config = config or EmulatorConfig()
        self._lock = lock or threading.RLock()
        self.drops = drops if drops is not None else DropCounter(f"MAVLink system {sysid}",
                                                                 logger=_log)

        self._link = MavlinkLink(sysid, port, host)
        self._links = [self._link]
        if gcs_port is not None:
            self._links.append(MavlinkLink(sysid, gcs_port, host, radio))
        self.vehicle = Px4Vehicle(
            plant,
            index,
            sysid,
            self.origin_enu,
            self.config,
            refuse_arming,
            announce=self._announce,
            say=self._say,
        )
        t0 = clock()
        self._telemetries = [
            Telemetry(link, self.vehicle, self.config, t0, "onboard" if k == 0 else "normal")
            for k, link in enumerate(self._links)
        ]
        self.missions = MissionStore(on_fence=self.vehicle.load_fence)
        self._handlers = [
            MessageHandler(link, self.vehicle, tel, self.missions, self.drops)
            for link, tel in zip(self._links, self._telemetries, strict=True)
        ]
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _announce(self) -> None:
        for tel in self._telemetries:
            tel.heartbeat()

    def _say(self, severity: int, text: str) -> None:
        for tel in self._telemetries:
            tel.statustext(severity, text)

    # ----------------------------------------------------------------- state

    @property
    def mode(self) -> Px4Mode:
        return self.vehicle.mode

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE."""
        return self.vehicle.landed_state

    @property
    def params(self) -> ParamTable:
        return self.vehicle.params

    @property
    def refuse_arming(self) -> bool:
        return self.vehicle.refuse_arming

    @property
    def setpoints_received(self) -> int:
        """Offboard setpoints received in the local NED frame, in any mode."""
        return self.vehicle.setpoints_received

    @property
    def last_setpoint_time(self) -> float:
        """When [s, clock] the last of them arrived (-inf before the first)."""
        return self.vehicle.last_setpoint_time

    @property
    def commands_received(self) -> list[int]:
        """Every command id addressed to us over the onboard link, in arrival order."""
        return self._handlers[0].commands_received

    @property
    def link_up(self) -> bool:
        return self._link.up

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
        for link in self._links:
            link.close()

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
        """Lose the onboard link: from now on nothing is sent and everything received is
        dropped."""
        self._link.drop()

    def restore_link(self) -> None:
        """Bring the link back after :meth:`drop_link`."""
        self._link.restore()

    # ----------------------------------------------------------------- the loop

    def poll(self, now: float) -> None:
        """Handle everything received, run the flight mode, send what is due. ``now`` [s]."""
        for link, handler in zip(self._links, self._handlers, strict=True):
            for msg in link.receive():
                self._handle(handler, msg, now)
        self.vehicle.fly(now)
        for handler, tel in zip(self._handlers, self._telemetries, strict=True):
            handler.missions.poll(now)
            tel.send_due(now)

    def _handle(self, handler: MessageHandler, msg: mav.MAVLink_message, now: float) -> None:
        """Act on one message; one whose handling fails is dropped and counted."""
        try:
            handler.handle(msg, now)
        except Exception as exc:  # a datagram from anyone must not end the loop
            self.drops.drop("error", f"{msg.get_type()}: {type(exc).__name__}: {exc}")


class EmulatedSwarm:
    """``n`` emulators serving drones 0..n-1 of ``plant``, and the plant stepped at
    ``step_hz`` in real time on ``clock``, all on one thread. Use :func:`run_emulated_swarm`.
    ``gcs_port``: every vehicle also streams to a ground station there, over one shared
    :class:`~sim.mavlink_link.Radio`. ``on_step(t)`` runs after each plant step [s, clock],
    under the lock (a truth log)."""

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
        gcs_port: int | None = None,
        on_step: Callable[[float], None] | None = None,
    ) -> None:
        if n > plant.n:
            raise ValueError(f"n={n} emulators but the plant has {plant.n} drones")
        refuse = [refuse_arming] * n if isinstance(refuse_arming, bool) else list(refuse_arming)
        origins = origins_enu if origins_enu is not None else [(0.0, 0.0, 0.0)] * n
        self.plant = plant
        self.clock = clock
        self.dt = 1.0 / step_hz
        self.lock = threading.RLock()
        self._on_step = on_step
        self._radio = None if gcs_port is None else Radio(gcs_port)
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
                gcs_port=gcs_port,
                radio=self._radio,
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
                    if self._on_step is not None:
                        self._on_step(sim_t)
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
    gcs_port: int | None = None,
    on_step: Callable[[float], None] | None = None,
) -> EmulatedSwarm:
    """Start serving ``n`` emulators (sysid 1+i on UDP port base_port+i, and to a ground
    station on ``gcs_port`` if given) and stepping the plant at ``step_hz`` in real time.
    Returns the running swarm; close it (or use it as a context manager) to stop."""
    return EmulatedSwarm(
        plant, n, base_port, clock, origins_enu, refuse_arming, step_hz, config, gcs_port,
        on_step
    ).start()
