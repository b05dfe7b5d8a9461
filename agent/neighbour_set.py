"""What the planner knows of its neighbours: predictions at its sample times, one at a time
(:class:`NeighbourPrediction`) or in columns (:class:`NeighbourSet`), and which neighbours
can shape a plan at all (:class:`Reach`). Positions are in metres, world frame."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np


class NeighbourPrediction(NamedTuple):
    """What agent i knows of neighbour j, at the planner's sample times.

    positions: predicted positions [m], shape (n_samples + 1, 3), at now + s*h, s = 0..Np.
    extra_m: uncertainty of that prediction (stale plan) [m], taken wholly by i.
    cooperative: False for a neighbour that no longer plans (lost, landed): a fixed obstacle.
    escaping: its plan was made resolving a deadlock (status ``escape``).

    A named tuple (like agent.neighbours.NeighbourPlan); the agent's loop and the fast
    simulator pass the planner a :class:`NeighbourSet` instead, which gives these on demand.
    """

    id: str
    positions: np.ndarray
    extra_m: float = 0.0
    cooperative: bool = True
    escaping: bool = False


class NeighbourSet:
    """Every neighbour's :class:`NeighbourPrediction` in columns, as the planner takes them
    (:meth:`agent.neighbours.NeighbourTable.prediction_set` makes one per period without a
    tuple per neighbour; a 64-drone swarm's agent has 63 of them).

    ids: the neighbours' ids; positions (n, n_samples + 1, 3) [m]; extra (n,) [m];
    cooperative, escaping (n,) bool (as in :class:`NeighbourPrediction`); t0 (n,) [s]: when
    each cooperative neighbour's plan started (NaN for a fixed obstacle). Iterating or
    indexing gives :class:`NeighbourPrediction` tuples.

    A set made for a :class:`Reach` leaves out the neighbours that cannot shape the plan;
    ``known`` still counts every neighbour and ``oldest_t0`` [s] is the earliest start of
    every cooperative one's plan (inf if none)."""

    __slots__ = (
        "cooperative",
        "escaping",
        "extra",
        "ids",
        "known",
        "oldest_t0",
        "positions",
        "t0",
    )

    def __init__(self, ids: list[str], positions: np.ndarray, extra: np.ndarray,
                 cooperative: np.ndarray, escaping: np.ndarray, t0: np.ndarray,
                 known: int | None = None, oldest_t0: float | None = None) -> None:
        self.ids, self.positions, self.extra = ids, positions, extra
        self.cooperative, self.escaping, self.t0 = cooperative, escaping, t0
        self.known = len(ids) if known is None else known
        if oldest_t0 is None:
            coop = t0[cooperative]
            oldest_t0 = float(coop.min()) if len(coop) else math.inf
        self.oldest_t0 = oldest_t0

    @classmethod
    def of(cls, items: Sequence[NeighbourPrediction] | NeighbourSet,
           n_samples: int = 0) -> NeighbourSet:
        """``items`` as a set (itself if it is one); ``n_samples``: the samples per
        prediction, for an empty set."""
        if isinstance(items, NeighbourSet):
            return items
        if not items:
            return cls.empty(n_samples)
        return cls([nb.id for nb in items], np.stack([nb.positions for nb in items]),
                   np.array([nb.extra_m for nb in items], dtype=float),
                   np.array([nb.cooperative for nb in items], dtype=bool),
                   np.array([nb.escaping for nb in items], dtype=bool),
                   np.full(len(items), np.nan))

    @classmethod
    def empty(cls, n_samples: int) -> NeighbourSet:
        """No neighbours; positions shape (0, n_samples, 3)."""
        return cls([], np.zeros((0, n_samples, 3)), np.zeros(0), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool), np.zeros(0))

    @classmethod
    def concat(cls, parts: Sequence[NeighbourSet]) -> NeighbourSet:
        """The neighbours of every part in order (a lone non-empty part that counts all the
        known neighbours is returned as is, as is a lone part); ``known`` and ``oldest_t0``
        cover every part."""
        if len(parts) == 1:
            return parts[0]
        known = sum(p.known for p in parts)
        oldest = min((p.oldest_t0 for p in parts), default=math.inf)
        full = [p for p in parts if len(p)] or list(parts[:1])
        if len(full) == 1 and full[0].known == known:
            return full[0]
        return cls([i for p in full for i in p.ids],
                   np.concatenate([p.positions for p in full]),
                   np.concatenate([p.extra for p in full]),
                   np.concatenate([p.cooperative for p in full]),
                   np.concatenate([p.escaping for p in full]),
                   np.concatenate([p.t0 for p in full]), known, oldest)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, j: int) -> NeighbourPrediction:
        return NeighbourPrediction(self.ids[j], self.positions[j], float(self.extra[j]),
                                   bool(self.cooperative[j]), bool(self.escaping[j]))

    def __iter__(self) -> Iterator[NeighbourPrediction]:
        return map(self.__getitem__, range(len(self.ids)))


class Reach(NamedTuple):
    """Which neighbours a plan can be shaped by (:meth:`agent.planner.Planner.reach`): the box
    ``lo``..``hi`` [m] around the agent's own predicted positions, and the radii within
    which a neighbour's prediction is looked at (``radius``, in the scaled distance
    ``||d / theta||``: the larger of the conflict and guard radii, plus the neighbour's
    extra radius; ``yield_radius`` [m]: escaping neighbours). A neighbour whose predicted
    positions all lie in a box farther than both is never constrained and never yielded
    to, so the neighbour table skips it (:meth:`keep`)."""

    lo: np.ndarray
    hi: np.ndarray
    theta: np.ndarray
    radius: float
    yield_radius: float

    def keep(self, lo: np.ndarray, hi: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """For neighbours whose predictions lie in the boxes ``lo``..``hi`` (k, 3) [m],
        with extra radii ``extra`` (k,): which may shape the plan (k,) bool."""
        gap = np.maximum(0.0, np.maximum(lo - self.hi, self.lo - hi))  # (k, 3) [m]
        gap2 = np.einsum("kd,kd->k", gap, gap)
        theta = self.theta
        if theta[0] == 1.0 and theta[1] == 1.0 and theta[2] == 1.0:
            scaled2 = gap2  # gap / theta is gap itself (the default)
        else:
            scaled = gap / theta
            scaled2 = np.einsum("kd,kd->k", scaled, scaled)
        r = self.radius + extra + 1e-9
        near = scaled2 < r * r
        if self.yield_radius > 0:  # else no squared gap is below it
            near |= gap2 < self.yield_radius ** 2
        return near
