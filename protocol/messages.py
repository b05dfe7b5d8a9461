"""Wire messages of the swarm: frozen dataclasses that validate themselves.

Every message carries a header:

- ``sender``: id of the publishing process, ``[A-Za-z0-9_-]{1,32}``.
- ``seq``: per-sender, per-topic sequence number, ``0 <= seq < 2**63``.
- ``stamp_ns``: sender's clock (wall or virtual) when the message was made [ns],
  ``0 <= stamp_ns < 2**63``.

Validation runs in ``__post_init__``, for messages built locally and for messages decoded
by :mod:`protocol.codec` alike, and raises :class:`~protocol.errors.ProtocolError`:

- ints are ``int`` (``bool`` is *not* an int) and non-negative; floats are ``int`` or
  ``float`` (not ``bool``) and finite; strings are ``str`` within a length limit.
- arrays are converted to read-only C-contiguous float64 copies of the stated shape with
  only finite entries.
- numbers are bounded by meaning, not only by type: every world coordinate (positions,
  control points, goals, starts, flight volumes) within ``±MAX_COORD_M`` (10 km), speeds
  within ``MAX_SPEED_MPS`` (50 m/s), setpoint accelerations within ``MAX_ACCEL_M_S2``,
  radii and separations in ``(0, MAX_RADIUS_M]`` (20 m).

Messages compare equal field by field (arrays with :func:`numpy.array_equal`) and are not
hashable. Schema version on the wire: :data:`SCHEMA_VERSION`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np

from protocol.clock import to_ns
from protocol.errors import ProtocolError
from protocol.keys import ID_PATTERN

__all__ = [
    "MAX_ACCEL_M_S2",
    "MAX_AGENTS",
    "MAX_COORD_M",
    "MAX_CTRL_PTS",
    "MAX_DEGREE",
    "MAX_HORIZON_S",
    "MAX_RADIUS_M",
    "MAX_SPEED_MPS",
    "MESSAGE_TYPES",
    "MIN_CTRL_PTS",
    "MIN_HORIZON_S",
    "NO_PAIR_M",
    "SCHEMA_VERSION",
    "Command",
    "Control",
    "Message",
    "Mission",
    "Phase",
    "Plan",
    "PlanStatus",
    "RunStatus",
    "Setpoint",
    "State",
    "Telemetry",
    "Truth",
]

SCHEMA_VERSION = 5
"""The only wire schema version this code reads and writes. In version 2 Telemetry has
``deadlocks`` and a Plan's status may be ``escape``; in version 3 Truth has
``tracking_error_m`` and ``estimate_error_m``; in version 4 Telemetry has
``plans_received``, ``plans_used`` and ``messages``; in version 5 Telemetry has
``battery_remaining`` and ``battery_voltage_v``. An older process would drop these as invalid,
so mixed versions are refused by version, not field by field."""

MIN_CTRL_PTS = 4
MAX_CTRL_PTS = 32
MAX_DEGREE = 5
MAX_HORIZON_S = 60.0
MIN_HORIZON_S = 0.05
"""Shortest horizon [s] a plan may carry: split into at most MAX_CTRL_PTS - 1 pieces, each
piece lasts at least 1.6 ms, so its polynomial basis (powers of the time within the piece,
fitted by one linear solve) neither underflows nor divides by zero."""
MAX_AGENTS = 256
"""Largest swarm a :class:`Truth` message may describe (keeps it under 64 KiB)."""

MAX_COORD_M = 10_000.0
"""Largest magnitude [m] of any world coordinate a message may carry (positions, control
points, goals, starts, flight volumes): 10 km from the origin, far beyond any flight volume
here; a number such as 1e308 is refused by meaning, not only for being finite."""
MAX_SPEED_MPS = 50.0
"""Largest speed [m/s] a message may carry (a velocity's entries, a plan's speed bound)."""
MAX_ACCEL_M_S2 = 100.0
"""Largest acceleration feed-forward entry [m/s^2] of a setpoint."""
MAX_RADIUS_M = 20.0
"""Largest safety radius or separation [m] a plan or mission may carry (a scenario's r_min
is at most 10 m, a planning radius that plus a margin)."""

MAX_SHORT_STR = 64
MAX_TEXT_STR = 1024
NO_PAIR_M = 1e6
"""The distance [m] that :class:`Truth` and :class:`RunStatus` carry as their minimum
distance while fewer than two agents exist."""
_MAX_U63 = 2**63


class PlanStatus(StrEnum):
    """What a :class:`Plan` means for neighbours."""

    OK = "ok"
    """Nominal plan from the MPC."""
    FALLBACK = "fallback"
    """Solver failed; the agent is following a safe fallback (e.g. braking) plan."""
    BRAKE = "brake"
    """A constrained neighbour's plan is too old to plan around: braking to a stop."""
    HOLD = "hold"
    """Holding position on command."""
    ESCAPE = "escape"
    """Nominal plan made while resolving a deadlock (aiming beside its goal): neighbours
    holding at their goals close by make room."""
    LANDED = "landed"
    """On the ground; not an obstacle in the air."""
    LOST = "lost"
    """Agent lost its state estimate or vehicle link; neighbours should keep clear."""


class Command(StrEnum):
    """Swarm-wide commands carried by :class:`Control`."""

    START = "start"
    STOP = "stop"
    LAND = "land"
    HOLD = "hold"


class Phase(StrEnum):
    """Run phase reported by the coordinator in :class:`RunStatus`."""

    WAITING = "waiting"
    FLYING = "flying"
    DONE = "done"
    FAILED = "failed"


# --------------------------------------------------------------------------- coercers
# Each coercer takes (value, qualified field name) and returns the stored value or
# raises ProtocolError. They are the single source of truth for field types.

Coercer = Callable[[Any, str], Any]


def _int(value: Any, name: str) -> int:
    if type(value) is not int:
        if isinstance(value, np.integer):
            value = int(value)
        else:
            raise ProtocolError(f"{name}: expected int, got {type(value).__name__}")
    if not 0 <= value < _MAX_U63:
        raise ProtocolError(f"{name}: {value} out of range [0, 2**63)")
    return value


def _float(value: Any, name: str) -> float:
    tp = type(value)
    if tp is not float:
        if (
            tp is bool
            or isinstance(value, np.bool_)
            or not isinstance(value, int | float | np.integer | np.floating)
        ):
            raise ProtocolError(f"{name}: expected float, got {tp.__name__}")
        value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(f"{name}: non-finite number {value}")
    return value


def _optional(coerce: Coercer) -> Coercer:
    """``coerce``, or None (msgpack nil): a figure the sender does not have."""

    def coerce_or_none(value: Any, name: str) -> Any:
        return None if value is None else coerce(value, name)

    return coerce_or_none


def _bool(value: Any, name: str) -> bool:
    if type(value) is not bool:
        if isinstance(value, np.bool_):
            return bool(value)
        raise ProtocolError(f"{name}: expected bool, got {type(value).__name__}")
    return value


def _str_max(limit: int) -> Coercer:
    def coerce(value: Any, name: str) -> str:
        if not isinstance(value, str):
            raise ProtocolError(f"{name}: expected str, got {type(value).__name__}")
        if len(value) > limit:
            raise ProtocolError(f"{name}: string longer than {limit} characters")
        return str(value)

    return coerce


def _id(value: Any, name: str) -> str:
    if not isinstance(value, str) or ID_PATTERN.fullmatch(value) is None:
        raise ProtocolError(f"{name}: invalid id {value!r}: must match [A-Za-z0-9_-]{{1,32}}")
    return str(value)


def _id_or_empty(value: Any, name: str) -> str:
    if isinstance(value, str) and value == "":
        return ""
    return _id(value, name)


def _enum(enum: type[StrEnum]) -> Coercer:
    allowed = ", ".join(repr(m.value) for m in enum)

    def coerce(value: Any, name: str) -> StrEnum:
        if type(value) is enum:  # a member already (a message built locally)
            return value
        if not isinstance(value, str):
            raise ProtocolError(f"{name}: expected str, got {type(value).__name__}")
        try:
            return enum(value)
        except ValueError:
            raise ProtocolError(f"{name}: {value!r} is not one of {allowed}") from None

    return coerce


def _list_of(item: Coercer, max_len: int) -> Coercer:
    def coerce(value: Any, name: str) -> tuple[Any, ...]:
        if not isinstance(value, list | tuple):
            raise ProtocolError(f"{name}: expected list, got {type(value).__name__}")
        if len(value) > max_len:
            raise ProtocolError(f"{name}: more than {max_len} items")
        return tuple(item(v, f"{name}[{i}]") for i, v in enumerate(value))

    return coerce


class _ArraySpec:
    """Coercer for float arrays of shape ``(3,)`` or ``(n, 3)`` with ``lo <= n <= hi`` whose
    entries are finite and, with ``limit``, at most ``limit`` in magnitude."""

    def __init__(self, rows: tuple[int, int] | None, limit: float | None = None) -> None:
        self.rows = rows
        self.limit = limit
        self.text = "(3,)" if rows is None else f"(n, 3) with {rows[0]} <= n <= {rows[1]}"

    def __call__(self, value: Any, name: str) -> np.ndarray:
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "fiu":
                raise ProtocolError(f"{name}: expected a float array, got dtype {value.dtype}")
            arr = np.array(value, dtype=np.float64, order="C")
        else:
            try:
                arr = np.array(value, dtype=np.float64, order="C")
            except (TypeError, ValueError, OverflowError) as exc:
                raise ProtocolError(f"{name}: not a numeric array ({exc})") from None
        shape = arr.shape
        if self.rows is None:
            ok = shape == (3,)
        else:
            ok = len(shape) == 2 and shape[1] == 3 and self.rows[0] <= shape[0] <= self.rows[1]
        if not ok:
            raise ProtocolError(f"{name}: expected shape {self.text}, got {shape}")
        # one reduction for both checks where there is a limit: NaN and inf fail it too
        if self.limit is None or not arr.size:
            if not np.isfinite(arr).all():
                raise ProtocolError(f"{name}: non-finite entries")
        elif not float(np.abs(arr).max()) <= self.limit:
            if not np.isfinite(arr).all():
                raise ProtocolError(f"{name}: non-finite entries")
            raise ProtocolError(f"{name}: entry of magnitude {float(np.abs(arr).max()):.3g} "
                                f"over {self.limit:g}")
        arr.flags.writeable = False
        return arr


_POS3 = _ArraySpec(None, MAX_COORD_M)
_VEL3 = _ArraySpec(None, MAX_SPEED_MPS)
_ACC3 = _ArraySpec(None, MAX_ACCEL_M_S2)
_SHORT = _str_max(MAX_SHORT_STR)
_TEXT = _str_max(MAX_TEXT_STR)


# --------------------------------------------------------------------------- base class


@dataclass(frozen=True, eq=False, kw_only=True)
class Message:
    """Header fields shared by every wire message.

    :ivar sender: id of the publishing process, ``[A-Za-z0-9_-]{1,32}``.
    :ivar seq: sequence number, per sender and topic, ``>= 0``.
    :ivar stamp_ns: sender's clock when the message was made [ns], ``>= 0``.
    """

    sender: str
    seq: int
    stamp_ns: int

    _SPEC: ClassVar[dict[str, Coercer]] = {"sender": _id, "seq": _int, "stamp_ns": _int}
    _CHECKS: ClassVar[tuple[tuple[str, Coercer, str], ...]] = ()
    ARRAY_FIELDS: ClassVar[frozenset[str]] = frozenset()
    """Names of the fields that hold numpy arrays (sent as ``{"shape", "data"}``)."""
    FIELD_NAMES: ClassVar[tuple[str, ...]] = ("sender", "seq", "stamp_ns")
    """All field names in declaration order (header first)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        spec = {**Message._SPEC, **cls.__dict__.get("_FIELDS", {})}
        cls._SPEC = spec
        cls._CHECKS = tuple((k, c, f"{cls.__name__}.{k}") for k, c in spec.items())
        cls.ARRAY_FIELDS = frozenset(k for k, c in spec.items() if isinstance(c, _ArraySpec))

    def __post_init__(self) -> None:
        setter = object.__setattr__
        for name, coerce, qualname in self._CHECKS:
            setter(self, name, coerce(getattr(self, name), qualname))
        self._check()

    def _check(self) -> None:
        """Cross-field checks; override in subclasses."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name in self.FIELD_NAMES:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _finish(cls: type[Message]) -> type[Message]:
    """Record declaration order and check the coercer table matches the dataclass fields."""
    names = tuple(f.name for f in fields(cls))
    if set(names) != set(cls._SPEC):
        raise TypeError(f"{cls.__name__}: coercers {sorted(cls._SPEC)} != fields {names}")
    cls.FIELD_NAMES = names
    return cls


def _within(value: float, hi: float, name: str) -> None:
    """0 < value <= hi."""
    if not 0.0 < value <= hi:
        raise ProtocolError(f"{name}: {value} outside (0, {hi:g}]")


def _non_negative(value: float, name: str) -> None:
    if value < 0.0:
        raise ProtocolError(f"{name}: must be >= 0, got {value}")


# --------------------------------------------------------------------------- messages


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Plan(Message):
    """A clamped B-spline trajectory an agent commits to; neighbours plan around it.

    :ivar ctrl_pts_m: control points [m; world frame], shape ``(n_ctrl, 3)``,
        ``4 <= n_ctrl <= 32``, ``n_ctrl > degree``, every entry within ``±MAX_COORD_M``.
    :ivar t0_ns: plan start time on the sender's clock [ns].
    :ivar horizon_s: duration T covered by the spline [s], ``0.05 <= T <= 60``
        (``MIN_HORIZON_S``, ``MAX_HORIZON_S``).
    :ivar degree: spline degree, ``1..5``.
    :ivar r_safe_m: safety radius the agent plans with [m], in ``(0, 20]``.
    :ivar v_max_mps: speed limit [m/s], in ``(0, 50]``; neighbours grow the uncertainty
        of a stale plan by ``v_max_mps * age``.
    :ivar status: :class:`PlanStatus`.
    """

    ctrl_pts_m: np.ndarray
    t0_ns: int
    horizon_s: float
    degree: int
    r_safe_m: float
    v_max_mps: float
    status: PlanStatus

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "ctrl_pts_m": _ArraySpec((MIN_CTRL_PTS, MAX_CTRL_PTS), MAX_COORD_M),
        "t0_ns": _int,
        "horizon_s": _float,
        "degree": _int,
        "r_safe_m": _float,
        "v_max_mps": _float,
        "status": _enum(PlanStatus),
    }

    def _check(self) -> None:
        if not MIN_HORIZON_S <= self.horizon_s <= MAX_HORIZON_S:
            raise ProtocolError(f"Plan.horizon_s: {self.horizon_s} outside "
                                f"[{MIN_HORIZON_S:g}, {MAX_HORIZON_S:g}]")
        if not 1 <= self.degree <= MAX_DEGREE:
            raise ProtocolError(f"Plan.degree: {self.degree} outside 1..{MAX_DEGREE}")
        if self.ctrl_pts_m.shape[0] <= self.degree:
            raise ProtocolError(
                f"Plan.ctrl_pts_m: {self.ctrl_pts_m.shape[0]} control points are too few "
                f"for degree {self.degree}"
            )
        _within(self.r_safe_m, MAX_RADIUS_M, "Plan.r_safe_m")
        _within(self.v_max_mps, MAX_SPEED_MPS, "Plan.v_max_mps")

    @property
    def n_ctrl(self) -> int:
        """Number of control points."""
        return int(self.ctrl_pts_m.shape[0])

    @property
    def t_end_ns(self) -> int:
        """End of the plan on the sender's clock [ns]."""
        return self.t0_ns + to_ns(self.horizon_s)


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class State(Message):
    """Measured vehicle state.

    :ivar position_m: position [m; world frame], shape ``(3,)``.
    :ivar velocity_m_s: velocity [m/s; world frame], shape ``(3,)``.
    :ivar failsafe: True if the vehicle (or sim) has taken over from the planner.
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    failsafe: bool

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "position_m": _POS3,
        "velocity_m_s": _VEL3,
        "failsafe": _bool,
    }


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Setpoint(Message):
    """Reference the agent sends to its vehicle.

    :ivar position_m: position [m; world frame], shape ``(3,)``.
    :ivar velocity_m_s: velocity feed-forward [m/s; world frame], shape ``(3,)``.
    :ivar accel_m_s2: acceleration feed-forward [m/s²; world frame], shape ``(3,)``.
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    accel_m_s2: np.ndarray

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "position_m": _POS3,
        "velocity_m_s": _VEL3,
        "accel_m_s2": _ACC3,
    }


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Telemetry(Message):
    """Planner health of one agent, one per planning period.

    :ivar qp_ms: QP solve time [ms], ``>= 0``.
    :ivar step_ms: whole planning step time [ms], ``>= 0``.
    :ivar status: free-form short status (≤ 64 chars), normally a :class:`PlanStatus` value.
    :ivar slack_max: largest constraint slack of the last solve [m], ``>= 0``.
    :ivar conflicts: neighbours whose safety constraint was active, ``>= 0``.
    :ivar neighbours: neighbours with a usable plan, ``>= 0``.
    :ivar oldest_plan_age_s: age of the oldest neighbour plan in use [s], ``>= 0``.
    :ivar missed_periods: planning deadlines missed so far, ``>= 0``.
    :ivar invalid_dropped: received messages dropped as invalid so far, ``>= 0``.
    :ivar arrived: True once within tolerance of the goal.
    :ivar goal_m: current goal [m; world frame], shape ``(3,)``.
    :ivar blocked_by: id of the neighbour blocking progress, or ``""``.
    :ivar deadlocks: stalls the planner detected so far (each starts a deadlock escape),
        ``>= 0``.
    :ivar plans_received: neighbours' plans received so far (every path, kept or not),
        ``>= 0``.
    :ivar plans_used: neighbours predicted for the planner so far (those in reach, and
        fixed obstacles), summed over periods, ``>= 0``.
    :ivar messages: messages taken from the network so far (plans or plan batches,
        missions, datagrams), ``>= 0``.
    :ivar battery_remaining: charge left in the vehicle's battery, a fraction (1.0: full),
        or None: the vehicle reports no battery (the sim's plant) or none yet.
    :ivar battery_voltage_v: the battery's voltage [V], or None (as above).
    """

    qp_ms: float
    step_ms: float
    status: str
    slack_max: float
    conflicts: int
    neighbours: int
    oldest_plan_age_s: float
    missed_periods: int
    invalid_dropped: int
    arrived: bool
    goal_m: np.ndarray
    blocked_by: str
    deadlocks: int = 0
    plans_received: int = 0
    plans_used: int = 0
    messages: int = 0
    battery_remaining: float | None = None
    battery_voltage_v: float | None = None

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "qp_ms": _float,
        "step_ms": _float,
        "status": _SHORT,
        "slack_max": _float,
        "conflicts": _int,
        "neighbours": _int,
        "oldest_plan_age_s": _float,
        "missed_periods": _int,
        "invalid_dropped": _int,
        "arrived": _bool,
        "goal_m": _POS3,
        "blocked_by": _id_or_empty,
        "deadlocks": _int,
        "plans_received": _int,
        "plans_used": _int,
        "messages": _int,
        "battery_remaining": _optional(_float),
        "battery_voltage_v": _optional(_float),
    }

    def _check(self) -> None:
        for name in ("qp_ms", "step_ms", "slack_max", "oldest_plan_age_s"):
            _non_negative(getattr(self, name), f"Telemetry.{name}")


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Mission(Message):
    """Mission the coordinator assigns to one agent (the agent id is in the key).

    :ivar goal_m: goal position [m; world frame], shape ``(3,)``.
    :ivar start_m: start position [m; world frame], shape ``(3,)``.
    :ivar r_min_m: minimum centre-to-centre separation to keep [m], in ``(0, 20]``.
    :ivar bounds_min_m: lower corner of the flight volume [m; world frame], shape ``(3,)``.
    :ivar bounds_max_m: upper corner [m; world frame], shape ``(3,)``, ``> bounds_min_m``.
    """

    goal_m: np.ndarray
    start_m: np.ndarray
    r_min_m: float
    bounds_min_m: np.ndarray
    bounds_max_m: np.ndarray

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "goal_m": _POS3,
        "start_m": _POS3,
        "r_min_m": _float,
        "bounds_min_m": _POS3,
        "bounds_max_m": _POS3,
    }

    def _check(self) -> None:
        _within(self.r_min_m, MAX_RADIUS_M, "Mission.r_min_m")
        if not (self.bounds_min_m < self.bounds_max_m).all():
            raise ProtocolError("Mission.bounds_min_m: must be < bounds_max_m on every axis")


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Control(Message):
    """Swarm-wide command from the coordinator.

    :ivar command: :class:`Command` (``"start"``, ``"stop"``, ``"land"``, ``"hold"``).
    """

    command: Command

    _FIELDS: ClassVar[dict[str, Coercer]] = {"command": _enum(Command)}


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class Truth(Message):
    """Ground truth of the simulator, for monitors and the dashboard (never for planning).

    Row ``i`` of every array and item ``i`` of every list describe agent ``ids[i]``;
    ``0 <= n <= 256``.

    :ivar positions_m: positions [m; world frame], shape ``(n, 3)``.
    :ivar velocities_m_s: velocities [m/s; world frame], shape ``(n, 3)``.
    :ivar ids: agent ids, unique, length ``n``.
    :ivar min_distance_m: smallest centre-to-centre distance seen so far [m], ``>= 0``
        (a large finite sentinel such as ``1e6`` while fewer than two agents exist).
    :ivar violations: separation violations counted so far, ``>= 0``.
    :ivar failsafe: per-agent failsafe flags, length ``n``.
    :ivar sim_time_s: simulation time [s], ``>= 0``.
    :ivar tracking_error_m: per agent, p50, p99 and max [m] so far of its true position's
        distance from the setpoint it tracks, shape ``(n, 3)``, or ``(0, 3)``: none.
    :ivar estimate_error_m: the same of its reported estimate's distance from the truth.
    """

    positions_m: np.ndarray
    velocities_m_s: np.ndarray
    ids: tuple[str, ...]
    min_distance_m: float
    violations: int
    failsafe: tuple[bool, ...]
    sim_time_s: float
    tracking_error_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    estimate_error_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "positions_m": _ArraySpec((0, MAX_AGENTS)),
        "velocities_m_s": _ArraySpec((0, MAX_AGENTS)),
        "ids": _list_of(_id, MAX_AGENTS),
        "min_distance_m": _float,
        "violations": _int,
        "failsafe": _list_of(_bool, MAX_AGENTS),
        "sim_time_s": _float,
        "tracking_error_m": _ArraySpec((0, MAX_AGENTS)),
        "estimate_error_m": _ArraySpec((0, MAX_AGENTS)),
    }

    def _check(self) -> None:
        n = len(self.ids)
        if len(set(self.ids)) != n:
            raise ProtocolError("Truth.ids: duplicate ids")
        for name in ("positions_m", "velocities_m_s", "failsafe"):
            if len(getattr(self, name)) != n:
                raise ProtocolError(f"Truth.{name}: length differs from len(ids) = {n}")
        for name in ("tracking_error_m", "estimate_error_m"):
            arr = getattr(self, name)
            if len(arr) not in (0, n):
                raise ProtocolError(f"Truth.{name}: {len(arr)} rows, expected 0 or {n}")
            if (arr < 0).any():
                raise ProtocolError(f"Truth.{name}: negative entries")
        _non_negative(self.min_distance_m, "Truth.min_distance_m")
        _non_negative(self.sim_time_s, "Truth.sim_time_s")


@_finish
@dataclass(frozen=True, eq=False, kw_only=True)
class RunStatus(Message):
    """Run status published by the coordinator.

    :ivar phase: :class:`Phase` (``"waiting"``, ``"flying"``, ``"done"``, ``"failed"``).
    :ivar alive: agents with a liveliness token, ``>= 0``.
    :ivar expected: agents the scenario needs, ``>= 0``.
    :ivar arrived: agents that reported arrival, ``>= 0``.
    :ivar min_distance_m: smallest separation seen so far [m], ``>= 0``.
    :ivar elapsed_s: time since the start command [s], ``>= 0``.
    :ivar message: human-readable detail (≤ 1024 chars), may be empty.
    """

    phase: Phase
    alive: int
    expected: int
    arrived: int
    min_distance_m: float
    elapsed_s: float
    message: str

    _FIELDS: ClassVar[dict[str, Coercer]] = {
        "phase": _enum(Phase),
        "alive": _int,
        "expected": _int,
        "arrived": _int,
        "min_distance_m": _float,
        "elapsed_s": _float,
        "message": _TEXT,
    }

    def _check(self) -> None:
        _non_negative(self.min_distance_m, "RunStatus.min_distance_m")
        _non_negative(self.elapsed_s, "RunStatus.elapsed_s")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (Plan, State, Setpoint, Telemetry, Mission, Control, Truth, RunStatus)
}
"""Wire ``type`` tag -> message class."""
