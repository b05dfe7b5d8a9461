"""The plant: decoupled double integrators (paper eq. 1) tracking position/velocity/acceleration
setpoints, as a PX4-style position controller would.

Frames: local ENU world frame [m]. Arrays: positions and velocities have shape (n, 3).
The plant has no clock of its own: the caller advances it with :meth:`Plant.step`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PlantConfig:
    """Tracking-controller gains and limits of the simulated vehicles."""

    kp: float = 12.0  # position gain [1/s^2]
    kd: float = 7.0  # velocity gain [1/s]
    a_max: float = 6.0  # the airframe's acceleration authority per axis [m/s^2]
    noise_accel_std: float = 0.02  # white acceleration disturbance [m/s^2]
    failsafe_s: float = 0.5  # setpoint loss before braking to a hover [s]
    seed: int = 0


@dataclass
class Plant:
    """All drones' ground-truth states, integrated with semi-implicit Euler."""

    positions: np.ndarray
    config: PlantConfig = field(default_factory=PlantConfig)
    velocities: np.ndarray = field(init=False)
    _sp_p: np.ndarray = field(init=False)
    _sp_v: np.ndarray = field(init=False)
    _sp_a: np.ndarray = field(init=False)
    _sp_time: np.ndarray = field(init=False)
    _hold: np.ndarray = field(init=False)
    _rng: np.random.Generator = field(init=False)
    braking: np.ndarray = field(init=False)  # (n,) bool: in the failsafe at the last step

    def __post_init__(self) -> None:
        self.positions = np.array(self.positions, dtype=float).reshape(-1, 3)
        n = len(self.positions)
        self.velocities = np.zeros((n, 3))
        self._sp_p = self.positions.copy()
        self._sp_v = np.zeros((n, 3))
        self._sp_a = np.zeros((n, 3))
        self._sp_time = np.full(n, -np.inf)
        self._hold = self.positions.copy()
        self._rng = np.random.default_rng(self.config.seed)
        self.braking = np.zeros(n, dtype=bool)

    @property
    def n(self) -> int:
        return len(self.positions)

    def set_setpoint(
        self, i: int, p: np.ndarray, v: np.ndarray, a: np.ndarray, now: float
    ) -> None:
        """Drone ``i`` should track position ``p`` [m], velocity ``v`` [m/s] and feed-forward
        acceleration ``a`` [m/s^2], each shape (3,), from time ``now`` [s] on."""
        self._sp_p[i] = p
        self._sp_v[i] = v
        self._sp_a[i] = a
        self._sp_time[i] = now

    def set_setpoints(self, p: np.ndarray, v: np.ndarray, a: np.ndarray,
                      now: float | np.ndarray) -> None:
        """Every drone's setpoint at once; arrays shape (n, 3); ``now`` [s]: when they were
        commanded (the failsafe timer), one time or one per drone (n,)."""
        self._sp_p[:] = p
        self._sp_v[:] = v
        self._sp_a[:] = a
        self._sp_time[:] = now

    def set_reference(self, idx: np.ndarray, p: np.ndarray, v: np.ndarray,
                      a: np.ndarray) -> None:
        """Move the references of drones ``idx`` (k,) along what they were told to track
        (arrays (k, 3)), without touching when their last command arrived (the failsafe
        timer)."""
        self._sp_p[idx] = p
        self._sp_v[idx] = v
        self._sp_a[idx] = a

    def place(self, i: int, p: np.ndarray) -> None:
        """Teleport drone ``i`` to ``p`` at rest (scenario set-up only)."""
        self.positions[i] = p
        self.velocities[i] = 0.0
        self._hold[i] = p
        self._sp_p[i] = p
        self._sp_v[i] = 0.0
        self._sp_a[i] = 0.0

    def in_failsafe(self, now: float) -> np.ndarray:
        """Boolean mask (n,) of drones whose setpoints are older than the failsafe time."""
        return (now - self._sp_time) > self.config.failsafe_s

    def step(self, dt: float, now: float) -> None:
        """Advance every drone by ``dt`` [s]; ``now`` [s] is the time at the step's start."""
        c = self.config
        lost = self.braking = self.in_failsafe(now)
        # A drone that lost its setpoints brakes to a hover where it is (PX4's offboard loss):
        # pure velocity damping while it is still moving, then it holds where it stopped.
        moving = np.linalg.norm(self.velocities, axis=1) > 0.1
        track = ~lost | moving
        self._hold[track] = self.positions[track]
        p_ref = np.where(lost[:, None], self._hold, self._sp_p)
        v_ref = np.where(lost[:, None], 0.0, self._sp_v)
        a_ff = np.where(lost[:, None], 0.0, self._sp_a)
        a = a_ff + c.kp * (p_ref - self.positions) + c.kd * (v_ref - self.velocities)
        a = np.clip(a, -c.a_max, c.a_max)
        if c.noise_accel_std > 0:
            a = a + self._rng.normal(0.0, c.noise_accel_std, a.shape)
        self.velocities = self.velocities + dt * a
        self.positions = self.positions + dt * self.velocities

    def min_pair_distance(self) -> tuple[float, int, int]:
        """Smallest distance [m] over all pairs, and the pair (i, j); inf for < 2 drones."""
        return min_pair_distance(self.positions)


def min_pair_distance(positions: np.ndarray) -> tuple[float, int, int]:
    """Smallest Euclidean distance over all pairs of rows of ``positions`` (n, 3)."""
    n = len(positions)
    if n < 2:
        return float("inf"), -1, -1
    d = positions[:, None, :] - positions[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    dist[np.diag_indices(n)] = np.inf
    k = int(np.argmin(dist))
    i, j = divmod(k, n)
    return float(dist[i, j]), min(i, j), max(i, j)
