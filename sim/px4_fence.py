"""An emulated vehicle's geofence: the fence items a ground station uploads (MAVLink mission
protocol, MAV_MISSION_TYPE_FENCE) and PX4's distance limits, as a breach test.

Items, PX4's fence commands: polygon vertices (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION /
_EXCLUSION, param1 the polygon's vertex count, consecutive items one polygon) and circles
(MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION / _EXCLUSION, param1 the radius [m]), each at a latitude
and longitude. Like PX4's, they are horizontal: the vehicle is outside when it is outside
every inclusion area (if there is one) or inside any exclusion area. ``GF_MAX_HOR_DIST`` [m]
(from home, horizontally) and ``GF_MAX_VER_DIST`` [m] (above home) bound it as well, when > 0.

Geometry is in the swarm's ENU frame (:mod:`protocol.geodetic`): each item's position is
converted once, at upload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

from protocol.geodetic import GeoPoint, geodetic_to_enu

__all__ = ["Fence", "FenceError"]

_POLY_IN = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_POLY_OUT = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
_CIRCLE_IN = mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
_CIRCLE_OUT = mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION


class FenceError(ValueError):
    """The fence items do not make a fence (the reason says why)."""


@dataclass(frozen=True)
class _Area:
    inclusion: bool
    polygon: np.ndarray | None  # (k, 2) ENU x, y [m]
    center: np.ndarray | None  # (2,) ENU x, y [m]
    radius_m: float = 0.0

    def contains(self, xy: np.ndarray) -> bool:
        if self.polygon is None:
            assert self.center is not None
            return float(np.linalg.norm(xy - self.center)) <= self.radius_m
        return _inside_polygon(xy, self.polygon)


def _inside_polygon(xy: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd rule (a ray along +x)."""
    x, y = float(xy[0]), float(xy[1])
    inside = False
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


class Fence:
    """The areas uploaded as fence items; empty until a ground station uploads some."""

    def __init__(self) -> None:
        self.areas: list[_Area] = []

    @property
    def present(self) -> bool:
        return bool(self.areas)

    def load(self, items: list[mav.MAVLink_mission_item_int_message],
             swarm_origin: GeoPoint) -> None:
        """Replace the areas by ``items`` (raises :class:`FenceError`, keeping the old ones)."""
        areas: list[_Area] = []
        k = 0
        while k < len(items):
            item = items[k]
            xy = _xy(item, swarm_origin)
            if item.command in (_CIRCLE_IN, _CIRCLE_OUT):
                if not item.param1 > 0:
                    raise FenceError(f"item {k}: circle radius {item.param1} m")
                areas.append(_Area(item.command == _CIRCLE_IN, None, xy, float(item.param1)))
                k += 1
            elif item.command in (_POLY_IN, _POLY_OUT):
                n = int(item.param1) if math.isfinite(item.param1) else 0
                group = items[k:k + n]
                if n < 3 or len(group) < n or any(g.command != item.command for g in group):
                    raise FenceError(f"item {k}: polygon of {item.param1:g} vertices is incomplete")
                poly = np.array([_xy(g, swarm_origin) for g in group])
                areas.append(_Area(item.command == _POLY_IN, poly, None))
                k += n
            else:
                raise FenceError(f"item {k}: command {item.command} is no fence item")
        self.areas = areas

    def clear(self) -> None:
        self.areas = []

    def breach(self, p_enu: np.ndarray, home_enu: np.ndarray, max_hor_m: float,
               max_ver_m: float) -> str | None:
        """What ``p_enu`` [m, world ENU] breaches, or None: the fence areas, or the limits
        from ``home_enu`` (each off when 0)."""
        xy = np.asarray(p_enu[:2], dtype=float)
        inclusions = [a for a in self.areas if a.inclusion]
        if inclusions and not any(a.contains(xy) for a in inclusions):
            return "outside the fence"
        if any(a.contains(xy) for a in self.areas if not a.inclusion):
            return "inside an exclusion area"
        if max_hor_m > 0 and float(np.linalg.norm(xy - home_enu[:2])) > max_hor_m:
            return f"more than {max_hor_m:g} m from home"
        if max_ver_m > 0 and float(p_enu[2] - home_enu[2]) > max_ver_m:
            return f"more than {max_ver_m:g} m above home"
        return None


def _xy(item: mav.MAVLink_mission_item_int_message, origin: GeoPoint) -> np.ndarray:
    geo = (item.x * 1e-7, item.y * 1e-7, origin[2])
    return geodetic_to_enu(geo, origin)[:2]
