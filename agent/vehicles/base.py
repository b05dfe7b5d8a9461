"""The vehicle interface the agent core flies through.

Two implementations: :mod:`agent.vehicles.zenoh_sim` (the sim process over Zenoh) and
:mod:`agent.vehicles.mavsdk_vehicle` (PX4 through MAVSDK). The agent core imports only this
module, never zenoh or mavsdk.

Frame: local ENU world frame [m], time in seconds on the agent's clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from protocol.messages import Plan

# A trajectory the vehicle should track: t [s, agent clock] -> (p, v, a), each shape (3,).
TrajectoryFn = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class VehicleState:
    """Measured state. position [m] and velocity [m/s], ENU world frame, shape (3,);
    stamp [s] on the agent's clock."""

    position: np.ndarray
    velocity: np.ndarray
    stamp: float


@dataclass(frozen=True)
class BatteryReading:
    """One battery report of the vehicle, as read: ``remaining`` the charge left as a
    fraction (1.0: full), ``voltage_v`` [V], either None where the vehicle gives none (a
    reading may be absurd or NaN: the agent checks it, :mod:`protocol.plausible`); ``stamp``
    [s] on the agent's clock."""

    remaining: float | None
    voltage_v: float | None
    stamp: float


class VehicleError(Exception):
    """The vehicle refused or lost something; the message says what and why."""


class Vehicle(Protocol):
    """What the agent needs of a vehicle."""

    async def start(self) -> None:
        """Connect, wait until healthy, arm, take off or hold, enter offboard. Raises
        :class:`VehicleError` with the reason when the vehicle refuses."""

    def latest_state(self) -> VehicleState | None:
        """Newest measured state, or None before the first one arrived."""

    def follow(self, trajectory: TrajectoryFn, plan: Plan | None = None) -> None:
        """Track this trajectory from now on; the vehicle streams setpoints sampled from it at
        its own rate (>= 20 Hz). ``plan``, when given, is the same trajectory as a wire plan
        (control points, start time): a vehicle that tracks splines itself (the sim) is
        sent that instead."""

    def healthy(self) -> bool:
        """False once the link to the vehicle is lost."""

    def battery(self) -> BatteryReading | None:
        """Newest battery report, or None: none yet, or a vehicle without a battery (the
        sim's plant)."""

    def land(self) -> None:
        """The drone is down after a planned descent: hand it to the vehicle's own land mode
        (PX4: AUTO.LAND, which disarms on touchdown), which ignores :meth:`follow` from then
        on. A vehicle without one (the sim) keeps following what it is sent."""

    async def stop(self) -> None:
        """Leave offboard and land or hold, as configured; release every resource."""
