"""ENU <-> NED frame conversions: the single home for them.

The swarm works in one local ENU world frame (x east, y north, z up) [m]. PX4 and MAVLink
work in each vehicle's local NED frame (x north, y east, z down), whose origin is where that
vehicle's estimator started. ``origin_enu`` is the world ENU position [m] of a vehicle's
local NED origin, so several vehicles share one world frame.

Every function takes and returns float arrays of shape (3,) and never modifies its input.
Free vectors (velocity [m/s], acceleration [m/s^2]) only change axes; positions also shift by
the origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Swapping x/y and negating z maps ENU to NED and back: the matrix is its own inverse.
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

Vec3 = np.ndarray | Sequence[float]


def as_vec3(v: Vec3, name: str = "vector") -> np.ndarray:
    """``v`` as a new float array of shape (3,); ValueError naming ``name`` otherwise."""
    a = np.array(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


def vector_enu_to_ned(v_enu: Vec3) -> np.ndarray:
    """A free vector (velocity, acceleration) from ENU to NED axes, shape (3,)."""
    return _SWAP @ as_vec3(v_enu, "v_enu")


def vector_ned_to_enu(v_ned: Vec3) -> np.ndarray:
    """A free vector (velocity, acceleration) from NED to ENU axes, shape (3,)."""
    return _SWAP @ as_vec3(v_ned, "v_ned")


def position_world_enu_to_local_ned(
    p_world_enu: Vec3, origin_enu: Vec3 = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """World ENU position [m] -> the vehicle's local NED position [m], shape (3,).

    ``origin_enu`` [m; world ENU] is where the vehicle's local NED origin lies."""
    return _SWAP @ (as_vec3(p_world_enu, "p_world_enu") - as_vec3(origin_enu, "origin_enu"))


def position_local_ned_to_world_enu(
    p_local_ned: Vec3, origin_enu: Vec3 = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """The vehicle's local NED position [m] -> world ENU position [m], shape (3,).

    ``origin_enu`` [m; world ENU] is where the vehicle's local NED origin lies."""
    return as_vec3(origin_enu, "origin_enu") + _SWAP @ as_vec3(p_local_ned, "p_local_ned")


def setpoint_world_enu_to_local_ned(
    p_enu: Vec3, v_enu: Vec3, a_enu: Vec3, origin_enu: Vec3 = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A world ENU (position [m], velocity [m/s], acceleration [m/s^2]) triple -> local NED."""
    return (
        position_world_enu_to_local_ned(p_enu, origin_enu),
        vector_enu_to_ned(v_enu),
        vector_enu_to_ned(a_enu),
    )


def setpoint_local_ned_to_world_enu(
    p_ned: Vec3, v_ned: Vec3, a_ned: Vec3, origin_enu: Vec3 = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A local NED (position [m], velocity [m/s], acceleration [m/s^2]) triple -> world ENU."""
    return (
        position_local_ned_to_world_enu(p_ned, origin_enu),
        vector_ned_to_enu(v_ned),
        vector_ned_to_enu(a_ned),
    )
