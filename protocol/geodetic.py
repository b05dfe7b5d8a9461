"""Geodetic positions (latitude, longitude, altitude) <-> the swarm's ENU world frame.

The swarm's world frame is a local ENU tangent plane whose origin, the *swarm origin*, is a
geodetic point: latitude [deg], longitude [deg] and altitude [m, above mean sea level, as
MAVLink reports it]. A vehicle that knows where its estimator's local origin is (MAVLink
GPS_GLOBAL_ORIGIN) and the swarm origin knows where its local frame lies in the world frame:
:func:`geodetic_to_enu` of the one relative to the other.

The conversion goes through WGS84 Earth-centred Earth-fixed coordinates, exact on the
ellipsoid; altitudes are taken as ellipsoidal heights, which leaves the geoid's local slope
(well under a millimetre over a flying field) out. Shapes: one point, (3,).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from protocol.frames import Vec3, as_vec3

__all__ = [
    "DEFAULT_SWARM_ORIGIN",
    "GeoPoint",
    "add_swarm_origin_argument",
    "enu_to_geodetic",
    "geo_point",
    "geodetic_to_enu",
]

GeoPoint = tuple[float, float, float]
"""(latitude [deg], longitude [deg], altitude [m AMSL])."""

#: where PX4 SITL's default world lies (Zurich): the swarm origin unless one is given
DEFAULT_SWARM_ORIGIN: GeoPoint = (47.397742, 8.545594, 488.0)

_A = 6378137.0  # WGS84 semi-major axis [m]
_F = 1.0 / 298.257223563  # WGS84 flattening
_E2 = _F * (2.0 - _F)  # first eccentricity squared


def _ecef(p: GeoPoint) -> np.ndarray:
    lat, lon = math.radians(p[0]), math.radians(p[1])
    n = _A / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
    r = (n + p[2]) * math.cos(lat)
    return np.array([r * math.cos(lon), r * math.sin(lon), (n * (1.0 - _E2) + p[2]) * math.sin(lat)])


def _enu_axes(origin: GeoPoint) -> np.ndarray:
    """Rows: the east, north and up unit vectors at ``origin`` in ECEF."""
    lat, lon = math.radians(origin[0]), math.radians(origin[1])
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def geodetic_to_enu(p: GeoPoint, origin: GeoPoint) -> np.ndarray:
    """Geodetic point ``p`` -> ENU [m] in the tangent frame at ``origin``, shape (3,)."""
    return _enu_axes(origin) @ (_ecef(p) - _ecef(origin))


def enu_to_geodetic(enu: Vec3, origin: GeoPoint) -> GeoPoint:
    """ENU [m] in the tangent frame at ``origin`` -> geodetic point (Bowring's iteration,
    converged to well below a millimetre)."""
    x, y, z = _ecef(origin) + _enu_axes(origin).T @ as_vec3(enu, "enu")
    lon = math.atan2(y, x)
    r = math.hypot(x, y)
    lat = math.atan2(z, r * (1.0 - _E2))
    alt = 0.0
    for _ in range(5):
        n = _A / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
        alt = r / math.cos(lat) - n
        lat = math.atan2(z, r * (1.0 - _E2 * n / (n + alt)))
    return (math.degrees(lat), math.degrees(lon), float(alt))


def geo_point(text: str) -> GeoPoint:
    """``LAT,LON,ALT`` (degrees, degrees, metres AMSL) for an argparse ``type``."""
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}") from None
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and -1000.0 < alt < 20000.0):
        raise argparse.ArgumentTypeError(f"{text!r}: latitude in (-90, 90), longitude in "
                                         "[-180, 180], altitude in (-1000, 20000) m")
    return (lat, lon, alt)


def add_swarm_origin_argument(p: argparse.ArgumentParser | argparse._ArgumentGroup,
                              who: str = "") -> None:
    """``--swarm-origin LAT,LON,ALT`` (:func:`geo_point`, default
    :data:`DEFAULT_SWARM_ORIGIN`); ``who`` starts its help (e.g. ``"mavsdk: "``)."""
    p.add_argument("--swarm-origin", type=geo_point, default=DEFAULT_SWARM_ORIGIN,
                   metavar="LAT,LON,ALT", help=f"{who}the geodetic point [deg, deg, m AMSL] "
                   "of the swarm frame's ENU origin (default PX4 SITL's, %(default)s)")
