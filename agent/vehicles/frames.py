"""ENU <-> NED conversions for the vehicle adapters.

The functions live in :mod:`protocol.frames` (shared with the simulator, which must not
import the agent); this module only re-exports them so agent code has one local name.
"""

from __future__ import annotations

from protocol.frames import (
    Vec3,
    as_vec3,
    position_local_ned_to_world_enu,
    position_world_enu_to_local_ned,
    setpoint_local_ned_to_world_enu,
    setpoint_world_enu_to_local_ned,
    vector_enu_to_ned,
    vector_ned_to_enu,
)

__all__ = [
    "Vec3",
    "as_vec3",
    "position_local_ned_to_world_enu",
    "position_world_enu_to_local_ned",
    "setpoint_local_ned_to_world_enu",
    "setpoint_world_enu_to_local_ned",
    "vector_enu_to_ned",
    "vector_ned_to_enu",
]
