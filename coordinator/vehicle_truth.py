"""The safety figures of a swarm without a simulator, from its vehicles' own telemetry.

With real vehicles (or autopilots the swarm does not simulate, ``swarm emulate``) nothing
publishes ground truth: each agent relays its vehicle's state (``agent/<id>/state``, its
estimator's position in the swarm frame, at the agent's setpoint rate). :class:`VehicleTruth`
keeps the newest state of every drone and turns them into a :class:`~protocol.messages.Truth`
the run machine takes like the sim's (``truth_source: "vehicles"`` in the report): positions,
velocities and failsafe flags, the minimum distance over all pairs so far and the violations
of r_min, each counted per sample (a sample is taken whenever some drone's state is newer
than the last sample's). The figures are the telemetry's: an estimate, sampled at the state
rate, not the plant's truth at every step.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.clock import to_ns
from protocol.messages import NO_PAIR_M, State, Truth

__all__ = ["VehicleTruth"]


class VehicleTruth:
    """The newest state of each of ``ids`` and the figures over them; ``r_min`` [m]."""

    def __init__(self, ids: list[str], r_min: float) -> None:
        self.ids = list(ids)
        self.r_min = r_min
        self._index = {a: i for i, a in enumerate(self.ids)}
        n = len(self.ids)
        self._p = np.zeros((n, 3))
        self._v = np.zeros((n, 3))
        self._failsafe = np.zeros(n, dtype=bool)
        self._stamp = np.full(n, -math.inf)  # of each drone's newest state [s]
        self._fresh = False  # a state arrived since the last sample
        self._t0: float | None = None
        self.samples = 0
        self.min_distance = math.inf
        self.violations = 0

    def take(self, msg: State) -> None:
        """A drone's state; an older one than it has is ignored."""
        i = self._index.get(msg.sender)
        t = msg.stamp_ns * 1e-9
        if i is None or t <= self._stamp[i]:
            return
        self._p[i], self._v[i] = msg.position_m, msg.velocity_m_s
        self._failsafe[i] = msg.failsafe
        self._stamp[i] = t
        self._fresh = True

    def truth(self, now: float) -> Truth | None:
        """A new sample at ``now`` [s, wall clock] once every drone has reported and one has
        reported since the last sample; None otherwise."""
        if not self._fresh or not np.isfinite(self._stamp).all():
            return None
        self._fresh = False
        if self._t0 is None:
            self._t0 = now
        d = _min_pair(self._p)
        self.min_distance = min(self.min_distance, d)
        if d < self.r_min:
            self.violations += 1
        self.samples += 1
        return Truth(sender="vehicles", seq=self.samples, stamp_ns=to_ns(now),
                     positions_m=self._p.copy(), velocities_m_s=self._v.copy(),
                     ids=tuple(self.ids), min_distance_m=min(self.min_distance, NO_PAIR_M),
                     violations=self.violations, failsafe=tuple(bool(x) for x in self._failsafe),
                     sim_time_s=now - self._t0)


def _min_pair(p: np.ndarray) -> float:
    if len(p) < 2:
        return math.inf
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())
