"""The realised errors of a flight, per drone: tracking error (true position vs the setpoint
it tracks) and estimate error (reported estimate vs truth), as p50, p99 and max [m], and the
comparison of those figures with the margin the planner was set up with.

:class:`ErrorStats` keeps a histogram per drone (bins of :data:`BIN_M`, bounded memory for
a sim that runs for hours); a percentile is the upper edge of the bin it falls in (at most
one bin above the exact value), the max is exact.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["BIN_M", "FIGURES", "ErrorStats", "as_report", "margin_warning", "pair_deviation",
           "per_agent_errors", "swarm_errors"]

BIN_M = 0.001  # histogram bin [m]
TOP_M = 2.0  # errors above this share the last bin (the max stays exact) [m]
FIGURES = ("p50", "p99", "max")  # the columns of :meth:`ErrorStats.figures`
FOLD = 500  # samples kept before they are folded into the histograms


class ErrorStats:
    """Per drone, the distribution of one error [m] over the samples :meth:`add` was given
    (kept as they come, folded into the histograms every :data:`FOLD` samples: one numpy
    call per fold instead of several per sample)."""

    def __init__(self, n: int) -> None:
        self._bins = round(TOP_M / BIN_M) + 1
        self._hist = np.zeros((n, self._bins), dtype=np.int64)
        self._max = np.zeros(n)
        self._rows = np.arange(n)
        self._pending: list[np.ndarray] = []
        self._masks: list[np.ndarray] = []
        self._all = np.ones(n, dtype=bool)

    def add(self, err: np.ndarray, mask: np.ndarray | None = None) -> None:
        """One sample per drone, ``err`` (n,) [m] (copied); ``mask`` (n,): only these drones."""
        self._pending.append(np.array(err, dtype=float))
        self._masks.append(self._all if mask is None else np.array(mask, dtype=bool))
        if len(self._pending) >= FOLD:
            self._fold()

    def add_rows(self, errs: np.ndarray) -> None:
        """One sample per row of ``errs`` (steps, n) [m], every drone (kept, not copied:
        the caller does not change it), as :meth:`add` of each row in turn."""
        self._pending.extend(errs)
        self._masks.extend([self._all] * len(errs))
        if len(self._pending) >= FOLD:
            self._fold()

    def _fold(self) -> None:
        if not self._pending:
            return
        err, mask = np.stack(self._pending), np.stack(self._masks)
        self._pending, self._masks = [], []
        k = np.minimum((err * (1.0 / BIN_M)).astype(np.int64), self._bins - 1)
        flat = (self._rows[None, :] * self._bins + k)[mask]
        self._hist += np.bincount(flat, minlength=self._hist.size).reshape(self._hist.shape)
        np.maximum(self._max, np.where(mask, err, 0.0).max(axis=0), out=self._max)

    def count(self) -> np.ndarray:
        """Samples per drone (n,)."""
        self._fold()
        return self._hist.sum(axis=1)

    def figures(self) -> np.ndarray:
        """(n, 3): p50, p99 and max [m] per drone (zeros for a drone without samples)."""
        self._fold()
        n = len(self._rows)
        out = np.zeros((n, 3))
        cum = np.cumsum(self._hist, axis=1)
        total = cum[:, -1]
        for c, q in enumerate((0.50, 0.99)):
            idx = np.argmax(cum >= np.maximum(1, np.ceil(q * total))[:, None], axis=1)
            out[:, c] = np.where(total > 0, (idx + 1) * BIN_M, 0.0)
        out[:, 2] = self._max
        out[:, :2] = np.minimum(out[:, :2], out[:, 2:3])  # a percentile never exceeds the max
        return out


def as_report(figures: np.ndarray) -> dict[str, float]:
    """One drone's row of :meth:`ErrorStats.figures` as report keys (m, rounded to 0.1 mm)."""
    return {name: round(float(x), 4) for name, x in zip(FIGURES, figures, strict=True)}


PLANNER_SHARE_M = 0.05
"""The part of the margin [m] the planner itself uses with an exact plant (sampling between
plan samples, the tilted faces): on the ideal plant the closest pairs of the presets come
within 0.03 m of r_min + 0.15 m. The vehicles' errors must fit in the rest."""


def pair_deviation(tracking: np.ndarray, figure: str = "p99") -> float:
    """How far [m] the two drones with the largest tracking errors (``figure`` of
    :data:`FIGURES`, per drone rows (n, 3) of :meth:`ErrorStats.figures`) may together be off
    their plans: the separation the pair can lose relative to what was planned. Their errors
    are independent, so they add as a root sum of squares (as in
    :func:`agent.error_budget.derive_margin`); each is a 3-D error, which bounds its part
    along the line between the two."""
    col = np.sort(np.asarray(tracking, dtype=float)[:, FIGURES.index(figure)])[::-1]
    return float(np.hypot(*col[:2])) if len(col) >= 2 else float(col.sum())


def margin_warning(tracking: np.ndarray, estimate: np.ndarray, margin_m: float,
                   ids: list[str] | tuple[str, ...], figure: str = "p99") -> str | None:
    """One warning line when the realised errors exceed what the planner's margin
    (:attr:`agent.planner_config.PlannerConfig.margin`, [m]) was set for, else None.

    The planner keeps plans r_min + margin apart and itself uses :data:`PLANNER_SHARE_M` of
    the margin, so two drones stay r_min apart while their true positions together stray at
    most the rest from their plans: the two largest tracking errors at ``figure`` (``"p99"``:
    99 % of the time; ``"max"``: always), combined by :func:`pair_deviation`, must stay
    within it. The tracking error is the truth against the setpoint it
    tracks; the controller flies on the estimate, so it contains the estimate's error too
    (``estimate``, (n, 3) like ``tracking``, is named in the line for the reader)."""
    lost = pair_deviation(tracking, figure)
    room = margin_m - PLANNER_SHARE_M
    if lost <= room:
        return None
    col = FIGURES.index(figure)
    worst = np.argsort(np.asarray(tracking)[:, col])[::-1][:2]
    names = ", ".join(f"{ids[i]} {tracking[i, col]:.3f} m" for i in worst)
    est = float(np.max(np.asarray(estimate)[:, col])) if len(estimate) else 0.0
    return (f"warning: tracking error {figure} of the two worst drones ({names}) adds up to "
            f"{lost:.3f} m, more than the {room:.3f} m the planner's margin {margin_m:.3f} m "
            f"leaves for it (estimate error {figure} up to {est:.3f} m): separation below "
            f"r_min is possible")


def per_agent_errors(tracking: np.ndarray, estimate: np.ndarray, i: int) -> dict[str, Any]:
    """Drone ``i``'s report keys: ``tracking_error_m`` and ``estimate_error_m``."""
    return {"tracking_error_m": as_report(tracking[i]),
            "estimate_error_m": as_report(estimate[i])}


def swarm_errors(tracking: np.ndarray, estimate: np.ndarray) -> dict[str, Any]:
    """The report's swarm-wide keys: per figure, the worst drone's value."""
    def worst(f: np.ndarray) -> dict[str, float]:
        return as_report(f.max(axis=0) if len(f) else np.zeros(3))
    return {"tracking_error_m": worst(tracking), "estimate_error_m": worst(estimate)}
