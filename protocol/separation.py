"""The closest pair of a set of positions: what the sim, the coordinator's run events and the
dashboard's replay judge separation by (one computation for all of them), and
:class:`CloseApproaches`, the same judgement at every step of points that move a little at
a time, without measuring every pair at every step."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CloseApproaches", "min_pair_distance"]


def _distances(positions: np.ndarray) -> np.ndarray:
    """(n, n) Euclidean distances [m] between the rows of ``positions`` (n, 3); the diagonal
    inf."""
    d = positions[:, None, :] - positions[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    dist.reshape(-1)[:: len(positions) + 1] = np.inf  # the diagonal
    return dist


def min_pair_distance(positions: np.ndarray) -> tuple[float, int, int]:
    """Smallest Euclidean distance [m] over all pairs of rows of ``positions`` (n, 3), and
    the pair's rows (i < j); ``inf, -1, -1`` for fewer than two."""
    n = len(positions)
    if n < 2:
        return float("inf"), -1, -1
    dist = _distances(positions)
    k = int(np.argmin(dist))
    i, j = divmod(k, n)
    return float(dist[i, j]), min(i, j), max(i, j)


class CloseApproaches:
    """At every step of points that move (rows of positions (n, 3) [m]), the closest pair
    if it is closer than a bound (:meth:`below`), exactly what :func:`min_pair_distance`
    would say then, for a fraction of its cost: every pair is measured once, the pairs
    within the bound plus ``skin_m`` are kept, and only those are measured until some point
    has moved ``skin_m / 2`` from where it was then (no other pair can have come within the
    bound before that), or the bound changed by more than the skin, when every pair is
    measured again. Up to ``all_pairs`` pairs, every pair is kept for good and measured at
    every step (that costs no more than finding which points moved)."""

    def __init__(self, skin_m: float = 0.5, all_pairs: int = 256) -> None:
        self.skin_m, self.all_pairs = skin_m, all_pairs
        self.rebuilds = 0  # times every pair was measured
        self._bound = -math.inf  # the bound the kept pairs were chosen for [m]
        self._at = np.zeros((0, 3))  # the positions they were chosen at
        self._i = self._j = np.zeros(0, dtype=np.intp)  # the kept pairs (i < j), in order
        self._every = False  # every pair kept and measured at every step (few points)
        self._every_pairs = (self._i, self._j)  # closest_each's pairs (i < j)

    def below(self, positions: np.ndarray, bound: float) -> tuple[float, int, int] | None:
        """The closest pair of ``positions`` (distance [m], i < j) if it is closer than
        ``bound`` [m], else None."""
        if len(positions) < 2:
            return None
        if len(positions) != len(self._at) or (not self._every and (
                bound > self._bound or bound < self._bound - self.skin_m
                or self._moved(positions))):
            self._choose(positions, bound)
        if not len(self._i):
            return None
        d = positions.take(self._i, axis=0) - positions.take(self._j, axis=0)
        d2 = np.einsum("ij,ij->i", d, d)  # as min_pair_distance sums, to the last bit
        k = int(np.argmin(d2))
        dist = math.sqrt(float(d2[k]))
        if dist >= bound:
            return None
        return dist, int(self._i[k]), int(self._j[k])

    def closest_each(self, steps: np.ndarray) -> tuple[list[float], list[int], list[int]] | None:
        """For few points (every pair within ``all_pairs``): the closest pair at each of
        ``steps`` (k, n, 3) [m] at once, as distances [m] and the pairs' rows (i < j), each
        a list of k, the same numbers :meth:`below` finds step by step; None for more
        points (then :meth:`below` step by step)."""
        n = steps.shape[1]
        if n < 2 or n * (n - 1) // 2 > self.all_pairs:
            return None
        if len(self._every_pairs[0]) != n * (n - 1) // 2:
            self._every_pairs = np.triu_indices(n, 1)
        pi, pj = self._every_pairs
        d = steps[:, pi] - steps[:, pj]
        d2 = np.einsum("kpd,kpd->kp", d, d)  # each row as below() sums it, to the last bit
        best = np.argmin(d2, axis=1)
        dist = np.sqrt(d2[np.arange(len(best)), best])
        return dist.tolist(), pi.take(best).tolist(), pj.take(best).tolist()

    def _moved(self, positions: np.ndarray) -> bool:
        """Whether some point moved half the skin (or more) since the pairs were chosen."""
        off = positions - self._at
        return float(np.maximum.reduce(np.add.reduce(off * off, axis=1))) * 4.0 >= self.skin_m ** 2

    def _choose(self, positions: np.ndarray, bound: float) -> None:
        self.rebuilds += 1
        n = len(positions)
        self._at = np.array(positions, dtype=float)
        self._every = n * (n - 1) // 2 <= self.all_pairs
        if self._every:  # every pair, kept for good
            self._i, self._j = np.triu_indices(n, 1)
            return
        self._bound = bound
        near = _distances(self._at) < bound + self.skin_m
        self._i, self._j = np.nonzero(np.triu(near, 1))
