"""The plant: decoupled double integrators (paper eq. 1) tracking position/velocity/acceleration
setpoints, as a PX4-style position controller would, in wind, on its own state estimate.

The one model of the fast simulator, the sim process and the MAVLink emulator. Per drone:

- the position controller: a = a_ff + kp (p_sp - p_est) + kd (v_sp - v_est) + ki integral
  of the velocity loop's error (v_sp + kp/kd (p_sp - p_est) - v_est: PX4's cascade of a
  position P loop on a velocity PID; held within the authority), clipped to the airframe's
  authority ``accel_max_mps2`` per axis; it closes its loop on the *estimate* (as PX4 does
  on its EKF's), so the estimate's error becomes a tracking error of the truth;
- tracking lag: the achieved acceleration follows the command through a first-order lag of
  ``lag_s`` (the attitude and thrust response), exact for any step;
- disturbances: white acceleration noise ``accel_noise_mps2``, and wind: a steady component
  ``wind_mps`` plus gusts, an Ornstein-Uhlenbeck velocity per drone and axis (std
  ``gust_sigma_mps``, correlation time ``gust_tau_s``), pushing with ``drag_per_s`` x the wind
  velocity. The drag of the vehicle's own motion is compensated by its controller (part of
  its feed-forward), the wind's is not: with no integrator (ki = 0, the default), a steady
  wind w leaves a hover offset of drag_per_s w / kp downwind; ki > 0 removes it;
- the state estimate the agent receives (:class:`sim.plant_noise.Estimator`): truth plus a
  drifting bias (OU, ``est_bias_m``, ``est_bias_tau_s``) plus white noise (``est_noise_m``,
  ``est_noise_mps``), with dropouts (``est_dropout``) that repeat the last estimate.

With the default :class:`PlantConfig` (no wind, lag or estimate error) the plant is the
ideal double integrator with kp = 12, kd = 7, 6 m/s^2 and 0.02 m/s^2 of noise, bit for bit.

Frames: local ENU world frame [m]. Arrays: positions and velocities have shape (n, 3).
The plant has no clock of its own: the caller advances it with :meth:`Plant.step`.
Ground truth is :attr:`Plant.positions` / :attr:`Plant.velocities`; what the vehicle reports
is :attr:`Plant.est_positions` / :attr:`Plant.est_velocities`, :attr:`Plant.est_age_s` old.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.separation import min_pair_distance
from sim.plant_noise import GUST, Estimator, OrnsteinUhlenbeck, VehicleNormals

NOISE_BLOCK = 256  # plant steps of acceleration noise drawn at once


def tracking_errors(tracked_from: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """How far [m] true positions ``tracked_from`` were from the positions they tracked,
    ``reference`` (both (..., 3)): :meth:`Plant.tracking_errors` for one step (n, 3) or
    for many stacked (k, n, 3)."""
    d = tracked_from - reference
    return np.sqrt(np.add.reduce(d * d, axis=-1))


@dataclass(frozen=True)
class PlantConfig:
    """The simulated vehicles: controller gains and limits, wind, tracking lag, state
    estimate. Names are the ``[plant]`` scenario keys (:mod:`sim.plant_config`)."""

    kp: float = 12.0  # position gain [1/s^2]
    kd: float = 7.0  # velocity gain [1/s]
    ki: float = 0.0  # velocity loop's integral gain [1/s^2] (PX4's MPC_XY_VEL_I_ACC; 0: PD)
    accel_max_mps2: float = 6.0  # the airframe's acceleration authority per axis [m/s^2]
    accel_noise_mps2: float = 0.02  # white acceleration disturbance, std per axis [m/s^2]
    lag_s: float = 0.0  # first-order lag of the achieved acceleration on the command [s]
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # steady wind [m/s, ENU]
    gust_sigma_mps: float = 0.0  # gust velocity std per axis (OU, per drone) [m/s]
    gust_tau_s: float = 2.0  # the gusts' correlation time [s]
    drag_per_s: float = 0.5  # wind velocity -> acceleration [1/s]
    est_noise_m: float = 0.0  # position estimate white noise, std per axis [m]
    est_noise_mps: float = 0.0  # velocity estimate white noise, std per axis [m/s]
    est_bias_m: float = 0.0  # position estimate bias, stationary std per axis (OU) [m]
    est_bias_tau_s: float = 60.0  # the bias's time constant [s]
    est_dropout: float = 0.0  # probability that an estimate update is lost (repeats) [-]
    failsafe_s: float = 0.5  # setpoint loss before braking to a hover [s]
    seed: int = 0

    @property
    def windy(self) -> bool:
        """Whether any wind (steady or gusts) pushes the drones."""
        return self.drag_per_s > 0 and (self.gust_sigma_mps > 0 or any(self.wind_mps))

    @property
    def ideal_estimate(self) -> bool:
        """Whether the estimate is the truth (no noise, bias or dropouts)."""
        return not (self.est_noise_m > 0 or self.est_noise_mps > 0 or self.est_bias_m > 0
                    or self.est_dropout > 0)


@dataclass
class Plant:
    """All drones' ground-truth states, integrated with semi-implicit Euler, and the state
    estimates their vehicles report."""

    positions: np.ndarray
    config: PlantConfig = field(default_factory=PlantConfig)
    velocities: np.ndarray = field(init=False)
    est_positions: np.ndarray = field(init=False)  # (n, 3) [m]: what each vehicle reports
    est_velocities: np.ndarray = field(init=False)  # (n, 3) [m/s]
    est_age_s: np.ndarray = field(init=False)  # (n,) [s]: how old that estimate is
    _sp_p: np.ndarray = field(init=False)
    _sp_v: np.ndarray = field(init=False)
    _sp_a: np.ndarray = field(init=False)
    _sp_time: np.ndarray = field(init=False)
    _sp_taken: bool = field(init=False)
    _hold: np.ndarray = field(init=False)
    _rng: np.random.Generator = field(init=False)
    braking: np.ndarray = field(init=False)  # (n,) bool: in the failsafe at the last step

    def __post_init__(self) -> None:
        self.positions = np.array(self.positions, dtype=float).reshape(-1, 3)
        n = len(self.positions)
        c = self.config
        self.velocities = np.zeros((n, 3))
        self._sp_p = self.positions.copy()
        self._sp_v = np.zeros((n, 3))
        self._sp_a = np.zeros((n, 3))
        self._sp_time = np.full(n, -np.inf)
        self._sp_taken = False  # the setpoints are a caller's array (take_setpoints)
        self._hold = self.positions.copy()
        self._rng = np.random.default_rng(c.seed)
        self.braking = np.zeros(n, dtype=bool)
        self._tmp = np.zeros((n, 3))  # scratch of step()
        self._since = np.zeros(n)  # scratch of in_failsafe(): setpoint ages [s]
        self._noise_buf = np.zeros((0, n, 3))  # acceleration noise drawn ahead (_noise)
        self._noise_k = 0
        self._accel = np.zeros((n, 3))  # achieved acceleration (the lag's state) [m/s^2]
        self._i_term = np.zeros((n, 3))  # the controller's integral term [m/s^2]
        self._lag_dt, self._lag_alpha = math.nan, 1.0
        self._wind = np.array(c.wind_mps, dtype=float)
        self._windy = c.windy
        self._gust = (OrnsteinUhlenbeck(c.gust_sigma_mps, c.gust_tau_s,
                                        VehicleNormals(c.seed, GUST, n))
                      if c.windy and c.gust_sigma_mps > 0 else None)
        self._estimator = None if c.ideal_estimate else Estimator(
            c.seed, n, noise_m=c.est_noise_m, noise_mps=c.est_noise_mps, bias_m=c.est_bias_m,
            bias_tau_s=c.est_bias_tau_s, dropout=c.est_dropout)
        self.est_age_s = np.zeros(n)
        self._reference = self.positions  # the last step's position reference [m]
        self._tracked_from = self.positions  # the true positions it started from [m]
        self._measure()
        if self._estimator is not None:
            self._estimator.reset(self.positions, self.velocities)
            self._measure()

    @property
    def n(self) -> int:
        return len(self.positions)

    def wind(self) -> np.ndarray:
        """The wind each drone is in now [m/s, ENU], (n, 3): steady plus its gust."""
        if self._gust is None:
            return np.broadcast_to(self._wind, self.positions.shape)
        return self._wind + self._gust.value

    def set_setpoint(
        self, i: int, p: np.ndarray, v: np.ndarray, a: np.ndarray, now: float
    ) -> None:
        """Drone ``i`` should track position ``p`` [m], velocity ``v`` [m/s] and feed-forward
        acceleration ``a`` [m/s^2], each shape (3,), from time ``now`` [s] on."""
        self._own_setpoints()
        self._sp_p[i] = p
        self._sp_v[i] = v
        self._sp_a[i] = a
        self._sp_time[i] = now

    def set_setpoints(self, p: np.ndarray, v: np.ndarray, a: np.ndarray,
                      now: float | np.ndarray) -> None:
        """Every drone's setpoint at once; arrays shape (n, 3); ``now`` [s]: when they were
        commanded (the failsafe timer), one time or one per drone (n,)."""
        self._own_setpoints()
        self._sp_p[:] = p
        self._sp_v[:] = v
        self._sp_a[:] = a
        self._sp_time[:] = now

    def take_setpoints(self, pva: np.ndarray, now: float | np.ndarray) -> None:
        """:meth:`set_setpoints` from one array ``pva`` (n, 3, 3): each drone's position,
        velocity and acceleration rows. The plant keeps ``pva`` itself (no copy): the
        caller hands over a new array each time and never changes it."""
        self._sp_p, self._sp_v, self._sp_a = pva[:, 0], pva[:, 1], pva[:, 2]
        self._sp_taken = True
        self._sp_time[:] = now

    def _own_setpoints(self) -> None:
        """Setpoints of the plant's own to change in place (copies of taken ones)."""
        if self._sp_taken:
            self._sp_p, self._sp_v, self._sp_a = (self._sp_p.copy(), self._sp_v.copy(),
                                                  self._sp_a.copy())
            self._sp_taken = False

    def set_reference(self, idx: np.ndarray, p: np.ndarray, v: np.ndarray,
                      a: np.ndarray) -> None:
        """Move the references of drones ``idx`` (k,) along what they were told to track
        (arrays (k, 3)), without touching when their last command arrived (the failsafe
        timer)."""
        self._own_setpoints()
        self._sp_p[idx] = p
        self._sp_v[idx] = v
        self._sp_a[idx] = a

    def place(self, i: int, p: np.ndarray) -> None:
        """Teleport drone ``i`` to ``p`` at rest (scenario set-up only); its estimate is
        fresh there."""
        self.positions[i] = p
        self.velocities[i] = 0.0
        self._accel[i] = 0.0
        self._i_term[i] = 0.0
        self._hold[i] = p
        self._own_setpoints()
        self._sp_p[i] = p
        self._sp_v[i] = 0.0
        self._sp_a[i] = 0.0
        if self._estimator is not None:
            self._estimator.place(i, np.asarray(p, dtype=float))
            self._measure()

    def in_failsafe(self, now: float) -> np.ndarray:
        """Boolean mask (n,) of drones whose setpoints are older than the failsafe time."""
        return np.greater(np.subtract(now, self._sp_time, out=self._since),
                          self.config.failsafe_s)

    def _noise(self) -> np.ndarray:
        """This step's white acceleration noise (n, 3) [m/s^2]: the next of the generator's
        draws, made :data:`NOISE_BLOCK` steps at a time (the same numbers, in the same
        order, as one draw per step)."""
        k = self._noise_k
        if k == len(self._noise_buf):
            self._noise_buf = self._rng.normal(0.0, self.config.accel_noise_mps2,
                                               (NOISE_BLOCK, *self.positions.shape))
            k = 0
        self._noise_k = k + 1
        return self._noise_buf[k]

    def step(self, dt: float, now: float) -> None:
        """Advance every drone by ``dt`` [s]; ``now`` [s] is the time at the step's start."""
        c = self.config
        p_hat, v_hat = self.est_positions, self.est_velocities  # what the controller knows
        lost = self.braking = self.in_failsafe(now)
        p_ref, v_ref, a_ff = self._references(lost, p_hat, v_hat)
        # a = a_ff + kp (p_ref - p_hat) + kd (v_ref - v_hat), in place (the same floats)
        a = np.subtract(p_ref, p_hat)
        a *= c.kp
        a += a_ff
        a += np.multiply(np.subtract(v_ref, v_hat, out=self._tmp), c.kd, out=self._tmp)
        if c.ki > 0:  # the cascade's velocity error: setpoint v_ref + kp/kd (p_ref - p)
            a = a + self._integral(v_ref - v_hat + (c.kp / max(c.kd, 1e-9)) * (p_ref - p_hat),
                                   dt)
        np.minimum(np.maximum(a, -c.accel_max_mps2, out=a), c.accel_max_mps2, out=a)  # clip
        if c.lag_s > 0:
            a = self._lagged(a, dt).copy()  # the lag's state itself stays as it is
        if c.accel_noise_mps2 > 0:
            a += self._noise()
        if self._windy:
            a += c.drag_per_s * self.wind()
            if self._gust is not None:
                self._gust.advance(dt)
        self._reference, self._tracked_from = p_ref, self.positions
        a *= dt
        self.velocities = self.velocities + a  # new arrays: states handed out stay as read
        self.positions = self.positions + np.multiply(self.velocities, dt, out=self._tmp)
        if self._estimator is not None:
            self._estimator.update(self.positions, self.velocities, dt)
        self._measure()

    def _references(self, lost: np.ndarray, p_hat: np.ndarray,
                    v_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What each drone tracks this step: position [m], velocity [m/s] and acceleration
        feed-forward [m/s^2], each (n, 3). A drone that lost its setpoints (``lost``) brakes
        to a hover where it is (PX4's offboard loss): pure velocity damping while it is
        still moving, then it holds where it stopped."""
        if not np.count_nonzero(lost):  # the usual step: every drone on its setpoint
            self._hold[:] = p_hat
            # the position kept as the step's reference (a copy, unless taken: never
            # changed); the others only read
            return (self._sp_p if self._sp_taken else self._sp_p.copy()), self._sp_v, self._sp_a
        moving = np.linalg.norm(v_hat, axis=1) > 0.1
        track = ~lost | moving
        self._hold[track] = p_hat[track]
        return (np.where(lost[:, None], self._hold, self._sp_p),
                np.where(lost[:, None], 0.0, self._sp_v),
                np.where(lost[:, None], 0.0, self._sp_a))

    def _integral(self, v_err: np.ndarray, dt: float) -> np.ndarray:
        """The integral term [m/s^2] after ``dt`` [s] more of the velocity loop's error
        ``v_err`` [m/s], held within the authority (anti-windup)."""
        a_max = self.config.accel_max_mps2
        self._i_term = np.clip(self._i_term + self.config.ki * dt * v_err, -a_max, a_max)
        return self._i_term

    def _lagged(self, a_cmd: np.ndarray, dt: float) -> np.ndarray:
        """The achieved acceleration after ``dt`` [s] of first-order lag behind ``a_cmd``
        (exact for a command held over the step: 1 - exp(-t / lag_s) of a step by t)."""
        if dt != self._lag_dt:
            self._lag_dt, self._lag_alpha = dt, 1.0 - math.exp(-dt / self.config.lag_s)
        self._accel = self._accel + self._lag_alpha * (a_cmd - self._accel)
        return self._accel

    def _measure(self) -> None:
        """Publish the estimate: the estimator's, or the truth itself when it is ideal."""
        est = self._estimator
        if est is None:
            self.est_positions, self.est_velocities = self.positions, self.velocities
        else:
            self.est_positions, self.est_velocities = est.positions, est.velocities
            self.est_age_s = est.age_s

    def tracked(self) -> tuple[np.ndarray, np.ndarray]:
        """The true positions [m] (n, 3) at the start of the last step and the positions
        they tracked then (setpoints, or failsafe hold points): :meth:`tracking_errors`'
        operands, arrays that no later step changes."""
        return self._tracked_from, self._reference

    def tracking_errors(self) -> np.ndarray:
        """Per drone (n,), how far [m] its true position was from the position it tracked
        (its setpoint, or its failsafe hold point) at the start of the last step."""
        return tracking_errors(self._tracked_from, self._reference)

    def estimate_errors(self) -> np.ndarray:
        """Per drone (n,), how far [m] the reported position estimate is from the truth."""
        if self._estimator is None:
            return np.zeros(self.n)
        d = self.est_positions - self.positions
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    def min_pair_distance(self) -> tuple[float, int, int]:
        """Smallest distance [m] over all pairs, and the pair (i, j); inf for < 2 drones."""
        return min_pair_distance(self.positions)


