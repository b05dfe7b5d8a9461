"""msgpack codec for :mod:`protocol.messages`, plus drop accounting.

Wire form of a message: a msgpack map with string keys::

    {"v": 4, "type": "Plan", "sender": "a1", "seq": 7, "stamp_ns": ...,
     "ctrl_pts_m": {"shape": [8, 3], "data": [x0, y0, z0, x1, ...]}, ...}

- ``"v"`` is the schema version (:data:`~protocol.messages.SCHEMA_VERSION`), ``"type"``
  the class name. Every field of the class is present, nothing else is.
- Arrays travel as ``{"shape": [...], "data": [...]}`` with ``data`` the row-major flat
  list of float64 numbers.
- Payloads are at most :data:`MAX_PAYLOAD_BYTES` (64 KiB); larger ones are refused
  before unpacking.

:func:`decode` raises :class:`~protocol.errors.ProtocolError` for anything wrong and
never anything else; receivers drop such messages and count them in a
:class:`DropCounter`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np

from protocol.errors import ProtocolError
from protocol.keys import parse_key
from protocol.messages import (
    _MAX_U63,
    MAX_COORD_M,
    MAX_CTRL_PTS,
    MAX_DEGREE,
    MAX_HORIZON_S,
    MAX_RADIUS_M,
    MAX_SPEED_MPS,
    MESSAGE_TYPES,
    MIN_CTRL_PTS,
    MIN_HORIZON_S,
    SCHEMA_VERSION,
    Message,
    Plan,
    PlanStatus,
)
from protocol.ratelimit import RateLimit

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "DropCounter",
    "check_sender",
    "decode",
    "decode_from_key",
    "encode",
    "payload_bytes",
]

MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest payload :func:`encode` produces and :func:`decode` accepts [bytes]."""

_MAX_ARRAY_ITEMS = 4096
_UNPACK_LIMITS: dict[str, Any] = {
    "raw": False,
    "strict_map_key": True,
    "use_list": True,
    "max_bin_len": 0,
    "max_ext_len": 0,
    "max_str_len": 4096,
    "max_array_len": _MAX_ARRAY_ITEMS,
    "max_map_len": 64,
}

M = TypeVar("M", bound=Message)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- encode


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes.

    :raises ProtocolError: ``msg`` is not a protocol message, or the result is larger
        than :data:`MAX_PAYLOAD_BYTES`.
    """
    cls = type(msg)
    if MESSAGE_TYPES.get(cls.__name__) is not cls:
        raise ProtocolError(f"cannot encode {cls.__name__}: not a protocol message")
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": cls.__name__}
    arrays = cls.ARRAY_FIELDS
    for name in cls.FIELD_NAMES:
        value = getattr(msg, name)
        if name in arrays:
            out[name] = {"shape": list(value.shape), "data": value.ravel().tolist()}
        elif isinstance(value, tuple):
            out[name] = [str(v) if isinstance(v, str) else v for v in value]
        elif isinstance(value, str):
            out[name] = str(value)
        else:
            out[name] = value
    payload: bytes = msgpack.packb(out, use_bin_type=True)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            f"encoded {cls.__name__} is {len(payload)} bytes, over the "
            f"{MAX_PAYLOAD_BYTES}-byte limit"
        )
    return payload


def encode_states(senders: list[str], seq: int, stamp_ns: int, positions: np.ndarray,
                  velocities: np.ndarray, failsafe: np.ndarray) -> list[bytes]:
    """``encode(State(...))`` for many drones at once, without building (and re-checking)
    ``State`` objects: the sim's 50 Hz hot path. ``senders`` must be valid ids; positions
    and velocities (n, 3) and failsafe (n,) are converted here. The bytes are the same as
    :func:`encode` gives (tested). Non-finite rows raise :class:`ProtocolError`."""
    pos = np.asarray(positions, dtype=np.float64)
    vel = np.asarray(velocities, dtype=np.float64)
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        raise ProtocolError("State: non-finite position or velocity")
    pack = msgpack.packb
    out = []
    for sender, p, v, fs in zip(senders, pos.tolist(), vel.tolist(), failsafe.tolist(),
                                strict=True):
        out.append(pack({"v": SCHEMA_VERSION, "type": "State", "sender": sender, "seq": seq,
                         "stamp_ns": stamp_ns, "position_m": {"shape": [3], "data": p},
                         "velocity_m_s": {"shape": [3], "data": v}, "failsafe": bool(fs)},
                        use_bin_type=True))
    return out


# --------------------------------------------------------------------------- decode


def _array_from_wire(value: Any, name: str) -> np.ndarray:
    if type(value) is not dict or len(value) != 2 or "shape" not in value or "data" not in value:
        raise ProtocolError(f"{name}: array must be a map with exactly 'shape' and 'data'")
    shape, data = value["shape"], value["data"]
    if type(shape) is not list or not 1 <= len(shape) <= 2:
        raise ProtocolError(f"{name}: shape must be a list of 1 or 2 ints")
    count = 1
    for dim in shape:
        if type(dim) is not int or not 0 <= dim <= _MAX_ARRAY_ITEMS:
            raise ProtocolError(f"{name}: bad shape {shape!r}")
        count *= dim
    if type(data) is not list or len(data) != count:
        raise ProtocolError(f"{name}: data must be a list of {count} numbers for shape {shape}")
    for x in data:
        tp = type(x)
        if tp is not float and tp is not int:
            raise ProtocolError(f"{name}: array entries must be numbers, got {tp.__name__}")
    try:
        return np.array(data, dtype=np.float64).reshape(shape)
    except OverflowError:
        raise ProtocolError(f"{name}: number out of float64 range") from None


def payload_bytes(payload: Any) -> bytes:
    """``payload`` (bytes-like or a ``zenoh.ZBytes``) as bytes; ProtocolError otherwise."""
    if isinstance(payload, bytes | bytearray | memoryview):
        return payload  # type: ignore[return-value]
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        data = to_bytes()
        if isinstance(data, bytes | bytearray):
            return bytes(data)
    raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}")


def decode(payload: Any, expected_type: type[M] | None = None) -> M | Message:
    """Parse and validate one wire message.

    :param payload: ``bytes``-like, or a ``zenoh.ZBytes``.
    :param expected_type: if given, the message must be of exactly this class.
    :returns: a validated, immutable message.
    :raises ProtocolError: oversized payload, not msgpack, missing or unsupported schema
        version, unknown or unexpected type, missing or extra fields, wrong field types,
        non-finite numbers, wrong array shapes, invalid ids.
    """
    data = payload_bytes(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            f"payload of {len(data)} bytes exceeds the {MAX_PAYLOAD_BYTES}-byte limit"
        )
    try:
        obj = msgpack.unpackb(data, **_UNPACK_LIMITS)
    except Exception as exc:  # msgpack raises a zoo of types: ValueError, ExtraData, ...
        raise ProtocolError(f"not a valid msgpack payload ({type(exc).__name__}: {exc})") from None
    if type(obj) is not dict:
        raise ProtocolError(f"message must be a msgpack map, got {type(obj).__name__}")
    version = obj.get("v")
    if version is None:
        raise ProtocolError("missing schema version 'v'")
    if version != SCHEMA_VERSION or type(version) is not int:
        raise ProtocolError(f"unsupported schema version {version!r} (only {SCHEMA_VERSION})")
    tag = obj.get("type")
    cls = MESSAGE_TYPES.get(tag) if type(tag) is str else None
    if cls is None:
        raise ProtocolError(f"unknown message type {tag!r}")
    if expected_type is not None and cls is not expected_type:
        raise ProtocolError(f"expected {expected_type.__name__}, got {tag}")
    names = cls.FIELD_NAMES
    try:
        if len(obj) != len(names) + 2:
            raise KeyError
        kwargs = {n: obj[n] for n in names}
    except KeyError:
        present = set(obj) - {"v", "type"}
        missing = sorted(set(names) - present)
        extra = sorted(present - set(names))
        parts = []
        if missing:
            parts.append(f"missing fields {missing}")
        if extra:
            parts.append(f"unexpected fields {extra}")
        raise ProtocolError(f"{tag}: {'; '.join(parts)}") from None
    for name in cls.ARRAY_FIELDS:
        kwargs[name] = _array_from_wire(kwargs[name], f"{tag}.{name}")
    try:
        return cls(**kwargs)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # defensive: coercers should catch all
        raise ProtocolError(f"{tag}: invalid field ({exc})") from None


# --------------------------------------------------------------------------- key checks


def check_sender(key: object, msg: Message) -> None:
    """Reject spoofed per-agent messages.

    :param key: received key, of the form ``swarm/<s>/agent/<id>/<topic>``.
    :param msg: the decoded message.
    :raises ProtocolError: the key is not a per-agent key, or ``msg.sender`` differs from
        the agent id in the key.
    """
    parsed = parse_key(key)
    if parsed.kind != "agent" or parsed.agent_id is None:
        raise ProtocolError(f"key {str(key)!r} is not a per-agent key")
    if msg.sender != parsed.agent_id:
        raise ProtocolError(
            f"sender {msg.sender!r} does not match agent id {parsed.agent_id!r} of key "
            f"{str(key)!r} (spoofed?)"
        )


_TOPIC_TYPES: dict[str, str] = {
    "plan": "Plan",
    "state": "State",
    "setpoint": "Setpoint",
    "trajectory": "Plan",
    "telemetry": "Telemetry",
    "mission": "Mission",
    "control": "Control",
    "truth": "Truth",
    "status": "RunStatus",
}


def decode_from_key(
    key: object,
    payload: Any,
    expected_type: type[M] | None = None,
    swarm: str | None = None,
) -> M | Message:
    """Decode a received sample and check it against the key it arrived on.

    - the key must be a known swarm key (of ``swarm`` if given);
    - the message type must be the one the key carries (``agent/<id>/plan`` -> ``Plan``,
      ``status`` -> ``RunStatus``...), and ``expected_type`` if given;
    - on per-agent keys the sender must be the agent in the key (:func:`check_sender`).

    :raises ProtocolError: any of the above fails, or :func:`decode` fails.
    """
    if expected_type is None or expected_type is Plan:
        plan = _fast_plan(key, payload, swarm)
        if plan is not None:
            return plan  # type: ignore[return-value]
    return _decode_from_key_full(key, payload, expected_type, swarm)


def _decode_from_key_full(key: object, payload: Any, expected_type: type[M] | None,
                          swarm: str | None) -> M | Message:
    parsed = parse_key(key)
    if swarm is not None and parsed.swarm != swarm:
        raise ProtocolError(f"key {str(key)!r} is not in swarm {swarm!r}")
    topic = parsed.topic if parsed.kind == "agent" else parsed.kind
    type_name = _TOPIC_TYPES.get(topic or "")
    if type_name is None:
        raise ProtocolError(f"key {str(key)!r} carries no protocol message")
    key_type = MESSAGE_TYPES[type_name]
    if expected_type is not None and expected_type is not key_type:
        raise ProtocolError(f"key {str(key)!r} carries {type_name}, not {expected_type.__name__}")
    msg = decode(payload, key_type)
    if parsed.kind == "agent":
        check_sender(key, msg)
    return msg


# --------------------------------------------------------------------------- plans, fast


_PLAN_STATUS = {m.value: m for m in PlanStatus}
_PLAN_FIELDS = len(Plan.FIELD_NAMES) + 2  # the fields, "v" and "type"
_FLOAT_ONLY = {float}


def _fast_plan(key: object, payload: Any, swarm: str | None) -> Plan | None:
    """The fast path of :func:`decode_from_key` for plans (and trajectories), the hottest
    message: every agent decodes every other agent's plan each period, which at 64 agents
    cost more than its own planning (about 20 us a plan; this path takes about a third).

    It returns only a plan it has checked field by field exactly as the message class would
    (ints are ints in [0, 2**63), floats are finite floats in their ranges, the control
    points an (n, 3) float array with 4 <= n <= 32 and n > degree and entries within
    ±MAX_COORD_M, the sender the id in the
    key, every field present and no other) and builds the same immutable :class:`Plan`;
    anything else, valid or not, gives None and goes the full way, which accepts or rejects
    it with its message. Tested to agree with the full way on valid and fuzzed payloads."""
    try:
        parsed = parse_key(key)
    except ProtocolError:
        return None
    if (parsed.kind != "agent" or parsed.topic not in ("plan", "trajectory")
            or (swarm is not None and parsed.swarm != swarm)):
        return None
    try:
        data = payload_bytes(payload)
    except ProtocolError:
        return None
    if len(data) > MAX_PAYLOAD_BYTES:
        return None
    try:
        obj = msgpack.unpackb(data, **_UNPACK_LIMITS)
    except Exception:  # msgpack's zoo of errors: the full path words the message
        return None
    if (type(obj) is not dict or len(obj) != _PLAN_FIELDS or obj.get("type") != "Plan"
            or obj.get("sender") != parsed.agent_id):
        return None
    try:
        v, seq, stamp, t0, degree = (obj["v"], obj["seq"], obj["stamp_ns"], obj["t0_ns"],
                                     obj["degree"])
        horizon, r_safe, v_max = obj["horizon_s"], obj["r_safe_m"], obj["v_max_mps"]
        status = _PLAN_STATUS.get(obj["status"])  # type: ignore[call-overload]
        ctrl = obj["ctrl_pts_m"]
    except (KeyError, TypeError):
        return None
    if (type(v) is not int or v != SCHEMA_VERSION or status is None
            or type(seq) is not int or type(stamp) is not int or type(t0) is not int
            or type(degree) is not int or not (0 <= seq < _MAX_U63 and 0 <= stamp < _MAX_U63
                                               and 0 <= t0 < _MAX_U63 and 1 <= degree <= MAX_DEGREE)
            or type(horizon) is not float or type(r_safe) is not float
            or type(v_max) is not float
            or not (MIN_HORIZON_S <= horizon <= MAX_HORIZON_S and 0.0 < r_safe <= MAX_RADIUS_M
                    and 0.0 < v_max <= MAX_SPEED_MPS)):
        return None
    if type(ctrl) is not dict or len(ctrl) != 2:
        return None
    shape, flat = ctrl.get("shape"), ctrl.get("data")
    if (type(shape) is not list or len(shape) != 2 or type(flat) is not list
            or shape[1] != 3 or type(shape[0]) is not int or type(shape[1]) is not int):
        return None
    n = shape[0]
    if not (MIN_CTRL_PTS <= n <= MAX_CTRL_PTS and n > degree) or len(flat) != 3 * n:
        return None
    if set(map(type, flat)) != _FLOAT_ONLY:
        return None
    if not math.isfinite(sum(flat)):  # a nan or inf entry (or an overflow: the full way)
        return None
    if max(flat) > MAX_COORD_M or min(flat) < -MAX_COORD_M:  # finite now: no NaN to fool max
        return None
    arr = np.array(flat, dtype=np.float64).reshape(n, 3)
    arr.flags.writeable = False
    msg = object.__new__(Plan)
    msg.__dict__.update(sender=parsed.agent_id, seq=seq, stamp_ns=stamp, ctrl_pts_m=arr,
                        t0_ns=t0, horizon_s=horizon, degree=degree, r_safe_m=r_safe,
                        v_max_mps=v_max, status=status)  # what a frozen dataclass holds
    return msg


# --------------------------------------------------------------------------- drops


def drop_reason(exc: ProtocolError) -> str:
    """``"spoofed"`` for a sender/key mismatch, else ``"invalid"``."""
    return "spoofed" if "spoofed" in str(exc) else "invalid"


def decode_sample(
    sample: Any, expected_type: type[M] | None, swarm: str | None, drops: DropCounter
) -> M | Message | None:
    """Decode a received Zenoh sample with :func:`decode_from_key`; a rejected one is counted
    in ``drops`` (reason ``spoofed`` or ``invalid``, rate-limited log) and gives None. Never
    raises: this is what every subscriber callback calls."""
    try:
        return decode_from_key(str(sample.key_expr), sample.payload, expected_type, swarm)
    except ProtocolError as exc:
        drops.drop(drop_reason(exc), str(exc))
        return None


class SampleDecoder:
    """:func:`decode_sample` bound to one receiver's swarm id and drop counter: what every
    subscriber callback of a service calls (``decode(sample, Plan)``; ``expected`` None
    takes any message type)."""

    def __init__(self, swarm: str | None, drops: DropCounter) -> None:
        self.swarm = swarm
        self.drops = drops

    def __call__(self, sample: Any, expected: type[M] | None = None) -> Any:
        return decode_sample(sample, expected, self.swarm, self.drops)


class DropCounter:
    """Thread-safe count of dropped messages by reason, with rate-limited logging.

    Zenoh calls subscriber callbacks on its own threads; every callback that rejects a
    message calls :meth:`drop`. At most one log line per reason is written every
    ``log_interval_s`` seconds; it reports how many drops happened since the last line.

    :param name: prefix of the log lines (e.g. the agent id).
    :param log_interval_s: minimum time between two log lines for one reason [s].
    :param logger: where to log (warning level).
    :param clock: monotonic clock [s]; injectable for tests.
    """

    def __init__(
        self,
        name: str = "",
        log_interval_s: float = 5.0,
        logger: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._name = name
        self._log = logger if logger is not None else log
        self._lines = RateLimit(log_interval_s, 1, clock)
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def drop(self, reason: str, detail: str = "") -> None:
        """Count one dropped message; maybe log it.

        :param reason: short, stable category (``"invalid"``, ``"spoofed"``, ``"stale"``).
        :param detail: free text for the log line, e.g. ``str(exc)``.
        """
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            total = self._counts[reason]
        n = self._lines.allow(reason)
        if n is None:
            return
        prefix = f"{self._name}: " if self._name else ""
        self._log.warning(
            "%sdropped %d message(s) (%s, %d total): %s", prefix, n, reason, total, detail
        )

    def count(self, reason: str) -> int:
        """Drops counted for ``reason`` so far."""
        with self._lock:
            return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """Drops counted for all reasons so far."""
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """A copy of the counts by reason."""
        with self._lock:
            return dict(self._counts)
