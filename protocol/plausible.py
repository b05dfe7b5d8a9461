"""Plausibility of a decoded message by meaning, not only by type.

The codec (:mod:`protocol.codec`) guarantees types, shapes and finite numbers; a finite
number can still be absurd (a coordinate of 1e308 m, a drone at 3 km/s, a stamp from last
year). :class:`Plausible` checks a message against a flight volume grown by a margin,
physical limits and the receiver's clock, and returns why it is refused (or None). Receivers
count a refusal in their :class:`~protocol.codec.DropCounter` under reason ``implausible``
with that text, and go on with the message they had.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol.clock import from_ns
from protocol.messages import (
    MAX_COORD_M,
    MAX_SPEED_MPS,
    NO_PAIR_M,
    Message,
    Mission,
    Plan,
    RunStatus,
    State,
    Telemetry,
    Truth,
)

__all__ = ["MARGIN_M", "MAX_RADIUS_M", "MAX_SPEED_MPS", "MAX_STAMP_SKEW_S", "WORLD_M",
           "Plausible"]

MARGIN_M = 3.0
"""How far outside its flight volume a position may be and still be believed [m]."""
WORLD_M = MAX_COORD_M
"""No coordinate lies farther from the origin than this, whatever the volume [m] (the
codec's own bound, :data:`protocol.messages.MAX_COORD_M`)."""
MAX_RADIUS_M = 10.0
"""Largest safety radius or separation a receiver believes [m]: a scenario's r_min is at
most 10 m (the codec admits up to :data:`protocol.messages.MAX_RADIUS_M`, a planning radius
with its margin)."""
MAX_STAMP_SKEW_S = 60.0
"""How far a message's stamp may lie from the receiver's clock, either way [s] (hosts'
clocks are synchronised, e.g. by NTP, to far better than this)."""
MAX_COUNT = 2**40
"""Largest counter (periods, violations, drops) a message may carry."""
MAX_MS = 3_600_000.0
"""Longest duration in milliseconds a telemetry may report (an hour)."""
MAX_AGE_S = 86_400.0
"""Oldest plan age a telemetry may report [s] (a day)."""
MAX_RUN_S = 1e7
"""Longest simulation or run time a message may report [s] (about four months)."""
MAX_BATTERY_V = 100.0
"""Highest battery voltage a vehicle may report [V] (a 24-cell LiPo pack is full at 100.8 V
under no load; drones carry 1 to 14 cells)."""


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v.tolist()) + "]"


class Plausible:
    """The checks of one receiver.

    :param bounds_min: lower corner of the flight volume [m] (None: only :data:`WORLD_M`).
    :param bounds_max: upper corner [m].
    :param margin_m: how far outside the volume positions may be [m].
    :param clock: the receiver's wall clock [s].
    :param max_skew_s: how far stamps may lie from ``clock()`` [s].
    """

    def __init__(self, bounds_min: Any = None, bounds_max: Any = None,
                 margin_m: float = MARGIN_M, clock: Callable[[], float] = time.time,
                 max_skew_s: float = MAX_STAMP_SKEW_S) -> None:
        self.clock = clock
        self.max_skew_s = float(max_skew_s)
        self.margin_m = float(margin_m)
        self.set_volume(bounds_min, bounds_max)

    def set_volume(self, bounds_min: Any, bounds_max: Any) -> None:
        """Use this flight volume from now on (None: only :data:`WORLD_M`)."""
        if bounds_min is None or bounds_max is None:
            self.lo = np.full(3, -WORLD_M)
            self.hi = np.full(3, WORLD_M)
        else:
            self.lo = np.maximum(np.asarray(bounds_min, float) - self.margin_m, -WORLD_M)
            self.hi = np.minimum(np.asarray(bounds_max, float) + self.margin_m, WORLD_M)

    # ------------------------------------------------------------------ parts
    def positions(self, p: Any, what: str) -> str | None:
        """Why positions ``p`` [m] (``(3,)`` or ``(n, 3)``) are outside the volume, or None."""
        a = np.asarray(p, float).reshape(-1, 3)
        out = ~((a >= self.lo) & (a <= self.hi)).all(axis=1)
        if not out.any():
            return None
        k = int(np.argmax(out))
        return (f"{what} {_fmt(a[k])} m outside the flight volume {_fmt(self.lo)}.."
                f"{_fmt(self.hi)} m")

    @staticmethod
    def speeds(v: Any, what: str) -> str | None:
        """Why velocities ``v`` [m/s] exceed :data:`MAX_SPEED_MPS` on an axis, or None."""
        fastest = float(np.abs(np.asarray(v, float)).max(initial=0.0))
        if fastest > MAX_SPEED_MPS:
            return f"{what} {fastest:.3g} m/s over the {MAX_SPEED_MPS:g} m/s limit"
        return None

    def stamp(self, stamp_ns: int, what: str = "stamp") -> str | None:
        """Why a stamp [ns] lies too far from the receiver's clock, or None."""
        skew = from_ns(stamp_ns) - self.clock()
        if abs(skew) > self.max_skew_s:
            side = "ahead of" if skew > 0 else "behind"
            return (f"{what} {abs(skew):.3g} s {side} this clock (more than "
                    f"{self.max_skew_s:g} s)")
        return None

    @staticmethod
    def at_most(values: dict[str, float], limit: float) -> str | None:
        """Why one of ``values`` exceeds ``limit``, or None."""
        for name, v in values.items():
            if v > limit:
                return f"{name} {v:.6g} over {limit:.6g}"
        return None

    @staticmethod
    def battery(remaining: float | None, voltage_v: float | None) -> str | None:
        """Why a battery reading is not believed (the charge left outside [0, 1], the voltage
        outside [0, :data:`MAX_BATTERY_V`] V, either not finite), or None; None values are
        figures not reported, and pass."""
        if remaining is not None and not 0.0 <= remaining <= 1.0:  # NaN fails both
            return f"battery remaining {remaining:.4g} outside [0, 1]"
        if voltage_v is not None and not 0.0 <= voltage_v <= MAX_BATTERY_V:
            return f"battery voltage {voltage_v:.4g} V outside [0, {MAX_BATTERY_V:g}] V"
        return None

    # ------------------------------------------------------------------ messages
    def check(self, msg: Message) -> str | None:
        """Why ``msg`` is implausible (a sentence naming the field), or None."""
        why = self.stamp(msg.stamp_ns)
        if why is not None:
            return why
        if isinstance(msg, Plan):
            return self._plan(msg)
        if isinstance(msg, State):
            return (self.positions(msg.position_m, "position")
                    or self.speeds(msg.velocity_m_s, "velocity"))
        if isinstance(msg, Telemetry):
            return (self.positions(msg.goal_m, "goal")
                    or self.at_most({"qp_ms": msg.qp_ms, "step_ms": msg.step_ms}, MAX_MS)
                    or self.at_most({"slack_max": msg.slack_max}, WORLD_M)
                    or self.at_most({"oldest_plan_age_s": msg.oldest_plan_age_s}, MAX_AGE_S)
                    or self.at_most({"missed_periods": msg.missed_periods,
                                     "invalid_dropped": msg.invalid_dropped,
                                     "deadlocks": msg.deadlocks, "conflicts": msg.conflicts,
                                     "neighbours": msg.neighbours}, MAX_COUNT)
                    or self.battery(msg.battery_remaining, msg.battery_voltage_v))
        if isinstance(msg, Mission):
            return self._mission(msg)
        if isinstance(msg, Truth):
            return (self.positions(msg.positions_m, "position")
                    or self.speeds(msg.velocities_m_s, "velocity")
                    or self.at_most({"violations": msg.violations}, MAX_COUNT)
                    or self.at_most({"sim_time_s": msg.sim_time_s}, MAX_RUN_S)
                    or self.at_most({"min_distance_m": msg.min_distance_m}, NO_PAIR_M))
        if isinstance(msg, RunStatus):
            return (self.at_most({"alive": msg.alive, "expected": msg.expected,
                                  "arrived": msg.arrived}, MAX_COUNT)
                    or self.at_most({"elapsed_s": msg.elapsed_s}, MAX_RUN_S)
                    or self.at_most({"min_distance_m": msg.min_distance_m}, NO_PAIR_M))
        return None

    def _plan(self, msg: Plan) -> str | None:
        return (self.stamp(msg.t0_ns, "t0")
                or self.positions(msg.ctrl_pts_m, "control point")
                or self.at_most({"r_safe_m": msg.r_safe_m}, MAX_RADIUS_M)
                or self.at_most({"v_max_mps": msg.v_max_mps}, MAX_SPEED_MPS))

    def _mission(self, msg: Mission) -> str | None:
        return (self.positions(msg.goal_m, "goal")
                or self.positions(msg.start_m, "start")
                or self.at_most({"r_min_m": msg.r_min_m}, MAX_RADIUS_M)
                or self.positions(np.stack([msg.bounds_min_m, msg.bounds_max_m]),
                                  "bounds corner"))
