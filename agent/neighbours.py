"""What an agent knows of its neighbours: the newest plan of each, its age, its liveliness.

Thread-safe: transport callbacks call :meth:`NeighbourTable.offer` on their own threads
(latest value wins); the control loop calls :meth:`NeighbourTable.predictions`.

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
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from itertools import repeat
from typing import NamedTuple

import numpy as np

from agent.bspline import SplineBasis
from agent.planner import NeighbourPrediction

_LIVE = frozenset(("ok", "escape", "fallback", "brake"))  # statuses of a planning agent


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


@dataclass
class _Entry:
    plan: NeighbourPlan
    basis: SplineBasis
    lost_at: float | None = None
    hold: np.ndarray | None = None
    silent: bool = False  # its plan was already stale when its liveliness vanished


def start_obstacle(sender: str, start: np.ndarray, t0: float, alive: bool,
                   n_ctrl: int = 6) -> NeighbourPlan:
    """What is known of a drone before its first plan: it is at ``start`` [m]. Fixed
    (``seq = -2``, ``lost``) while its agent is not alive; uncertain (``seq = -1``, ``hold``,
    growing from ``t0`` like a stale plan) once it is. Its first real plan replaces either."""
    return NeighbourPlan(sender=sender, seq=-1 if alive else -2, t0=t0,
                         ctrl=np.repeat(np.asarray(start, dtype=float)[None, :], n_ctrl, 0),
                         status="hold" if alive else "lost")


class NeighbourTable:
    """Newest plan per neighbour and the predictions the planner needs."""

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
        self._entries: dict[str, _Entry] = {}
        self._bases: dict[tuple[int, int, float], SplineBasis] = {}
        self.accepted = 0
        self.dropped_old = 0
        self._run_start: float | None = None
        # liveliness vanished before anything of it arrived: when [s]
        self._gone: dict[str, float] = {}

    def run_started(self, t: float) -> None:
        """The run started at ``t`` [s]: drones began to move then, so no start obstacle is
        uncertain by the time before (the first call counts; later ones are ignored)."""
        with self._lock:
            if self._run_start is not None:
                return
            self._run_start = t
            for e in self._entries.values():
                if e.plan.seq < 0 and e.plan.t0 < t:
                    e.plan = e.plan._replace(t0=t)

    def offer(self, plan: NeighbourPlan) -> bool:
        """Keep ``plan`` if it is newer than what we have; True if kept."""
        with self._lock:
            return self._offer(plan)

    def offer_many(self, plans: list[NeighbourPlan]) -> list[NeighbourPlan]:
        """:meth:`offer` each of ``plans`` in turn (one lock for all); the plans kept."""
        with self._lock:
            return [plan for plan in plans if self._offer(plan)]

    def _offer(self, plan: NeighbourPlan) -> bool:  # with the lock held
        if plan.sender == self.own_id:
            return False
        if plan.seq < 0 and self._run_start is not None and plan.t0 < self._run_start:
            plan = plan._replace(t0=self._run_start)
        key = (plan.degree, len(plan.ctrl), plan.horizon_s)
        basis = self._bases.get(key)
        if basis is None:
            basis = self._bases[key] = SplineBasis(plan.degree, len(plan.ctrl), plan.horizon_s)
        cur = self._entries.get(plan.sender)
        if cur is not None:
            if plan.seq <= cur.plan.seq:
                self.dropped_old += 1
                return False
            if cur.lost_at is None:  # the usual case: nothing to revive or hold
                cur.plan, cur.basis = plan, basis
                self.accepted += 1
                return True
        lost_at = cur.lost_at if cur is not None else None
        hold = cur.hold if cur is not None else None
        silent = cur.silent if cur is not None else False
        # its liveliness vanished before anything of it arrived
        gone_at = self._gone.pop(plan.sender, None) if cur is None else None
        # A live plan revives a lost neighbour only if it was made after the loss: the
        # last plans a dying agent sent can still arrive after its liveliness vanished.
        loss = lost_at if lost_at is not None else gone_at
        if plan.status in _LIVE and (loss is None or plan.t0 > loss):
            lost_at, hold, silent, gone_at = None, None, False, None
        entry = self._entries[plan.sender] = _Entry(plan, basis, lost_at, hold, silent)
        if gone_at is not None:  # held where this plan put it when it was lost
            self._lose(entry, gone_at)
        self.accepted += 1
        return True

    def mark_lost(self, sender: str, now: float) -> None:
        """``sender``'s liveliness vanished at ``now`` [s]: hold it where it was predicted."""
        with self._lock:
            e = self._entries.get(sender)
            if e is None:  # nothing of it arrived yet: its first plan is to be held
                self._gone.setdefault(sender, now)
                return
            if e.lost_at is None:
                self._lose(e, now)

    def _lose(self, e: _Entry, now: float) -> None:
        e.lost_at = now
        e.hold = self._positions(e, np.array([now]))[0]
        if e.plan.seq < 0:  # never planned: it could fly only since the run started
            e.silent = (self._run_start is not None
                        and now - max(e.plan.t0, self._run_start) > self.stale_after_s)
        else:
            e.silent = now - e.plan.t0 > self.stale_after_s

    def mark_alive(self, sender: str) -> None:
        with self._lock:
            self._gone.pop(sender, None)
            e = self._entries.get(sender)
            if e is not None:
                e.lost_at, e.hold, e.silent = None, None, False

    def forget(self, sender: str) -> None:
        """The coordinator says ``sender`` landed and is out of the way."""
        with self._lock:
            self._entries.pop(sender, None)
            self._gone.pop(sender, None)

    @staticmethod
    def _positions(e: _Entry, times: np.ndarray) -> np.ndarray:
        return e.basis.basis(times - e.plan.t0) @ e.plan.ctrl

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._entries)

    def ages(self, now: float) -> dict[str, float]:
        """Age [s] of each neighbour's newest plan at ``now``."""
        with self._lock:
            return {k: now - e.plan.t0 for k, e in self._entries.items()}

    def _committed_errors(self, ages: np.ndarray) -> np.ndarray:
        """For each plan age: sum_{i=1..m} offset + accel (age - i h)^2 / 2, m = the replans
        since (closed form, vectorised)."""
        assert self.commitment is not None
        h, offset, accel = self.commitment
        m = np.floor(np.maximum(0.0, ages) / h + 1e-9)
        squares = m * ages * ages - ages * h * m * (m + 1) + h * h * m * (m + 1) * (2 * m + 1) / 6
        return m * offset + 0.5 * accel * squares

    def predictions(self, now: float, sample_offsets: np.ndarray) -> list[NeighbourPrediction]:
        """Every neighbour's predicted positions at ``now + sample_offsets`` [s]."""
        times = now + sample_offsets
        out = []
        with self._lock:
            entries = list(self._entries.items())
        live: dict[int, tuple[SplineBasis, list[str], list[NeighbourPlan]]] = {}  # by layout
        for sender, e in entries:
            plan = e.plan
            if e.lost_at is not None or plan.status in ("lost", "landed"):
                hold = e.hold
                if hold is None:
                    hold = self._positions(e, np.array([now]))[0]
                pos = np.repeat(hold[None, :], len(times), 0)
                grow = 0.0
                if e.silent and e.lost_at is not None:
                    excess = min(now - plan.t0 - self.stale_after_s, self.lost_growth_cap_s)
                    grow = max(0.0, excess) * plan.v_max_mps
                out.append(NeighbourPrediction(sender, pos, grow, cooperative=False))
                continue
            group = live.get(id(e.basis))
            if group is None:
                group = live[id(e.basis)] = (e.basis, [], [])
            group[1].append(sender)
            group[2].append(plan)
        for basis, senders, plans in live.values():
            # one basis evaluation for every plan of this layout, and the uncertainties
            n = len(plans)
            t0 = np.fromiter((p.t0 for p in plans), float, n)
            v_max = np.fromiter((p.v_max_mps for p in plans), float, n)
            start = np.fromiter((p.seq < 0 for p in plans), bool, n)
            age = now - t0
            over = age - self.stale_after_s  # beyond the staleness bound [s]
            if self.commitment is not None:
                extra = self._committed_errors(age)
            else:
                extra = np.maximum(0.0, over) * v_max
            if start.any():  # start obstacles of live agents whose plans never came
                capped = np.maximum(0.0, np.minimum(over, self.lost_growth_cap_s)) * v_max
                extra = np.where(start, capped, extra)
            b = basis.basis((times[None, :] - t0[:, None]).ravel()).reshape(n, len(times), -1)
            pos = np.matmul(b, np.stack([p.ctrl for p in plans]))
            escaping = [p.status == "escape" for p in plans]
            out.extend(map(NeighbourPrediction, senders, pos, extra.tolist(), repeat(True),
                           escaping))
        return out
