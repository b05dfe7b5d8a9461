"""What an agent's planner was given each period, for replanning a flight exactly.

An agent run with ``swarm agent --publish-inputs`` (``swarm up`` turns it on while it
records, :mod:`coordinator.recorder`) publishes one :class:`PlanInputs` on
``swarm/<s>/agent/<id>/inputs`` per planner call: the state, the target and the
neighbours' predictions (the neighbour table's output at the planner's sample times, after
the lost-neighbour obstacles were added), the call (``plan`` or ``brake``), whether the
deadlock detector's progress was restarted first, and, on the first call of each planner
the agent built (a mission can rebuild it), that planner's settings. Fed in order to a fresh
planner with those settings, they give the agent's plans again bit for bit
(:mod:`coordinator.replay`): the planner is deterministic and has no other inputs.

Wire form: a msgpack map (``"v": 1``); float arrays travel as little-endian float64 bytes
with their shape (``{"shape": [...], "f8": b"..."}``) so no digit is lost. :func:`decode`
raises :class:`~protocol.errors.ProtocolError` for anything malformed.

:class:`InputsLog` is what the agent's loop calls: it numbers the calls (a gap in
``index`` is a lost message), tells the planners apart, and hands each record to a sender;
it never raises, so recording can never disturb a flight.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from protocol.errors import ProtocolError
from protocol.keys import is_valid_id

__all__ = ["CALLS", "INPUTS_VERSION", "InputsLog", "PlanInputs", "decode", "encode"]

INPUTS_VERSION = 1
CALLS = ("plan", "brake")
MAX_INPUTS_BYTES = 4 * 1024 * 1024  # a decoded record's payload at most [bytes]
_MAX_NEIGHBOURS = 1024

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class PlanInputs:
    """One planner call of agent ``sender``.

    :ivar sender: the agent id.
    :ivar seq: the seq of the plan this call made (the agent's ``Plan.seq``).
    :ivar stamp_ns: the agent's clock at the period [ns].
    :ivar index: planner calls the agent made before this one (0, 1, ...).
    :ivar planner: which planner the agent called (0, 1, ...: a new one per rebuild).
    :ivar call: ``"plan"`` (:meth:`agent.planner.Planner.plan`) or ``"brake"``.
    :ivar restart: the deadlock detector's progress was restarted before the call.
    :ivar t_plan: the planner's ``now`` [s] (the plan's start).
    :ivar position: [m; world frame], shape (3,); ``velocity`` [m/s]; ``target`` [m]: the
        goal passed to ``plan`` (unused by ``brake``).
    :ivar ids: the neighbours' ids; ``positions`` (n, samples, 3) [m] their predictions;
        ``extra`` (n,) [m]; ``cooperative``, ``escaping`` (n,) bool.
    :ivar config: the planner's settings (its dataclass fields) on the first call of each
        planner, else None.
    """

    sender: str
    seq: int
    stamp_ns: int
    index: int
    planner: int
    call: str
    restart: bool
    t_plan: float
    position: np.ndarray
    velocity: np.ndarray
    target: np.ndarray
    ids: tuple[str, ...]
    positions: np.ndarray
    extra: np.ndarray
    cooperative: np.ndarray
    escaping: np.ndarray
    config: dict[str, Any] | None = None


def _f8(a: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(a, dtype="<f8")
    return {"shape": list(arr.shape), "f8": arr.tobytes()}


def encode(rec: PlanInputs) -> bytes:
    """The wire form of ``rec`` (module doc)."""
    out: dict[str, Any] = {
        "v": INPUTS_VERSION, "sender": rec.sender, "seq": rec.seq, "stamp_ns": rec.stamp_ns,
        "index": rec.index, "planner": rec.planner, "call": rec.call,
        "restart": bool(rec.restart), "t_plan": float(rec.t_plan),
        "position": _f8(rec.position), "velocity": _f8(rec.velocity),
        "target": _f8(rec.target), "ids": list(rec.ids), "positions": _f8(rec.positions),
        "extra": _f8(rec.extra), "cooperative": [bool(c) for c in rec.cooperative],
        "escaping": [bool(e) for e in rec.escaping], "config": rec.config,
    }
    return bytes(msgpack.packb(out, use_bin_type=True))


def _array(obj: dict[str, Any], name: str, shape: Sequence[int | None]) -> np.ndarray:
    """Field ``name`` as a read-only float64 array of ``shape`` (None: any length)."""
    v = obj.get(name)
    if type(v) is not dict or set(v) != {"shape", "f8"} or type(v["f8"]) is not bytes:
        raise ProtocolError(f"PlanInputs.{name}: expected {{shape, f8}}")
    dims = v["shape"]
    if (type(dims) is not list or len(dims) != len(shape)
            or any(type(d) is not int or d < 0 or (s is not None and d != s)
                   for d, s in zip(dims, shape, strict=True))):
        raise ProtocolError(f"PlanInputs.{name}: bad shape {dims!r}")
    if len(v["f8"]) != 8 * math.prod(dims):
        raise ProtocolError(f"PlanInputs.{name}: {len(v['f8'])} bytes for shape {dims}")
    arr = np.frombuffer(v["f8"], dtype="<f8").reshape(dims).astype(np.float64)
    if not np.isfinite(arr).all():
        raise ProtocolError(f"PlanInputs.{name}: non-finite entries")
    arr.flags.writeable = False
    return arr


def _int(obj: dict[str, Any], name: str) -> int:
    v = obj.get(name)
    if type(v) is not int or not 0 <= v < 2**63:
        raise ProtocolError(f"PlanInputs.{name}: expected a non-negative int, got {v!r}")
    return v


def _bools(obj: dict[str, Any], name: str, n: int) -> np.ndarray:
    v = obj.get(name)
    if type(v) is not list or len(v) != n or any(type(b) is not bool for b in v):
        raise ProtocolError(f"PlanInputs.{name}: expected {n} bools")
    return np.array(v, dtype=bool)


def decode(payload: bytes) -> PlanInputs:
    """Parse and check one record.

    :raises ProtocolError: too large, not msgpack, another version, a missing or malformed
        field.
    """
    if len(payload) > MAX_INPUTS_BYTES:
        raise ProtocolError(f"PlanInputs: {len(payload)} bytes, over {MAX_INPUTS_BYTES}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types
        raise ProtocolError(f"PlanInputs: not msgpack ({type(exc).__name__})") from None
    if type(obj) is not dict or obj.get("v") != INPUTS_VERSION:
        raise ProtocolError(f"PlanInputs: not a version {INPUTS_VERSION} record")
    ids = obj.get("ids")
    if (type(ids) is not list or len(ids) > _MAX_NEIGHBOURS
            or not all(is_valid_id(i) for i in ids) or not is_valid_id(obj.get("sender"))):
        raise ProtocolError("PlanInputs: bad sender or neighbour ids")
    n = len(ids)
    call, config, t_plan = obj.get("call"), obj.get("config"), obj.get("t_plan")
    if call not in CALLS or type(obj.get("restart")) is not bool:
        raise ProtocolError(f"PlanInputs.call: {call!r} is not one of {CALLS}")
    if config is not None and type(config) is not dict:
        raise ProtocolError("PlanInputs.config: expected a map or nil")
    if type(t_plan) is not float or not math.isfinite(t_plan):
        raise ProtocolError("PlanInputs.t_plan: expected a finite float")
    positions = _array(obj, "positions", (n, None, 3))
    return PlanInputs(
        sender=obj["sender"], seq=_int(obj, "seq"), stamp_ns=_int(obj, "stamp_ns"),
        index=_int(obj, "index"), planner=_int(obj, "planner"), call=call,
        restart=obj["restart"], t_plan=t_plan,
        position=_array(obj, "position", (3,)), velocity=_array(obj, "velocity", (3,)),
        target=_array(obj, "target", (3,)), ids=tuple(ids), positions=positions,
        extra=_array(obj, "extra", (n,)), cooperative=_bools(obj, "cooperative", n),
        escaping=_bools(obj, "escaping", n), config=config)


def config_fields(config: Any) -> dict[str, Any]:
    """A planner config dataclass as a msgpack-able map (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(config).items()}


class InputsLog:
    """Numbers an agent's planner calls and hands each as a :class:`PlanInputs` to
    ``send``; never raises (a failed record is counted in ``failed`` and logged once)."""

    def __init__(self, agent_id: str, send: Callable[[PlanInputs], None]) -> None:
        self.agent_id = agent_id
        self.send = send
        self.index = 0
        self.failed = 0
        self._planner: object = None
        self._planners = -1

    def call(self, planner: Any, seq: int, stamp_ns: int, call: str, restart: bool,
             t_plan: float, position: np.ndarray, velocity: np.ndarray, target: np.ndarray,
             neighbours: Any) -> None:
        """Record a call of ``planner`` (an :class:`agent.planner.Planner`) with these
        arguments; ``neighbours``: the :class:`agent.neighbour_set.NeighbourSet` it got."""
        index, self.index = self.index, self.index + 1  # counted even if it fails below
        try:
            config = None
            if planner is not self._planner:
                self._planner, self._planners = planner, self._planners + 1
                config = config_fields(planner.config)
            rec = PlanInputs(
                sender=self.agent_id, seq=seq, stamp_ns=stamp_ns, index=index,
                planner=self._planners, call=call, restart=restart, t_plan=float(t_plan),
                position=position, velocity=velocity, target=target,
                ids=tuple(neighbours.ids), positions=neighbours.positions,
                extra=neighbours.extra, cooperative=neighbours.cooperative,
                escaping=neighbours.escaping, config=config)
            self.send(rec)
        except Exception as exc:  # recording must never disturb the loop
            self.failed += 1
            if self.failed == 1:
                log.warning("%s: planner inputs not recorded: %s: %s", self.agent_id,
                            type(exc).__name__, exc)
