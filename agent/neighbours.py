"""What an agent knows of its neighbours: the newest plan of each, its age, its liveliness.

Thread-safe: transport callbacks call :meth:`NeighbourTable.offer` (or, for a batch,
:meth:`NeighbourTable.offer_columns`) on their own threads (latest value wins); the control
loop calls :meth:`NeighbourTable.prediction_set` (or :meth:`NeighbourTable.predictions`).
The plans are kept in columns, one block per spline layout (docs/architecture.md,
"Neighbour handling").

Latency and loss policy (see docs/architecture.md, "Delay and loss envelope"):
- plans are ordered by sequence number; an older or repeated one is dropped;
- a late plan is still a trajectory in time: it is evaluated at the absolute sample times;
- a late plan is uncertain: with committing planners (``commitment``, PlannerConfig
  ``commit_*``) the neighbour's safety radius grows by the sum of the commitments of the
  replans it may have made since; without, a plan older than ``stale_after_s`` grows it by
  its speed bound times the excess age;
- a neighbour whose liveliness vanished (or that says it is lost or landed) becomes a fixed
  obstacle at its last predicted position (held, not extrapolated) until it reappears.
  If nothing of it had arrived yet, the loss is remembered: a plan (or start) of it that
  arrives later but was made before the loss is held where it put the drone at the loss.
  If its newest plan was already stale when the liveliness vanished (the token went with a
  lease expiry, not with a dead process), its link went silent rather than its process
  died: its drone may still be flying until its own radio-loss check stops it, so the held
  obstacle keeps growing like a stale plan, up to ``lost_growth_cap_s`` of excess age.
- before a neighbour's first plan arrives, the transport offers its start (from its
  mission) with a negative sequence number: ``seq = -2``, status ``lost``, a fixed obstacle,
  while its agent is not alive (nobody moves that drone); ``seq = -1``, status ``hold``,
  once its liveliness is seen: it may be flying while its plans are lost on the way, so it
  grows like a stale plan from when it was first seen alive, or from when the run started
  (:meth:`NeighbourTable.run_started`) if that was later: before the start nobody flies, so
  time spent waiting for the start is no uncertainty. Up to ``lost_growth_cap_s``. If its
  agent dies before it could have flown for ``stale_after_s`` of the run, it is held at its
  start without growth. Its first real plan replaces it.
- senders the router's personal batches name far (:meth:`NeighbourTable.set_far`) are set
  aside: neither predicted nor aged (still counted as known), while the notice is fresh; a
  plan of one that arrives, or a notice without it, takes it back. A notice that is not
  renewed expires, and then their plans are predicted and age as any other.
"""

from __future__ import annotations

import math
import threading
from typing import NamedTuple

import numpy as np

from agent.bspline import SplineBasis
from agent.neighbour_set import NeighbourPrediction, NeighbourSet, Reach
from agent.planner_config import PlannerConfig

_LIVE = frozenset(("ok", "escape", "fallback", "brake"))  # statuses of a planning agent
_GONE = frozenset(("lost", "landed"))  # statuses of a drone out of the way: a fixed obstacle
MAX_LAYOUTS = 16
"""Spline layouts (degree, n_ctrl, horizon) the table holds at once: every period walks
each, so a plan of yet another layout is refused (counted in ``dropped_layout``); a layout no
sender uses any more is freed."""
MAX_NEIGHBOURS = 256  # senders held at most (the largest swarm a Truth describes): a plan
# of yet another sender is refused (counted in ``dropped_full``)
_DEFAULT_LAYOUT = PlannerConfig()  # the planner defaults: the layout of start obstacles


def _box(ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boxes (k, 3) [m] of ``k`` splines' control points ``ctrl`` (k, n_ctrl, 3), low and
    high corners: the splines stay inside them (reduced over the first axis of a contiguous
    (n_ctrl, k, 3) copy: numpy reduces a middle axis of length 3 rows many times slower)."""
    by_point = np.ascontiguousarray(ctrl.transpose(1, 0, 2))
    return np.minimum.reduce(by_point, axis=0), np.maximum.reduce(by_point, axis=0)


class NeighbourPlan(NamedTuple):
    """A neighbour's plan as received. ctrl [m] (n_ctrl, 3); t0 [s] plan start on the
    receiver's clock; horizon_s, degree: its spline layout; v_max_mps: its speed bound.

    A named tuple, not a frozen dataclass: an agent of a 64-drone swarm makes 315 of these
    a second, and a tuple is built in a third of the time."""

    sender: str
    seq: int
    t0: float
    ctrl: np.ndarray
    horizon_s: float = 3.0
    degree: int = 3
    v_max_mps: float = 1.7320508075688772
    status: str = "ok"


def start_obstacle(sender: str, start: np.ndarray, t0: float, alive: bool,
                   layout: PlannerConfig = _DEFAULT_LAYOUT) -> NeighbourPlan:
    """What is known of a drone before its first plan: it is at ``start`` [m, world frame],
    shape (3,). Fixed (``seq = -2``, ``lost``) while its agent is not alive; uncertain
    (``seq = -1``, ``hold``, growing from ``t0`` [s] like a stale plan, at the speed bound of
    ``layout``) once it is. A constant spline of ``layout``'s degree, control points and
    horizon (the swarm's planner settings). Its first real plan replaces either. The one
    builder of start obstacles: every transport offers these."""
    return NeighbourPlan(sender=sender, seq=-1 if alive else -2, t0=t0,
                         ctrl=np.repeat(np.asarray(start, dtype=float)[None, :], layout.n_ctrl,
                                        0),
                         horizon_s=layout.horizon_s, degree=layout.degree,
                         v_max_mps=float(np.linalg.norm(layout.v_max)),
                         status="hold" if alive else "lost")


class _Block:
    """The neighbours of one spline layout, in columns: slot ``i`` is one sender's newest
    plan (seq, t0, v_max, status, ctrl; whether that status says ``gone``, lost or landed,
    or ``escape``) and what is known of its loss (lost_at, NaN while alive; hold; silent).
    Slots of senders that moved to another layout or were forgotten are unused and
    reused."""

    def __init__(self, basis: SplineBasis, cap: int = 16) -> None:
        self.basis = basis
        self.senders: list[str] = []
        self.index: dict[str, int] = {}  # sender -> slot, for the senders in this block
        self.free: list[int] = []
        self.used = np.zeros(cap, dtype=bool)
        self.seq = np.zeros(cap, dtype=np.int64)
        self.t0 = np.zeros(cap)
        self.v_max = np.zeros(cap)
        self.status = np.full(cap, "", dtype=object)
        self.gone = np.zeros(cap, dtype=bool)  # status lost or landed
        self.escape = np.zeros(cap, dtype=bool)  # status escape
        self.ctrl = np.zeros((cap, basis.n_ctrl, 3))
        self.lost_at = np.full(cap, np.nan)
        self.hold = np.zeros((cap, 3))
        self.has_hold = np.zeros(cap, dtype=bool)
        self.silent = np.zeros(cap, dtype=bool)
        self.far = np.zeros(cap, dtype=bool)  # set aside: named far by the router
        self.version = 0  # counts the changes of which sender has which slot

    _COLUMNS = ("used", "seq", "t0", "v_max", "status", "gone", "escape", "ctrl", "lost_at",
                "hold", "has_hold", "silent", "far")

    def add(self, sender: str) -> int:
        """A new slot for ``sender`` (not lost, nothing held)."""
        self.version += 1
        if self.free:
            i = self.free.pop()
            self.senders[i] = sender
            self.index[sender] = i
        else:
            i = len(self.senders)
            self.senders.append(sender)
            self.index[sender] = i
            if i == len(self.used):  # full: twice the room, same contents
                for name in self._COLUMNS:
                    old = getattr(self, name)
                    new = np.zeros((2 * len(old), *old.shape[1:]), dtype=old.dtype)
                    new[: len(old)] = old
                    setattr(self, name, new)
        self.used[i] = True
        self.lost_at[i] = np.nan
        self.has_hold[i] = self.silent[i] = self.far[i] = False
        return i

    def remove(self, i: int) -> None:
        self.version += 1
        self.used[i] = False
        self.index.pop(self.senders[i], None)
        self.free.append(i)

    def write(self, i: int, plan: NeighbourPlan) -> None:
        self.seq[i], self.t0[i], self.v_max[i] = plan.seq, plan.t0, plan.v_max_mps
        status = plan.status
        self.status[i] = status
        self.gone[i], self.escape[i] = status in _GONE, status == "escape"
        self.ctrl[i] = plan.ctrl

    def write_status(self, i: np.ndarray, status: list[str]) -> None:
        """The statuses of slots ``i`` (k,)."""
        first = status[0]
        if status.count(first) == len(status):  # one for all (the usual batch: all "ok")
            self.status[i] = first
            self.gone[i], self.escape[i] = first in _GONE, first == "escape"
            return
        self.status[i] = status
        self.gone[i] = False if _GONE.isdisjoint(status) else [s in _GONE for s in status]
        self.escape[i] = [s == "escape" for s in status] if "escape" in status else False

    def plan(self, i: int) -> NeighbourPlan:
        b = self.basis
        return NeighbourPlan(self.senders[i], int(self.seq[i]), float(self.t0[i]),
                             self.ctrl[i].copy(), b.horizon_s, b.degree, float(self.v_max[i]),
                             str(self.status[i]))

    def position(self, i: int, t: float) -> np.ndarray:
        """Where slot ``i``'s plan puts its drone at time ``t`` [s]."""
        return self.basis.basis(np.array([t - self.t0[i]]))[0] @ self.ctrl[i]


class NeighbourTable:
    """Newest plan per neighbour and the predictions the planner needs.

    The plans are held in columns, one :class:`_Block` per spline layout: a batch of plans
    is taken with a few array writes (:meth:`offer_columns`) and the predictions of every
    live neighbour come from one basis evaluation (:meth:`prediction_set`)."""

    def __init__(self, own_id: str, stale_after_s: float = 0.5,
                 lost_growth_cap_s: float = 1.5,
                 commitment: tuple[float, float, float] | None = None) -> None:
        self.own_id = own_id
        self.stale_after_s = stale_after_s
        self.lost_growth_cap_s = lost_growth_cap_s
        # (h, offset [m], accel [m/s^2]) of the planners' commitment (PlannerConfig
        # commit_*): a plan ``age`` old is then wrong by at most the sum, over the replans
        # since, of offset + accel * tau^2 / 2 (tau: how far into each newer plan ``now`` is)
        self.commitment = commitment
        self._lock = threading.Lock()
        self._blocks: dict[tuple[int, int, float], _Block] = {}  # by layout
        self._slots: dict[str, tuple[_Block, int]] = {}  # sender -> its block and slot
        self.accepted = 0
        self.dropped_old = 0
        self.dropped_layout = 0  # plans refused: a new layout beyond MAX_LAYOUTS, or one
        # whose spline basis cannot be built
        self.dropped_full = 0  # plans refused: a new sender beyond MAX_NEIGHBOURS
        self._run_start: float | None = None
        # liveliness vanished before anything of it arrived: when [s]
        self._gone: dict[str, float] = {}
        self._far: frozenset[str] = frozenset()  # set aside (set_far) until _far_until [s]
        self._far_until = -math.inf
        self.offered = 0  # plans offered (every path), kept or not
        # the slots of the last batches' senders (a batch's senders come in the same order
        # period after period): (first sender, count) -> (block, its version, senders, slots)
        self._batch_slots: dict[tuple[str, int], tuple[_Block, int, list[str], np.ndarray]] = {}

    def _block(self, degree: int, n_ctrl: int, horizon_s: float) -> _Block | None:
        """The block of this layout; a new one if fewer than MAX_LAYOUTS exist and the
        layout's basis can be built (:meth:`SplineBasis.check`), else None."""
        key = (degree, n_ctrl, horizon_s)
        blk = self._blocks.get(key)
        if blk is None:
            if len(self._blocks) >= MAX_LAYOUTS:
                return None
            basis = SplineBasis(degree, n_ctrl, horizon_s)
            try:
                basis.check()
            except ValueError:
                return None  # every period evaluates every block: it would stop the planning
            blk = self._blocks[key] = _Block(basis)
        return blk

    def _release(self, blk: _Block, i: int) -> None:
        """Free slot ``i`` of ``blk``, and ``blk`` itself once no sender uses it."""
        blk.remove(i)
        if not blk.index:
            b = blk.basis
            self._blocks.pop((b.degree, b.n_ctrl, b.horizon_s), None)

    def run_started(self, t: float) -> None:
        """The run started at ``t`` [s]: drones began to move then, so no start obstacle is
        uncertain by the time before (the first call counts; later ones are ignored)."""
        with self._lock:
            if self._run_start is not None:
                return
            self._run_start = t
            for blk in self._blocks.values():
                n = len(blk.senders)
                early = np.flatnonzero(blk.used[:n] & (blk.seq[:n] < 0) & (blk.t0[:n] < t))
                blk.t0[early] = t

    def offer(self, plan: NeighbourPlan) -> bool:
        """Keep ``plan`` if it is newer than what we have; True if kept."""
        with self._lock:
            self.offered += 1
            return self._offer(plan)

    def offer_many(self, plans: list[NeighbourPlan]) -> list[NeighbourPlan]:
        """:meth:`offer` each of ``plans`` in turn (one lock for all); the plans kept."""
        with self._lock:
            self.offered += len(plans)
            return [plan for plan in plans if self._offer(plan)]

    def set_far(self, senders: list[str], until: float) -> None:
        """The router says ``senders`` are far from this agent (their plans cannot constrain
        it before its next notice): set them aside until ``until`` [s]; the senders of the
        previous notice that are not in this one are taken back."""
        new = frozenset(senders)
        with self._lock:
            for sender in self._far.symmetric_difference(new):
                where = self._slots.get(sender)
                if where is not None:
                    where[0].far[where[1]] = sender in new
            self._far, self._far_until = new, until

    def _take_back(self, sender: str) -> None:  # with the lock held: a plan of it arrived
        self._far = self._far - {sender}

    def offer_columns(self, senders: list[str], seq: np.ndarray, t0: np.ndarray,
                      ctrl: np.ndarray, v_max: np.ndarray, status: list[str],
                      degree: int, horizon_s: float) -> int:
        """:meth:`offer` the plans of one layout given in columns (a batch): ``seq`` (n,),
        ``t0`` (n,) [s], ``ctrl`` (n, n_ctrl, 3) [m], ``v_max`` (n,) [m/s], ``status``;
        every plan is held to the same rules as :meth:`offer`, in order. The usual plan (a
        newer one of a known, live neighbour of this layout) is stored with one array write
        per column for all; the others go through :meth:`offer` one by one. Returns how
        many were kept."""
        n = len(senders)
        seq_in, t0_in, ctrl_in, v_max_in, status_in = seq, t0, ctrl, v_max, status
        with self._lock:
            self.offered += n
            before = self.accepted
            blk = self._blocks.get((degree, ctrl.shape[1], horizon_s))
            known = None if blk is None or not n else self._known_slots(blk, senders)
            rows: np.ndarray | None = None
            i_arr = known
            if known is not None:  # the usual batch: every sender known, each once
                slow = []
            elif blk is None or len(set(senders)) != n:
                slow = list(range(n))
            else:
                idx = list(map(blk.index.get, senders))  # slots (None: not in this block)
                slow = [r for r in range(n) if idx[r] is None]
                rows = np.array([r for r in range(n) if idx[r] is not None], dtype=np.intp)
                seq, t0, ctrl, v_max = seq[rows], t0[rows], ctrl[rows], v_max[rows]
                status = [status[r] for r in rows.tolist()]
                i_arr = np.array([i for i in idx if i is not None], dtype=np.intp)
            if blk is not None and i_arr is not None and len(i_arr):
                newer = seq > blk.seq[i_arr]
                fast = newer & (seq >= 0) & np.isnan(blk.lost_at[i_arr])
                n_fast = int(np.count_nonzero(fast))
                if n_fast < len(i_arr):  # older ones dropped; lost ones plan by plan
                    self.dropped_old += len(i_arr) - int(np.count_nonzero(newer))
                    back = np.flatnonzero(newer & ~fast)
                    slow.extend((back if rows is None else rows[back]).tolist())
                    keep = np.flatnonzero(fast)
                    i_arr, seq, t0, ctrl, v_max = (i_arr[keep], seq[keep], t0[keep],
                                                   ctrl[keep], v_max[keep])
                    status = [status[r] for r in keep.tolist()]
                if n_fast:
                    blk.seq[i_arr], blk.t0[i_arr], blk.v_max[i_arr] = seq, t0, v_max
                    blk.write_status(i_arr, status)
                    blk.ctrl[i_arr] = ctrl
                    if self._far:  # only senders in it are set aside
                        blk.far[i_arr] = False
                        self._far = self._far.difference(senders)
                    self.accepted += n_fast
            if slow:
                for r in sorted(slow):
                    self._offer(NeighbourPlan(senders[r], int(seq_in[r]), float(t0_in[r]),
                                              ctrl_in[r], horizon_s, degree, float(v_max_in[r]),
                                              status_in[r]))
            return self.accepted - before

    def _known_slots(self, blk: _Block, senders: list[str]) -> np.ndarray | None:
        """The slots (k,) in ``blk`` of ``senders`` if every one has one there and none is
        named twice, else None (with the lock held)."""
        key = (senders[0], len(senders))
        hit = self._batch_slots.get(key)
        if hit is not None and hit[0] is blk and hit[1] == blk.version and hit[2] == senders:
            return hit[3]
        if len(set(senders)) != len(senders):
            return None
        idx = list(map(blk.index.get, senders))
        if None in idx:
            return None
        slots = np.array(idx, dtype=np.intp)
        if len(self._batch_slots) >= 8:
            self._batch_slots.clear()
        self._batch_slots[key] = (blk, blk.version, list(senders), slots)
        return slots

    def _offer(self, plan: NeighbourPlan) -> bool:  # with the lock held
        where = self._slots.get(plan.sender)
        if where is not None and plan.seq >= 0:
            # the usual plan: a newer one of a known, live neighbour, same layout, not set
            # aside (what the rules below do with it, without their other cases)
            cur, i = where
            b = cur.basis
            if (plan.seq > cur.seq[i] and plan.sender not in self._far
                    and math.isnan(cur.lost_at[i]) and plan.degree == b.degree
                    and len(plan.ctrl) == b.n_ctrl and plan.horizon_s == b.horizon_s):
                return self._rewrite(cur, i, plan)
        if plan.sender == self.own_id:
            return False
        if plan.seq < 0 and self._run_start is not None and plan.t0 < self._run_start:
            plan = plan._replace(t0=self._run_start)
        if where is not None and plan.seq <= where[0].seq[where[1]]:
            self.dropped_old += 1  # before any block is made for it: an old plan adds nothing
            return False
        if where is None and len(self._slots) >= MAX_NEIGHBOURS:
            self.dropped_full += 1
            return False
        blk = self._block(plan.degree, len(plan.ctrl), plan.horizon_s)
        if blk is None:
            self.dropped_layout += 1
            return False
        if plan.sender in self._far and plan.seq >= 0:
            self._take_back(plan.sender)
        lost_at: float | None = None
        hold: np.ndarray | None = None
        silent = False
        gone_at: float | None = None
        if where is not None:
            cur, i = where
            if not math.isnan(cur.lost_at[i]):
                lost_at = float(cur.lost_at[i])
                hold = cur.hold[i].copy() if cur.has_hold[i] else None
                silent = bool(cur.silent[i])
            elif cur is blk:  # nothing to revive or hold
                return self._rewrite(blk, i, plan)
        else:
            # its liveliness vanished before anything of it arrived
            gone_at = self._gone.pop(plan.sender, None)
        # A live plan revives a lost neighbour only if it was made after the loss: the
        # last plans a dying agent sent can still arrive after its liveliness vanished.
        loss = lost_at if lost_at is not None else gone_at
        if plan.status in _LIVE and (loss is None or plan.t0 > loss):
            lost_at, hold, silent, gone_at = None, None, False, None
        if where is not None and where[0] is blk:
            i = where[1]
        else:  # new, or its layout changed
            if where is not None:
                self._release(*where)
            i = blk.add(plan.sender)
            self._slots[plan.sender] = (blk, i)
        blk.write(i, plan)
        blk.lost_at[i] = np.nan if lost_at is None else lost_at
        blk.has_hold[i] = hold is not None
        if hold is not None:
            blk.hold[i] = hold
        blk.silent[i] = silent
        blk.far[i] = plan.sender in self._far
        if gone_at is not None:  # held where this plan put it when it was lost
            self._lose(blk, i, gone_at)
        self.accepted += 1
        return True

    def _rewrite(self, blk: _Block, i: int, plan: NeighbourPlan) -> bool:
        """Put ``plan`` in its sender's slot ``i`` of ``blk`` (nothing to revive or hold)."""
        blk.write(i, plan)
        blk.far[i] = plan.sender in self._far
        self.accepted += 1
        return True

    def mark_lost(self, sender: str, now: float) -> None:
        """``sender``'s liveliness vanished at ``now`` [s]: hold it where it was predicted."""
        with self._lock:
            where = self._slots.get(sender)
            if where is None:  # nothing of it arrived yet: its first plan is to be held
                self._gone.setdefault(sender, now)
                return
            if math.isnan(where[0].lost_at[where[1]]):
                self._lose(*where, now)

    def _lose(self, blk: _Block, i: int, now: float) -> None:
        blk.lost_at[i] = now
        blk.hold[i] = blk.position(i, now)
        blk.has_hold[i] = True
        t0 = float(blk.t0[i])
        if blk.seq[i] < 0:  # never planned: it could fly only since the run started
            blk.silent[i] = (self._run_start is not None
                             and now - max(t0, self._run_start) > self.stale_after_s)
        else:
            blk.silent[i] = now - t0 > self.stale_after_s

    def mark_alive(self, sender: str) -> None:
        with self._lock:
            self._gone.pop(sender, None)
            where = self._slots.get(sender)
            if where is not None:
                blk, i = where
                blk.lost_at[i] = np.nan
                blk.has_hold[i] = blk.silent[i] = False

    def forget(self, sender: str) -> None:
        """The coordinator says ``sender`` landed and is out of the way."""
        with self._lock:
            where = self._slots.pop(sender, None)
            if where is not None:
                self._release(*where)
            self._gone.pop(sender, None)

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._slots)

    def plan(self, sender: str) -> NeighbourPlan | None:
        """``sender``'s newest plan kept, or None."""
        with self._lock:
            where = self._slots.get(sender)
            return None if where is None else where[0].plan(where[1])

    def lost_plan_ids(self) -> set[str]:
        """The neighbours whose newest plan (a real one, not a start) says ``lost``."""
        with self._lock:
            out: set[str] = set()
            for blk in self._blocks.values():
                n = len(blk.senders)
                hit = blk.used[:n] & (blk.status[:n] == "lost") & (blk.seq[:n] >= 0)
                out.update(blk.senders[i] for i in np.flatnonzero(hit).tolist())
            return out

    def ages(self, now: float) -> dict[str, float]:
        """Age [s] of each neighbour's newest plan at ``now``."""
        with self._lock:
            return {k: now - float(blk.t0[i]) for k, (blk, i) in self._slots.items()}

    def _committed_errors(self, ages: np.ndarray) -> np.ndarray:
        """For each plan age: sum_{i=1..m} offset + accel (age - i h)^2 / 2, m = the replans
        since (closed form, vectorised)."""
        assert self.commitment is not None
        h, offset, accel = self.commitment
        oldest = float(ages.max()) if len(ages) else math.nan
        if math.isfinite(oldest) and math.floor(max(0.0, oldest) / h + 1e-9) == 0:
            # every plan newer than one replan: no error (the usual period; m below is
            # monotone in the age, so the oldest plan's, on the same floats, decides)
            return np.zeros(len(ages))
        m = np.floor(np.maximum(0.0, ages) / h + 1e-9)
        if not np.count_nonzero(m):
            return np.zeros(len(ages))
        m1 = m + 1
        squares = m * ages * ages - ages * h * m * m1 + h * h * m * m1 * (2 * m + 1) / 6
        return m * offset + 0.5 * accel * squares

    def predictions(self, now: float, sample_offsets: np.ndarray) -> list[NeighbourPrediction]:
        """Every neighbour's predicted positions at ``now + sample_offsets`` [s]."""
        return list(self.prediction_set(now, sample_offsets))

    def prediction_set(self, now: float, sample_offsets: np.ndarray,
                       reach: Reach | None = None) -> NeighbourSet:
        """:meth:`predictions` in columns: the live neighbours first, then the fixed
        obstacles (lost or landed). With ``reach`` (:meth:`agent.planner.Planner.reach`),
        a live neighbour whose plan cannot come within it is left out (the spline stays
        inside the box of its control points): it could not shape the plan."""
        times = now + sample_offsets
        n_s = len(times)
        parts = []
        with self._lock:
            for blk in self._blocks.values():
                n = len(blk.senders)
                if n:
                    parts.extend(self._block_predictions(blk, n, now, times, reach))
        if not parts:
            return NeighbourSet.empty(n_s)
        return NeighbourSet.concat(parts)

    def _block_predictions(self, blk: _Block, n: int, now: float, times: np.ndarray,
                           reach: Reach | None) -> list[NeighbourSet]:
        """The live neighbours of ``blk`` (its first ``n`` slots) near ``reach``, then its
        fixed obstacles. The figures every live one needs (extra radius, box) are found
        over all ``n`` slots at once, without a copy of any column."""
        used = blk.used[:n]
        alive = np.isnan(blk.lost_at[:n])  # not lost ...
        alive &= ~blk.gone[:n]  # ... nor lost or landed by its own word
        held = used & ~alive
        n_aside = 0
        if now < self._far_until:  # the router's notice is fresh: its far senders set aside
            aside = used & blk.far[:n]
            n_aside = int(np.count_nonzero(aside & ~held))
            used, held = used & ~aside, held & ~aside
        live_mask = used & alive
        n_live = int(np.count_nonzero(live_mask))
        out = []
        n_s = len(times)
        if not n_live and n_aside:  # only far ones: known, none predicted
            out.append(NeighbourSet([], np.zeros((0, n_s, 3)), np.zeros(0), np.zeros(0, bool),
                                    np.zeros(0, bool), np.zeros(0), n_aside, math.inf))
        if n_live:
            t0_all = blk.t0[:n]
            extra = self._extra(blk, n, now - t0_all, live_mask)
            known = n_live + n_aside
            oldest = float(t0_all.min(where=live_mask, initial=math.inf))
            if reach is not None:
                live_mask = live_mask & reach.keep(*_box(blk.ctrl[:n]), extra)
            live = live_mask.nonzero()[0]
            out.append(self._live_set(blk, live, times, t0_all.take(live), extra.take(live),
                                      blk.ctrl.take(live, axis=0), known, oldest))
        if np.count_nonzero(held):
            out.append(self._fixed_set(blk, held.nonzero()[0].tolist(), now, n_s))
        return out

    def _extra(self, blk: _Block, n: int, age: np.ndarray, live: np.ndarray) -> np.ndarray:
        """The extra radii [m] (n,) of the first ``n`` slots of ``blk`` as live plans
        ``age`` (n,) [s] old (``live``: the slots that are, (n,) bool): the committed error,
        or the speed bound times the age beyond ``stale_after_s``; a start obstacle grows
        like a stale plan, up to ``lost_growth_cap_s``."""
        if self.commitment is not None:
            extra = self._committed_errors(age)
        else:
            extra = np.maximum(0.0, age - self.stale_after_s) * blk.v_max[:n]
        start = live & (blk.seq[:n] < 0)  # start obstacles of live agents whose plans never came
        if np.count_nonzero(start):
            over = age - self.stale_after_s  # beyond the staleness bound [s]
            capped = np.maximum(0.0, np.minimum(over, self.lost_growth_cap_s)) * blk.v_max[:n]
            extra = np.where(start, capped, extra)
        return extra

    def _fixed_set(self, blk: _Block, fixed: list[int], now: float, n_s: int) -> NeighbourSet:
        """The fixed obstacles of ``blk``'s slots ``fixed`` (lost or landed) at ``now`` [s],
        held at ``n_s`` samples; a silent one grows like a stale plan, up to
        ``lost_growth_cap_s``."""
        pos = np.empty((len(fixed), n_s, 3))
        grow = np.zeros(len(fixed))
        for m, i in enumerate(fixed):
            pos[m] = blk.hold[i] if blk.has_hold[i] else blk.position(i, now)
            lost_at = blk.lost_at[i]
            if blk.silent[i] and not math.isnan(lost_at):
                excess = min(now - float(blk.t0[i]) - self.stale_after_s,
                             self.lost_growth_cap_s)
                grow[m] = max(0.0, excess) * float(blk.v_max[i])
        return NeighbourSet([blk.senders[i] for i in fixed], pos, grow,
                            np.zeros(len(fixed), dtype=bool), np.zeros(len(fixed), dtype=bool),
                            np.full(len(fixed), np.nan))

    @staticmethod
    def _live_set(blk: _Block, live: np.ndarray, times: np.ndarray, t0: np.ndarray,
                  extra: np.ndarray, ctrl: np.ndarray, known: int, oldest: float
                  ) -> NeighbourSet:
        """The predicted positions of a block's ``live`` rows at ``times``; none near (all
        left out by the reach): no basis is evaluated, so a sender's plans far away cost
        nothing, whatever their layout."""
        k, n_s = len(live), len(times)
        if not k:
            return NeighbourSet([], np.zeros((0, n_s, 3)), np.zeros(0), np.zeros(0, bool),
                                np.zeros(0, bool), np.zeros(0), known, oldest)
        b = blk.basis.basis((times[None, :] - t0[:, None]).ravel()).reshape(
            k, n_s, blk.basis.n_ctrl)
        ids = [blk.senders[i] for i in live.tolist()]
        return NeighbourSet(ids, np.matmul(b, ctrl), extra, np.full(k, True),
                            blk.escape.take(live), t0, known, oldest)
