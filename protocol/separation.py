"""The closest pair of a set of positions: what the sim, the coordinator's run events and the
dashboard's replay judge separation by (one computation for all of them)."""

from __future__ import annotations

import numpy as np

__all__ = ["min_pair_distance"]


def min_pair_distance(positions: np.ndarray) -> tuple[float, int, int]:
    """Smallest Euclidean distance [m] over all pairs of rows of ``positions`` (n, 3), and
    the pair's rows (i < j); ``inf, -1, -1`` for fewer than two."""
    n = len(positions)
    if n < 2:
        return float("inf"), -1, -1
    d = positions[:, None, :] - positions[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    dist[np.diag_indices(n)] = np.inf
    k = int(np.argmin(dist))
    i, j = divmod(k, n)
    return float(dist[i, j]), min(i, j), max(i, j)
