"""What a PX4 vehicle does on its own when nobody plans it: its geofence and its failsafe
parameters, set and checked before it arms.

Geofence: the swarm's flight volume (min, max corners [m, world ENU]) grown by a margin, as
PX4 holds it: the horizontal box as one inclusion polygon of four vertices (latitude,
longitude through the swarm origin, :mod:`protocol.geodetic`), uploaded with MAVSDK's
geofence plugin, and the ceiling as ``GF_MAX_VER_DIST`` [m above home], since PX4's fence
items are horizontal. ``GF_ACTION`` says what a breach does (hold or land).

Failsafe parameters (PX4's numbers, :data:`OBL_ACTIONS` and the like): a drone must not be
left flying with nobody planning it. When the agent stops sending setpoints for
``COM_OF_LOSS_T`` [s] PX4 takes ``COM_OBL_RC_ACT``; Return and Land end on the ground, the
rest hold (the modes that need RC hold without one). A holding drone lands only if losing
its ground station (``NAV_DLL_ACT``: Return or Land, after ``COM_DL_LOSS_T`` [s]; the agent's
MAVSDK is that ground station) ends on the ground too. :func:`failsafe_problems` names every
parameter that breaks this, with its value; :func:`failsafe_fixes` the values that mend it
(``--px4-failsafe set``: NAV_DLL_ACT Land, the timeouts to their bounds).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from mavsdk.asyncio import System
from mavsdk.asyncio.plugins.geofence import (
    FenceType,
    GeofenceAsync,
    GeofenceData,
    GeofenceError,
    Point,
    Polygon,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError

from agent.vehicles.base import VehicleError
from protocol.geodetic import GeoPoint, enu_to_geodetic

__all__ = [
    "FAILSAFE_PARAMS",
    "FailsafeLimits",
    "FenceSpec",
    "apply_failsafe",
    "failsafe_fixes",
    "failsafe_problems",
    "fence_polygon",
    "upload_fence",
]

# COM_OBL_RC_ACT (offboard loss): 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold,
# 6 Terminate, 7 Disarm
OBL_RETURN, OBL_LAND = 3, 4
# NAV_DLL_ACT (ground station loss): 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm
DLL_RETURN, DLL_LAND = 2, 3
# GF_ACTION (geofence breach): 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land
GF_HOLD, GF_RETURN, GF_LAND = 2, 3, 5
FENCE_ACTIONS = {"hold": GF_HOLD, "land": GF_LAND}

FAILSAFE_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T",
                   "GF_ACTION")
_INT_PARAMS = frozenset(("COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T", "GF_ACTION"))


@dataclass(frozen=True)
class FailsafeLimits:
    """Bounds on PX4's own reactions: an offboard loss noticed within ``offboard_loss_s``
    [s], a ground station loss within ``link_loss_s`` [s]."""

    offboard_loss_s: float = 2.0
    link_loss_s: float = 30.0


@dataclass(frozen=True)
class FenceSpec:
    """The fence to upload: the flight volume ``bounds_min``, ``bounds_max`` [m, world ENU]
    grown by ``margin_m`` [m], and PX4's breach ``action`` (``"hold"`` or ``"land"``)."""

    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    margin_m: float = 1.0
    action: str = "hold"

    def __post_init__(self) -> None:
        if self.action not in FENCE_ACTIONS:
            raise ValueError(f"fence action {self.action!r} is not hold or land")
        if not self.margin_m >= 0:
            raise ValueError(f"fence margin {self.margin_m} m < 0")


def fence_polygon(fence: FenceSpec, swarm_origin: GeoPoint) -> list[tuple[float, float]]:
    """The grown box's four corners (lat [deg], lon [deg]), counter-clockwise."""
    m = fence.margin_m
    (x0, y0, _), (x1, y1, _) = fence.bounds_min, fence.bounds_max
    corners = ((x0 - m, y0 - m), (x1 + m, y0 - m), (x1 + m, y1 + m), (x0 - m, y1 + m))
    return [enu_to_geodetic((x, y, 0.0), swarm_origin)[:2] for x, y in corners]


def ceiling_above_home(fence: FenceSpec, home_z_m: float) -> float:
    """GF_MAX_VER_DIST [m]: the grown volume's top above home at ``home_z_m`` [m, ENU]."""
    return max(0.1, fence.bounds_max[2] + fence.margin_m - home_z_m)


def failsafe_problems(params: Mapping[str, float],
                      limits: FailsafeLimits = FailsafeLimits()) -> list[str]:
    """Why ``params`` (PX4's values of :data:`FAILSAFE_PARAMS`) could leave a drone flying
    with nobody planning it, one line per parameter at fault; empty when they cannot."""
    out = []
    of_loss = params["COM_OF_LOSS_T"]
    if not of_loss <= limits.offboard_loss_s:
        out.append(f"COM_OF_LOSS_T = {of_loss:g} s: PX4 notices a lost agent only after it "
                   f"(at most {limits.offboard_loss_s:g} s)")
    obl, dll = int(params["COM_OBL_RC_ACT"]), int(params["NAV_DLL_ACT"])
    if obl not in (OBL_RETURN, OBL_LAND):
        dl_loss = params["COM_DL_LOSS_T"]
        if dll not in (DLL_RETURN, DLL_LAND):
            out.append(f"COM_OBL_RC_ACT = {obl} holds on offboard loss and NAV_DLL_ACT = {dll} "
                       "never lands it: a drone whose agent is gone hovers until its battery "
                       f"is empty (set NAV_DLL_ACT = {DLL_LAND} or COM_OBL_RC_ACT = {OBL_LAND})")
        elif not dl_loss <= limits.link_loss_s:
            out.append(f"COM_DL_LOSS_T = {dl_loss:g} s: a holding drone lands only after it "
                       f"(at most {limits.link_loss_s:g} s)")
    gf = int(params["GF_ACTION"])
    if gf not in (GF_HOLD, GF_RETURN, GF_LAND):
        out.append(f"GF_ACTION = {gf}: a fence breach does not stop the drone "
                   f"(hold {GF_HOLD} or land {GF_LAND})")
    return out


def failsafe_fixes(params: Mapping[str, float], fence_action: str,
                   limits: FailsafeLimits = FailsafeLimits()) -> dict[str, float]:
    """The parameter values that make ``params`` pass :func:`failsafe_problems` with the
    breach action ``fence_action``, changing as little as it can."""
    fix: dict[str, float] = {}
    if not params["COM_OF_LOSS_T"] <= limits.offboard_loss_s:
        fix["COM_OF_LOSS_T"] = min(1.0, limits.offboard_loss_s)
    if int(params["COM_OBL_RC_ACT"]) not in (OBL_RETURN, OBL_LAND):
        if int(params["NAV_DLL_ACT"]) not in (DLL_RETURN, DLL_LAND):
            fix["NAV_DLL_ACT"] = DLL_LAND
        if not params["COM_DL_LOSS_T"] <= limits.link_loss_s:
            fix["COM_DL_LOSS_T"] = math.floor(limits.link_loss_s)
    if int(params["GF_ACTION"]) != FENCE_ACTIONS[fence_action]:
        fix["GF_ACTION"] = FENCE_ACTIONS[fence_action]
    return fix


# ----------------------------------------------------------------- on the vehicle

async def _get(param: ParamAsync, name: str, timeout_s: float) -> float:
    call = param.get_param_int(name) if name in _INT_PARAMS else param.get_param_float(name)
    try:
        return float(await asyncio.wait_for(call, timeout_s))
    except (ParamError, TimeoutError) as e:
        raise VehicleError(f"parameter {name} not read: {str(e) or type(e).__name__}") from None


async def _set(param: ParamAsync, name: str, value: float, timeout_s: float) -> None:
    """Set ``name``; whether it took is read back by the caller (a vehicle that refuses a
    value answers with the one it keeps, which MAVSDK reports as an error or a timeout)."""
    call = (param.set_param_int(name, int(value)) if name in _INT_PARAMS
            else param.set_param_float(name, float(value)))
    try:
        await asyncio.wait_for(call, timeout_s)
    except (ParamError, TimeoutError):
        pass


async def read_failsafe(param: ParamAsync, timeout_s: float) -> dict[str, float]:
    return {name: await _get(param, name, timeout_s) for name in FAILSAFE_PARAMS}


async def apply_failsafe(system: System, fence_action: str, fix: bool, timeout_s: float,
                         log: logging.Logger, who: str,
                         limits: FailsafeLimits = FailsafeLimits()) -> dict[str, float]:
    """Read the failsafe parameters; with ``fix``, set the ones :func:`failsafe_fixes` names
    (GF_ACTION to ``fence_action`` always) and read them again. Returns the values.

    :raises VehicleError: a parameter is not read, or the values leave a drone flying with
        nobody planning it (:func:`failsafe_problems`, each parameter named with its value)."""
    param = ParamAsync(system)
    values = await read_failsafe(param, timeout_s)
    if fix:
        changes = failsafe_fixes(values, fence_action, limits)
        for name, value in changes.items():
            log.info("%s: %s %g -> %g", who, name, values[name], value)
            await _set(param, name, value, timeout_s)
        if changes:
            values = await read_failsafe(param, timeout_s)
    problems = failsafe_problems(values, limits)
    if problems:
        raise VehicleError("; ".join(problems))
    return values


async def upload_fence(system: System, fence: FenceSpec, swarm_origin: GeoPoint,
                       home_z_m: float, timeout_s: float, log: logging.Logger,
                       who: str) -> None:
    """Upload ``fence`` (polygon and ceiling, see the module's description).

    :raises VehicleError: the vehicle refused the polygon or the ceiling."""
    points = [Point(lat, lon) for lat, lon in fence_polygon(fence, swarm_origin)]
    data = GeofenceData(polygons=[Polygon(points, FenceType.INCLUSION)], circles=[])
    try:
        await asyncio.wait_for(GeofenceAsync(system).upload_geofence(data), timeout_s)
    except GeofenceError as e:
        raise VehicleError(f"geofence upload refused: {e.result.name}") from None
    except TimeoutError:
        raise VehicleError(f"geofence upload: no answer within {timeout_s:g} s") from None
    param = ParamAsync(system)
    ceiling = ceiling_above_home(fence, home_z_m)
    await _set(param, "GF_MAX_VER_DIST", ceiling, timeout_s)
    got = await _get(param, "GF_MAX_VER_DIST", timeout_s)
    if not np.isclose(got, ceiling, atol=0.01):
        raise VehicleError(f"GF_MAX_VER_DIST = {got:g} m kept, {ceiling:.2f} m refused")
    log.info("%s: geofence up: box %s..%s m grown by %g m, ceiling %.2f m above home",
             who, fence.bounds_min[:2], fence.bounds_max[:2], fence.margin_m, ceiling)
