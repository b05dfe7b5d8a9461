"""Drones that make no progress toward their goals, from the ground truth.

A drone is *stuck* once it has not come :data:`PROGRESS_M` closer to its goal for
:data:`STUCK_AFTER_S` while not within the arrival tolerance of it, however close it is.
:class:`StuckWatch` is the one detector: the coordinator feeds it every ground truth it
takes (and reports each stuck drone in a line, in its run status and in the report), the
fast simulator its 10 Hz samples (its report). Each episode says since when (the drone's
last progress), where, how far from its goal, what holds it (the drones near it, whether
they are at their goals, the faces of the box it is near) and, from the caller, what the
agent said (its status, conflicts, the blocker it names).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["MAX_EPISODES", "PROGRESS_M", "STUCK_AFTER_S", "StuckWatch", "parse_stuck_status",
           "stuck_status", "stuck_text"]

STUCK_AFTER_S = 3.0  # no progress for this long [s] ...
PROGRESS_M = 0.05  # ... means not this much closer to the goal [m]
MAX_EPISODES = 200  # episodes kept (bounded memory; the count goes on)
MAX_NEAR = 4  # neighbours named per episode, closest first
STATUS_PREFIX = "stuck: "


class StuckWatch:
    """Watches ``ids``' ground-truth positions against their goals.

    ``near_m`` [m]: a drone closer than this to a stuck one is named as holding it (twice
    the planning radius: a neighbour it can be in conflict with); ``bounds`` (min, max
    corners [m]): a face closer than ``near_m / 2`` is named too. ``tolerance`` [m]: the
    arrival tolerance.
    """

    def __init__(self, ids: Sequence[str], tolerance: float, near_m: float,
                 bounds: tuple[Any, Any] | None = None) -> None:
        n = len(ids)
        self.ids = list(ids)
        self.tolerance, self.near_m = tolerance, near_m
        self.bounds = None if bounds is None else (np.asarray(bounds[0], dtype=float),
                                                   np.asarray(bounds[1], dtype=float))
        self._ref_t = np.full(n, np.nan)  # when each last made progress [s] (nan: not watched)
        self._ref_d = np.full(n, np.inf)  # its goal distance then [m]
        self._goals = np.full((n, 3), np.nan)
        self._open: dict[int, dict[str, Any]] = {}  # drone -> its open episode
        self.episodes: list[dict[str, Any]] = []
        self.count = 0  # episodes opened (also those beyond MAX_EPISODES)

    def update(self, t: float, positions: Any, goals: Any, watch: Any = None,
               context: Callable[[int], dict[str, Any]] | None = None) -> list[dict[str, Any]]:
        """Take the positions (n, 3) [m] at ``t`` [s] against ``goals`` (n, 3); ``watch``
        (n,) bool: the drones to watch (the others, e.g. lost ones, are forgotten);
        ``context(i)``: the caller's facts about drone ``i`` for a new episode. Returns the
        episodes that began now."""
        p, g = np.asarray(positions, dtype=float), np.asarray(goals, dtype=float)
        d = np.linalg.norm(p - g, axis=1)
        watched = np.ones(len(d), dtype=bool) if watch is None else np.asarray(watch, dtype=bool)
        fresh = ~watched | np.isnan(self._ref_t) | np.any(g != self._goals, axis=1)
        moved = d < self._ref_d - PROGRESS_M
        arrived = d <= self.tolerance
        reset = fresh | moved | arrived
        self._ref_t[reset], self._ref_d[reset] = t, d[reset]
        self._ref_t[~watched] = np.nan
        self._goals = g.copy()
        for i in np.flatnonzero(reset).tolist():
            ep = self._open.pop(i, None)
            if ep is not None:
                ep["until_s"] = round(t, 2)
        began = []
        late = watched & ~reset & (t - self._ref_t >= STUCK_AFTER_S - 1e-9)  # (sample times)
        for i in np.flatnonzero(late).tolist():
            if i not in self._open:
                ep = self._episode(i, t, p, g, d, context)
                self._open[i] = ep
                self.count += 1
                if len(self.episodes) < MAX_EPISODES:
                    self.episodes.append(ep)
                began.append(ep)
        return began

    def _episode(self, i: int, t: float, p: np.ndarray, g: np.ndarray, d: np.ndarray,
                 context: Callable[[int], dict[str, Any]] | None) -> dict[str, Any]:
        """A new episode of drone ``i`` (its figures at ``t``)."""
        gap = np.linalg.norm(p - p[i], axis=1)
        gap[i] = np.inf
        near = [j for j in np.argsort(gap, kind="stable")[:MAX_NEAR].tolist()
                if gap[j] < self.near_m]
        faces = []
        if self.bounds is not None:
            for k, axis in enumerate("xyz"):
                if p[i, k] - self.bounds[0][k] < self.near_m / 2:
                    faces.append(f"{axis} min")
                if self.bounds[1][k] - p[i, k] < self.near_m / 2:
                    faces.append(f"{axis} max")
        return {
            "id": self.ids[i], "since_s": round(float(self._ref_t[i]), 2),
            "detected_s": round(t, 2), "until_s": None,
            "position_m": p[i].round(3).tolist(), "goal_distance_m": round(float(d[i]), 3),
            "near": [{"id": self.ids[j], "distance_m": round(float(gap[j]), 3),
                      "at_its_goal": bool(d[j] <= self.tolerance)} for j in near],
            "box": faces,
            **(context(i) if context is not None else {}),
        }

    def stuck_now(self) -> list[dict[str, Any]]:
        """The open episodes (drones stuck now), by drone order."""
        return [self._open[i] for i in sorted(self._open)]


def stuck_text(ep: dict[str, Any]) -> str:
    """One episode in words: ``"a3 stuck since 4.2 s at [0.1, 0.5, 1.0], 0.16 m from its
    goal; near a5 0.47 m (at its goal); held a2 0.52 m (lost); box z min; reports blocked
    by a2"``: ``held`` (from the caller) are drones nobody moves, where the swarm holds
    them."""
    parts = [f"{ep['id']} stuck since {ep['since_s']:.1f} s at {ep['position_m']}, "
             f"{ep['goal_distance_m']:.2f} m from its goal"]
    if ep["near"]:
        parts.append("near " + ", ".join(
            f"{n['id']} {n['distance_m']:.2f} m{' (at its goal)' if n['at_its_goal'] else ''}"
            for n in ep["near"]))
    if ep.get("held"):
        parts.append("held " + ", ".join(f"{h['id']} {h['distance_m']:.2f} m ({h['state']})"
                                         for h in ep["held"]))
    if ep["box"]:
        parts.append("box " + ", ".join(ep["box"]))
    if ep.get("blocked_by"):
        parts.append(f"reports blocked by {ep['blocked_by']}")
    if ep.get("status"):
        parts.append(f"status {ep['status']}, {ep.get('conflicts', 0)} conflicts")
    if ep.get("until_s") is not None:
        parts.append(f"moving again at {ep['until_s']:.1f} s")
    return "; ".join(parts)


def stuck_status(episodes: Sequence[dict[str, Any]], most: int = 8) -> str:
    """The run status message of the drones stuck now: ``"stuck: a3 since 4.2 s (0.16 m
    from its goal, near a5) | a7 since ..."``, or ``""``."""
    if not episodes:
        return ""
    items = []
    for ep in episodes[:most]:
        near = f", near {', '.join(n['id'] for n in ep['near'])}" if ep["near"] else ""
        items.append(f"{ep['id']} since {ep['since_s']:.1f} s ({ep['goal_distance_m']:.2f} m "
                     f"from its goal{near})")
    more = f" | {len(episodes) - most} more" if len(episodes) > most else ""
    return STATUS_PREFIX + " | ".join(items) + more


_ITEM = re.compile(r"^([A-Za-z0-9_-]{1,32}) since ")


def parse_stuck_status(message: str) -> list[tuple[str, str]]:
    """(id, text) of each drone a :func:`stuck_status` message names, else ``[]``."""
    if not message.startswith(STATUS_PREFIX):
        return []
    out = []
    for item in message[len(STATUS_PREFIX):].split(" | "):
        m = _ITEM.match(item)
        if m:
            out.append((m.group(1), f"{m.group(1)} stuck {item[len(m.group(1)) + 1:]}"))
    return out
