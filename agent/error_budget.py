"""The planning margin and the plan-start tolerance derived from the errors a vehicle makes.

A drone is not where its plan says: its position controller tracks the plan with an error
(gusts through drag, a steady wind, a lagging response), and the state the agent plans from
is an estimate (white noise and a slowly drifting bias). :func:`derive_margin` turns the
configured figures (:class:`ErrorBudget`, from a scenario's ``[plant]`` table:
:meth:`ErrorBudget.from_plant_table`) into the margin added to ``r_min`` and the tolerance
within which a plan starts from the previous plan rather than from the estimate
(:meth:`agent.planner.Planner.plan_start`). Units: m, s, m/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from protocol.error_figures import PLANNER_SHARE_M

K_SIGMA = 3.0  # the confidence: 3 standard deviations, one-sided 99.87 % per instant
PIN_MIN_M = 0.05  # the smallest plan-start tolerance, once any error is configured [m]

# the simulated vehicles' defaults (sim.plant.PlantConfig) for keys a [plant] table omits
PLANT_DEFAULTS: dict[str, Any] = {
    "kp": 12.0, "ki": 0.0, "drag_per_s": 0.5, "gust_sigma_mps": 0.0, "gust_tau_s": 2.0,
    "wind_mps": (0.0, 0.0, 0.0), "lag_s": 0.0, "est_noise_m": 0.0, "est_noise_mps": 0.0,
    "est_bias_m": 0.0, "accel_max_mps2": 6.0,
}


@dataclass(frozen=True)
class ErrorBudget:
    """One drone's errors, standard deviations per axis unless said otherwise."""

    track_sigma_m: float = 0.0  # random tracking error (gusts) [m]
    track_offset_m: float = 0.0  # steady tracking offset (a steady wind; the same for all) [m]
    lag_m: float = 0.0  # tracking error of the response's lag [m]
    est_noise_m: float = 0.0  # estimate's white position noise [m]
    est_noise_mps: float = 0.0  # estimate's white velocity noise [m/s]
    est_bias_m: float = 0.0  # estimate's drifting bias [m]

    @property
    def any(self) -> bool:
        """Whether any error is configured."""
        return any(v > 0 for v in (self.track_sigma_m, self.track_offset_m, self.lag_m,
                                   self.est_noise_m, self.est_noise_mps, self.est_bias_m))

    @classmethod
    def from_plant_table(cls, table: Mapping[str, Any], jerk_max: float) -> ErrorBudget:
        """The budget of the vehicles a ``[plant]`` table describes (its keys as
        :class:`sim.plant.PlantConfig` names them; missing keys take its defaults), flying
        plans whose jerk stays below ``jerk_max`` [m/s^3].

        Tracking: a gust force ``drag * gust_sigma`` per axis, slow against the position
        loop, moves a PD controller by force / kp; an integral gain ki attenuates it at the
        gusts' frequency 1 / gust_tau to force / sqrt(kp^2 + (ki gust_tau)^2). A steady wind
        leaves ``drag * |wind| / kp`` with ki = 0 and nothing with an integral. A first-order
        lag ``lag_s`` of the achieved acceleration leaves it ``lag_s * jerk`` behind the
        feed-forward, which the position loop turns into ``lag_s * jerk_max / kp``."""
        t = {**PLANT_DEFAULTS, **dict(table)}
        kp, ki, drag = float(t["kp"]), float(t["ki"]), float(t["drag_per_s"])
        gain = math.hypot(kp, ki * float(t["gust_tau_s"]))
        wind = math.sqrt(sum(float(w) ** 2 for w in t["wind_mps"]))
        return cls(track_sigma_m=drag * float(t["gust_sigma_mps"]) / gain,
                   track_offset_m=drag * wind / kp if ki == 0 else 0.0,
                   lag_m=float(t["lag_s"]) * jerk_max / kp, est_noise_m=float(t["est_noise_m"]),
                   est_noise_mps=float(t["est_noise_mps"]), est_bias_m=float(t["est_bias_m"]))


def authority_needed(table: Mapping[str, Any], a_max: float) -> tuple[float, float, str]:
    """The acceleration per axis [m/s^2] the airframe a ``[plant]`` table describes must
    have to fly plans of acceleration ``a_max`` in its wind, and the authority it has
    (``accel_max_mps2``), with the sum in words: ``a_max + drag (|wind| + K_SIGMA
    gust_sigma)``. A gust force beyond what is left after the plan's own acceleration
    saturates the position loop, and the drone is blown off its plan by far more than any
    margin covers (3 sigma: 99.87 % of instants per axis)."""
    t = {**PLANT_DEFAULTS, **dict(table)}
    drag = float(t["drag_per_s"])
    wind = math.sqrt(sum(float(w) ** 2 for w in t["wind_mps"]))
    gust = float(t["gust_sigma_mps"])
    needed = a_max + drag * (wind + K_SIGMA * gust)
    why = (f"plans' {a_max:g} + drag {drag:g} 1/s x (wind {wind:g} + {K_SIGMA:g} x gusts "
           f"{gust:g} m/s) = {needed:.2f} m/s^2 per axis")
    return needed, float(t["accel_max_mps2"]), why


@dataclass(frozen=True)
class MarginChoice:
    """What :func:`derive_margin` chose: the margin [m] (r_plan = r_min + margin), the
    plan-start tolerance [m] (0: plans start from the estimate), and why, in words."""

    margin_m: float
    pin_tolerance_m: float
    why: str


def derive_margin(budget: ErrorBudget, base_m: float, h: float = 0.2) -> MarginChoice:
    """The margin for ``budget``'s errors, at least ``base_m`` (the configured margin), for
    a planner replanning every ``h`` [s].

    Per drone and axis the true position is off the published plan by a random part of
    standard deviation ``sigma = sqrt(track_sigma^2 + est_noise^2 + est_bias^2)`` (tracking
    and estimate, independent), the steady offset ``track_offset`` and the lag's error
    ``lag`` (:meth:`ErrorBudget.from_plant_table`). Along the line between two
    drones their random parts add to ``sqrt(2) sigma``; the offset and the lag are counted
    once (the same wind, the same direction of flight, for neighbours that come close).
    Hence::

        margin = max(base, PLANNER_SHARE + K_SIGMA sqrt(2) sigma + track_offset + lag)

    with :data:`K_SIGMA` = 3: a pair's separation error stays inside the margin with
    probability 99.87 % at any instant (Gaussian errors, one-sided).

    The plan-start tolerance is the 3-D deviation a drone shows from its own plan without
    being off it: ``K_SIGMA sqrt(3) sqrt(track_sigma^2 + est_noise^2 + (est_noise_mps
    h)^2) + track_offset + lag``, at least :data:`PIN_MIN_M`; 0
    (plans start from the estimate, as with an exact plant) when no error is configured."""
    sigma = math.sqrt(budget.track_sigma_m ** 2 + budget.est_noise_m ** 2
                      + budget.est_bias_m ** 2)
    steady = budget.track_offset_m + budget.lag_m
    needed = PLANNER_SHARE_M + K_SIGMA * math.sqrt(2.0) * sigma + steady
    margin = max(base_m, needed)
    if not budget.any:
        return MarginChoice(margin, 0.0, f"no tracking or estimate error configured: the "
                                         f"margin {margin:.3f} m as set")
    jitter = math.sqrt(budget.track_sigma_m ** 2 + budget.est_noise_m ** 2
                       + (budget.est_noise_mps * h) ** 2)
    pin = max(PIN_MIN_M, K_SIGMA * math.sqrt(3.0) * jitter + steady)
    why = (f"tracking sigma {budget.track_sigma_m:.3f} m, offset {budget.track_offset_m:.3f} "
           f"m, lag {budget.lag_m:.3f} m, estimate noise {budget.est_noise_m:.3f} m, bias "
           f"{budget.est_bias_m:.3f} m: {PLANNER_SHARE_M:g} + {K_SIGMA:g} sqrt(2) "
           f"{sigma:.3f} + {steady:.3f} = {needed:.3f} m (3 sigma, 99.87 %); "
           + (f"margin {margin:.3f} m" if needed > base_m else
              f"the margin {base_m:.3f} m as set covers it"))
    return MarginChoice(margin, pin, why)
