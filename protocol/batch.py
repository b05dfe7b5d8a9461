"""Plan batches: the router gathers every agent's plans and sends them on as one message
per interval, so each agent receives a few messages a second instead of N x 5.

With N agents each one otherwise receives N - 1 plans per period, each its own zenoh
message, mostly its own socket read, wake-up of zenoh's receive thread and Python sample:
at 64 agents about 20 000 deliveries a second on two cores,
which is most of what stops a 64-agent swarm from running in real time
(docs/architecture.md, "Scale"). With batches the router takes every plan once
(:class:`PlanBatcher`, ``swarm router --plan-batches on --batch-interval S``) and every
``S`` seconds
publishes, per swarm, the plans that arrived since on ``swarm/<s>/plans``; agents started
with ``--plan-batches on`` subscribe to that key instead of ``agent/*/plan``. A plan is then
up to ``S`` (:data:`DEFAULT_BATCH_S`) later at its neighbours; the neighbour table evaluates plans at
absolute time, so a later plan is still exact, only older.

The router decodes each plan once, with the codec's checks (sender = the id in its key),
and sends the valid ones in columns, so that a receiver checks a whole batch with a few
vectorised tests instead of decoding N - 1 msgpack maps (at 64 agents that decoding was a
third of an agent's period). Payload (msgpack map, version :data:`BATCH_VERSION`)::

    {"v": 4,
     "sender": [id, ...], "seq": [int, ...], "stamp_ns": [...], "t0_ns": [...],
     "degree": [...], "n_ctrl": [...], "status": ["ok", ...],      # one item per plan
     "horizon_s": f8, "r_safe_m": f8, "v_max_mps": f8,              # float64 LE, one per plan
     "ctrl_pts_m": f8,                           # every plan's control points, x y z rows
     "raw": [[key, payload], ...],               # what the router could not decode
     "far": [id, ...],                           # personal batches: the senders far away
     "far_until_ns": int}                        # and until when that may be relied on

Every value is held to the same rules as the :class:`~protocol.messages.Plan` field it
carries (:func:`unpack_batch`; a batch that breaks one is dropped whole). ``raw`` carries,
as received, the plans the router rejected (malformed, spoofed...): receivers check them as
if they had come on their own key, so their drop counters see what a direct subscriber
would; a rejected payload over the codec's 64 KiB limit is passed on cut to its first
64 KiB + 1 bytes (still refused as oversized, so one junk entry of any size never makes a
batch too large to take), and at most :data:`MAX_RAW_BYTES` of raw entries go out per
interval. At most :data:`MAX_BATCH_PLANS` plans and as many raw entries per batch.

**Personal batches** (``swarm router --plan-batches near``; agents with
``--plan-batches near``): the batcher also keeps every sender's latest plan and, every interval,
publishes to each agent on its own key ``swarm/<s>/plans/near/<id>`` only the plans that
can constrain it (:mod:`protocol.nearby`: the senders whose plan's box, grown by the speed
bound over the plan's age and the window :attr:`PlanBatcher.window_s`, comes within
:attr:`PlanBatcher.reach_m` of the receiver's grown box): the new ones, and the latest of a
sender that has just come into view; and in ``far`` every other sender it knows (the raw
entries go in the swarm-wide batch only, so that junk is not multiplied by N). The
receiver sets the far senders aside instead of letting their plans age
(:meth:`agent.neighbours.NeighbourTable.set_far`) until ``far_until_ns`` (the decision's
instant plus :attr:`PlanBatcher.notice_s`, on the shared clock: a batch delivered or read
late has less of it left, none once it is too late). An
agent that has published no plan yet gets every sender's latest plan and no far list. The
swarm-wide batch goes on as before for the observers.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zenoh

from protocol import keys
from protocol.clock import from_ns, to_ns
from protocol.codec import MAX_PAYLOAD_BYTES, decode_from_key, payload_bytes
from protocol.errors import ProtocolError
from protocol.messages import (
    _MAX_U63,
    MAX_COORD_M,
    MAX_CTRL_PTS,
    MAX_DEGREE,
    MAX_HORIZON_S,
    MAX_RADIUS_M,
    MAX_SPEED_MPS,
    MIN_CTRL_PTS,
    MIN_HORIZON_S,
    Plan,
    PlanStatus,
)
from protocol.nearby import box_of, grown_boxes, near_matrix
from protocol.session import declare_stream_publisher, drain

__all__ = ["BATCH_VERSION", "DEFAULT_BATCH_S", "MAX_BATCH_PLANS", "PlanBatch", "PlanBatcher", "pack_batch",
           "unpack_batch"]

log = logging.getLogger(__name__)

DEFAULT_BATCH_S = 0.1  # seconds between two batches (swarm router --batch-interval)
BATCH_VERSION = 4  # 4: the far senders of a personal batch (3: status "escape")
MAX_BATCH_PLANS = 1024  # plans (and raw entries) per batch at most (more than any swarm here)
MAX_BATCH_BYTES = 4 * 1024 * 1024
MAX_RAW_BYTES = 1024 * 1024  # raw entries' bytes per interval at most: a batch stays small
NEAR_REACH_M = 1.5  # personal batches: grown boxes closer than this are in view [m]
PLAN_QUEUE = 16384  # plans zenoh holds between two flushes (the oldest dropped when full)

_LISTS = ("sender", "seq", "stamp_ns", "t0_ns", "degree", "n_ctrl", "status")
_FLOATS = ("horizon_s", "r_safe_m", "v_max_mps")
_FRAME = frozenset({"v", *_LISTS, *_FLOATS, "ctrl_pts_m", "raw", "far", "far_until_ns"})
_STATUSES = frozenset(m.value for m in PlanStatus)
_F8 = np.dtype("<f8")
_INT, _STR = {int}, {str}  # exact types (a bool is not an int here, as in the codec)


@dataclass(frozen=True)
class PlanBatch:
    """A checked batch: the plans in columns (item ``i`` of each is plan ``i``; its control
    points are rows ``sum(n_ctrl[:i])`` on of ``ctrl_pts_m``, read-only), and ``raw``."""

    sender: list[str]
    seq: list[int]
    stamp_ns: list[int]
    t0_ns: list[int]
    degree: list[int]
    n_ctrl: list[int]
    status: list[str]
    horizon_s: np.ndarray
    r_safe_m: np.ndarray
    v_max_mps: np.ndarray
    ctrl_pts_m: np.ndarray
    raw: list[tuple[str, bytes]] = field(default_factory=list)
    bad_raw: int = 0  # raw entries that were not [key, payload bytes]: skipped, the rest kept
    far: list[str] = field(default_factory=list)  # personal batches: the senders far away
    far_until_ns: int = 0  # until when the far list may be relied on [ns, shared clock]

    def __len__(self) -> int:
        return len(self.sender)

    def plans(self) -> list[Plan]:
        """The plans as messages (for tools and tests; the agent reads the columns)."""
        out, row = [], 0
        for i, n in enumerate(self.n_ctrl):
            out.append(Plan(sender=self.sender[i], seq=self.seq[i], stamp_ns=self.stamp_ns[i],
                            ctrl_pts_m=self.ctrl_pts_m[row:row + n], t0_ns=self.t0_ns[i],
                            horizon_s=float(self.horizon_s[i]), degree=self.degree[i],
                            r_safe_m=float(self.r_safe_m[i]),
                            v_max_mps=float(self.v_max_mps[i]), status=PlanStatus(self.status[i])))
            row += n
        return out


def pack_batch(plans: Sequence[Plan], raw: Sequence[tuple[str, bytes]] = (),
               far: Sequence[str] = (), far_until_ns: int = 0) -> bytes:
    """One batch of validated ``plans``, ``raw`` ``(key, payload)`` entries and ``far``
    sender ids, to be relied on until ``far_until_ns`` (a personal batch's)."""
    if max(len(plans), len(raw), len(far)) > MAX_BATCH_PLANS:
        raise ValueError(f"{len(plans)} plans, {len(raw)} raw entries and {len(far)} far ids "
                         f"in one batch (max {MAX_BATCH_PLANS} each)")
    ctrl = (np.concatenate([p.ctrl_pts_m for p in plans]) if plans
            else np.zeros((0, 3))).astype(_F8, copy=False)
    return msgpack.packb({
        "v": BATCH_VERSION,
        "sender": [p.sender for p in plans], "seq": [p.seq for p in plans],
        "stamp_ns": [p.stamp_ns for p in plans], "t0_ns": [p.t0_ns for p in plans],
        "degree": [p.degree for p in plans], "n_ctrl": [p.n_ctrl for p in plans],
        "status": [str(p.status) for p in plans],
        "horizon_s": np.array([p.horizon_s for p in plans], dtype=_F8).tobytes(),
        "r_safe_m": np.array([p.r_safe_m for p in plans], dtype=_F8).tobytes(),
        "v_max_mps": np.array([p.v_max_mps for p in plans], dtype=_F8).tobytes(),
        "ctrl_pts_m": ctrl.tobytes(),
        "raw": [[k, d] for k, d in raw],
        "far": list(far), "far_until_ns": int(far_until_ns),
    }, use_bin_type=True)


def _bad(name: str, values: Sequence[Any] | np.ndarray, ok: Callable[[Any], bool],
         rule: str) -> ProtocolError:
    i = next(i for i, x in enumerate(values) if not ok(x))
    return ProtocolError(f"plan batch: {name}[{i}] = {values[i]!r}: {rule}")


def _ints(obj: dict[str, Any], name: str, lo: int, hi: int) -> list[int]:
    values: list[int] = obj[name]
    if values and not (set(map(type, values)) == _INT and lo <= min(values) and max(values) < hi):
        raise _bad(name, values, lambda x: type(x) is int and lo <= x < hi,
                   f"must be an int in [{lo}, {hi})")
    return values


def _floats(obj: dict[str, Any], name: str, n: int) -> np.ndarray:
    data = obj[name]
    if type(data) is not bytes or len(data) != 8 * n:
        raise ProtocolError(f"plan batch: {name} must be {n} float64 ({8 * n} bytes)")
    return np.frombuffer(data, dtype=_F8)


def _within(values: list[float], lo: float, hi: float) -> bool:
    """lo < every value <= hi, none NaN (on a list: for a batch's few plans, three numpy
    reductions cost more than the Python builtins)."""
    return not values or (all(map(math.isfinite, values)) and lo < min(values)
                          and max(values) <= hi)


def _in_range(hi: float) -> Callable[[Any], bool]:
    """The test ``0 < x <= hi`` (NaN fails it)."""
    return lambda x: 0.0 < x <= hi


_CHECKED_IDS: set[str] = set()  # sender ids that matched keys.ID_PATTERN (the same few
# dozen come in every batch); bounded, so a flood of made-up ids cannot grow it for ever
_CHECKED_IDS_MAX = 65536


def _valid_ids(senders: list[Any]) -> bool:
    if not set(map(type, senders)) <= _STR:
        return False
    if _CHECKED_IDS.issuperset(senders):
        return True
    if not all(map(keys.ID_PATTERN.fullmatch, senders)):
        return False
    if len(_CHECKED_IDS) < _CHECKED_IDS_MAX:
        _CHECKED_IDS.update(senders)
    return True


def _far(obj: dict[str, Any]) -> tuple[list[str], int]:
    """A batch's far list (valid ids) and its ``far_until_ns`` (an int in [0, 2**63))."""
    far, until = obj["far"], obj["far_until_ns"]
    if type(far) is not list or not _valid_ids(far):
        raise ProtocolError("plan batch: far must be a list of agent ids")
    if type(until) is not int or not 0 <= until < _MAX_U63:
        raise ProtocolError(f"plan batch: far_until_ns = {until!r}: must be an int in "
                            "[0, 2**63)")
    return far, until


def unpack_batch(payload: Any) -> PlanBatch:
    """The checked contents of a batch: every plan's fields obey the rules of the
    :class:`~protocol.messages.Plan` field they carry (ints in [0, 2**63), a known
    status, a valid sender id, 1 <= degree <= 5, 4 <= n_ctrl <= 32 and n_ctrl > degree,
    0 < horizon_s <= 60, r_safe_m in (0, 20], v_max_mps in (0, 50], finite control points
    within ±MAX_COORD_M);
    ``raw`` entries are ``[str, bytes]`` pairs, to be checked one by one by the receiver
    (an entry that is not such a pair is skipped and counted in ``bad_raw``; the plans and
    the other entries are kept); ``far`` is a list of valid sender ids, ``far_until_ns`` an
    int in [0, 2**63).

    :raises ProtocolError: not a batch of this version, too large, or any rule broken
        (naming the field and the plan's index).
    """
    data = payload_bytes(payload)
    if len(data) > MAX_BATCH_BYTES:
        raise ProtocolError(f"plan batch of {len(data)} bytes (max {MAX_BATCH_BYTES})")
    try:
        obj = msgpack.unpackb(data, raw=False, max_array_len=MAX_BATCH_PLANS,
                              max_map_len=len(_FRAME), max_bin_len=MAX_BATCH_BYTES)
    except Exception as exc:  # msgpack raises many types
        raise ProtocolError(f"plan batch is not msgpack ({type(exc).__name__})") from None
    if type(obj) is not dict or obj.get("v") != BATCH_VERSION or obj.keys() != _FRAME:
        raise ProtocolError(f"plan batch must be a version-{BATCH_VERSION} map of "
                            f"{', '.join(sorted(_FRAME))}")
    senders = obj["sender"]
    n = len(senders) if type(senders) is list else -1
    for name in _LISTS:
        if type(obj[name]) is not list or len(obj[name]) != n:
            raise ProtocolError(f"plan batch: {name} must be a list as long as sender")
    if not _valid_ids(senders):
        raise _bad("sender", senders,
                   lambda s: type(s) is str and keys.ID_PATTERN.fullmatch(s) is not None,
                   "not an agent id")
    seq, stamp, t0 = obj["seq"], obj["stamp_ns"], obj["t0_ns"]
    every = seq + stamp + t0  # the same rule for all three: one check, else the first broken
    if every and not (set(map(type, every)) == _INT and min(every) >= 0
                      and max(every) < _MAX_U63):
        for name in ("seq", "stamp_ns", "t0_ns"):
            _ints(obj, name, 0, _MAX_U63)
    degree = _ints(obj, "degree", 1, MAX_DEGREE + 1)
    n_ctrl = _ints(obj, "n_ctrl", MIN_CTRL_PTS, MAX_CTRL_PTS + 1)
    if any(map(int.__le__, n_ctrl, degree)):
        i = next(i for i, (c, d) in enumerate(zip(n_ctrl, degree, strict=True)) if c <= d)
        raise ProtocolError(f"plan batch: n_ctrl[{i}] = {n_ctrl[i]}: too few control points "
                            f"for degree {degree[i]}")
    status = obj["status"]
    if not (set(map(type, status)) <= _STR and _STATUSES.issuperset(status)):
        raise _bad("status", status, lambda x: type(x) is str and x in _STATUSES,
                   f"not one of {', '.join(sorted(_STATUSES))}")
    horizon, r_safe, v_max = (_floats(obj, name, n) for name in _FLOATS)
    horizons = horizon.tolist()
    if not (_within(horizons, 0.0, MAX_HORIZON_S)
            and (not horizons or min(horizons) >= MIN_HORIZON_S)):  # finite: min is sound
        raise _bad("horizon_s", horizons, lambda x: MIN_HORIZON_S <= x <= MAX_HORIZON_S,
                   f"outside [{MIN_HORIZON_S:g}, {MAX_HORIZON_S:g}]")
    for name, arr, hi in (("r_safe_m", r_safe, MAX_RADIUS_M), ("v_max_mps", v_max,
                                                                MAX_SPEED_MPS)):
        if not _within(arr.tolist(), 0.0, hi):
            raise _bad(name, arr.tolist(), _in_range(hi), f"outside (0, {hi:g}]")
    ctrl = _floats(obj, "ctrl_pts_m", 3 * sum(n_ctrl)).reshape(-1, 3)
    if not np.isfinite(ctrl).all():
        raise ProtocolError("plan batch: ctrl_pts_m holds a non-finite number")
    if ctrl.size and float(np.abs(ctrl).max()) > MAX_COORD_M:
        raise ProtocolError(f"plan batch: ctrl_pts_m holds a coordinate beyond ±{MAX_COORD_M:g} m")
    raw = obj["raw"]
    if type(raw) is not list:
        raise ProtocolError("plan batch: raw must be a list of [key, payload bytes]")
    good = [(e[0], e[1]) for e in raw
            if type(e) is list and len(e) == 2 and type(e[0]) is str and type(e[1]) is bytes]
    far, until = _far(obj)
    return PlanBatch(senders, seq, stamp, t0, degree, n_ctrl, status, horizon, r_safe, v_max,
                     ctrl, good, len(raw) - len(good), far, until)


@dataclass
class _Pending:
    plans: dict[str, Plan] = field(default_factory=dict)  # key -> newest valid plan
    raw: list[tuple[str, bytes]] = field(default_factory=list)
    raw_bytes: int = 0


@dataclass
class _Near:
    """One swarm's state for personal batches: every sender's latest plan and its box,
    and the senders each receiver had in view at the last flush."""

    plans: dict[str, Plan] = field(default_factory=dict)
    boxes: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    in_view: dict[str, set[str]] = field(default_factory=dict)

    def take(self, plan: Plan) -> None:
        if plan.sender in self.plans or len(self.plans) < MAX_BATCH_PLANS:
            self.plans[plan.sender] = plan
            self.boxes[plan.sender] = box_of(plan.ctrl_pts_m)

    def batches(self, fresh: set[str], now: float, window_s: float,
                reach_m: float) -> list[tuple[str, list[Plan], list[str]]]:
        """Per receiver (a sender whose latest plan started at most
        :data:`RECEIVER_TIMEOUT_S` ago): the plans to send it (the new ones in view and the
        latest of those just come into view) and the senders far from it."""
        ids = list(self.plans)
        plans = [self.plans[i] for i in ids]
        t0 = np.array([from_ns(p.t0_ns) for p in plans])
        lo, hi = grown_boxes(np.array([self.boxes[i][0] for i in ids]),
                             np.array([self.boxes[i][1] for i in ids]),
                             np.array([p.v_max_mps for p in plans]), t0, now, window_s)
        near = near_matrix(lo, hi, reach_m)
        out = []
        for r, rid in enumerate(ids):
            if now - t0[r] > RECEIVER_TIMEOUT_S:
                self.in_view.pop(rid, None)
                continue
            row = near[r]
            row[r] = False
            view = [ids[j] for j in np.flatnonzero(row).tolist()]
            before = self.in_view.get(rid, set())
            send = [self.plans[j] for j in view if j in fresh or j not in before]
            far = [ids[j] for j in np.flatnonzero(~row).tolist() if j != r]
            self.in_view[rid] = set(view)
            out.append((rid, send, far))
        return out


RECEIVER_TIMEOUT_S = 5.0  # an agent whose latest plan is older gets no personal batch [s]


class PlanBatcher:
    """In the router process: gather ``swarm/*/agent/*/plan`` and publish per swarm every
    ``interval_s`` the plans that arrived since (newest per key) on ``swarm/<s>/plans``;
    with ``near``, also each agent's personal batch on ``swarm/<s>/plans/near/<id>``.

    :param session: the router's own session.
    :param interval_s: batch interval [s].
    :param on_error: called with a message for a plan on a key that is not a plan key
        (never raised on zenoh's thread).
    :param near: also publish personal batches (module docstring).
    :param reach_m: personal batches: senders whose grown box comes within this of the
        receiver's are in view [m] (at least the largest radius at which a planner looks at
        a neighbour: PlannerConfig's guard radius, 1.3 m, scaled by ``theta``).
    :param notice_s: personal batches: how long after the decision a receiver may rely on
        its far list [s] (``far_until_ns``; default: the interval + 0.25 s, the next
        batch's due time and its jitter).
    :param window_s: personal batches: how long a decision must hold [s]: the notice, one
        planning period that plans with it and the 0.15 s the drone needs to be on a newer
        plan (default: the notice + 0.35 s).
    :param clock: the shared wall clock [s] (plans' ``t0_ns`` are on it).
    """

    def __init__(self, session: zenoh.Session, interval_s: float = 0.05,
                 on_error: Callable[[str], None] | None = None, near: bool = False,
                 reach_m: float = NEAR_REACH_M, notice_s: float | None = None,
                 window_s: float | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        if not 0.005 <= interval_s <= 1.0:
            raise ValueError(f"batch interval {interval_s!r} s outside 0.005..1")
        self.session = session
        self.interval_s = float(interval_s)
        self.near = near
        self.reach_m = float(reach_m)
        self.notice_s = self.interval_s + 0.25 if notice_s is None else float(notice_s)
        self.window_s = self.notice_s + 0.35 if window_s is None else float(window_s)
        if not self.window_s > self.notice_s > 0:
            raise ValueError(f"window {self.window_s!r} s must exceed the notice "
                             f"{self.notice_s!r} s > 0")
        self.clock = clock
        self._on_error = on_error or (lambda m: log.warning("%s", m))
        self._lock = threading.Lock()
        self._pending: dict[str, _Pending] = {}  # by swarm
        self._near: dict[str, _Near] = {}  # by swarm (personal batches)
        self._pubs: dict[str, Any] = {}  # by key
        self._stop = threading.Event()
        self.received = 0
        self.batches = 0
        self.personal = 0  # personal batches sent
        self.raw_dropped = 0  # rejected plans beyond MAX_BATCH_PLANS in one interval
        self.flush_failures = 0  # intervals whose flush raised (logged, the next one runs)
        # A channel, not a callback: zenoh's receive threads route every message of every
        # link; a Python callback on them waits for the GIL (held by this process's batcher
        # thread, or by a thread the OS has not scheduled) and so stalls routing for all.
        self._sub = session.declare_subscriber(keys.EVERY_SWARM_PLANS,
                                               zenoh.handlers.RingChannel(PLAN_QUEUE))
        self._thread = threading.Thread(target=self._loop, name="plan-batcher", daemon=True)

    def _take(self) -> None:
        """Move every plan zenoh holds for us into the pending batches: decoded (the newest
        valid plan per key), or raw if the codec rejects it (for the receivers to count)."""
        for sample in drain(self._sub):
            key = str(sample.key_expr)
            try:
                swarm = keys.parse_key(key).swarm
            except ProtocolError as exc:
                self._on_error(f"plan batcher: {exc}")
                continue
            self.received += 1
            data = sample.payload.to_bytes()
            pending = self._pending.setdefault(swarm, _Pending())
            try:
                plan = decode_from_key(key, data, Plan, swarm)
            except ProtocolError:
                if len(data) > MAX_PAYLOAD_BYTES:  # junk of any size: passed on as its head,
                    data = data[:MAX_PAYLOAD_BYTES + 1]  # which receivers refuse as oversized
                if (len(pending.raw) < MAX_BATCH_PLANS
                        and pending.raw_bytes + len(data) <= MAX_RAW_BYTES):
                    pending.raw.append((key, data))
                    pending.raw_bytes += len(data)
                else:
                    self.raw_dropped += 1  # a flood of junk: bounded per interval
                continue
            pending.plans[key] = plan  # type: ignore[assignment]

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = declare_stream_publisher(self.session, key)
        pub.put(payload)

    def flush(self) -> int:
        """Publish what arrived since the last flush; returns how many batches went out
        (personal ones included)."""
        with self._lock:
            self._take()
            pending, self._pending = self._pending, {}
        n = 0
        for swarm, got in pending.items():
            plans = list(got.plans.values())
            for i in range(0, max(len(plans), len(got.raw)), MAX_BATCH_PLANS):
                self._put(keys.plan_batch_key(swarm),
                          pack_batch(plans[i:i + MAX_BATCH_PLANS], got.raw[i:i + MAX_BATCH_PLANS]))
                n += 1
        if self.near:
            n += self._flush_near(pending)
        self.batches += n
        return n

    def _flush_near(self, pending: dict[str, _Pending]) -> int:
        """Every receiver's personal batch (sent every interval, even with no plan in it:
        its far list is what lets the receiver set those senders aside)."""
        for swarm, got in pending.items():
            state = self._near.setdefault(swarm, _Near())
            for plan in got.plans.values():
                state.take(plan)
        n, now = 0, self.clock()
        until = to_ns(now + self.notice_s)
        for swarm, state in self._near.items():
            new = pending.get(swarm)
            fresh = {p.sender for p in new.plans.values()} if new is not None else set()
            for rid, send, far in state.batches(fresh, now, self.window_s, self.reach_m):
                key = keys.near_batch_key(swarm, rid)
                for i in range(0, max(len(send), 1), MAX_BATCH_PLANS):
                    self._put(key, pack_batch(send[i:i + MAX_BATCH_PLANS], (),
                                              far[:MAX_BATCH_PLANS], until))
                    n += 1
        self.personal += n
        return n

    def _loop(self) -> None:
        """Flush on absolute deadlines, one interval apart (a slow flush does not stretch
        the interval; a deadline already past is skipped)."""
        due = time.monotonic()
        while True:
            due += self.interval_s
            late = time.monotonic() - due
            if late > 0:
                due += math.ceil(late / self.interval_s) * self.interval_s
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            try:
                self.flush()
            except zenoh.ZError as exc:  # the session is closing
                log.debug("plan batcher: %s", exc)
                return
            except Exception:  # whatever went wrong, the next interval's batches go out
                self.flush_failures += 1
                if self.flush_failures in (1, 10) or self.flush_failures % 1000 == 0:
                    log.exception("plan batcher: flush %d failed", self.flush_failures)

    def start(self) -> PlanBatcher:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for d in (*self._pubs.values(), self._sub):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._pubs.clear()
