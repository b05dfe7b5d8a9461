"""The plant's settings from a scenario's ``[plant]`` table and from command-line flags.

Scenario keys, :class:`sim.plant.PlantConfig` fields and flags are one set of names (a flag is
its key with dashes, ``--est-noise`` for ``est_noise_m`` where a unit suffix would only
repeat the help): for example ::

    [plant]
    wind_mps = [1.0, 0.0, 0.0]   # steady wind [m/s, ENU]
    gust_sigma_mps = 1.0         # gusts: OU velocity per drone, std per axis [m/s]
    gust_tau_s = 2.0             # their correlation time [s]
    lag_s = 0.1                  # tracking lag [s]
    est_noise_m = 0.02           # position estimate noise [m]
    seed = 3                     # every random process of the plant

Every bad value raises :class:`protocol.scenario.ScenarioError` naming the file (or
``command line``), the key (or flag) and the value. ``swarm simulate``, ``swarm sim`` and
``swarm up`` take the same flags (:func:`add_plant_arguments`), which override the table.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, replace
from typing import Any

from protocol.scenario import Scenario, ScenarioError, typed_settings
from sim.plant import PlantConfig

__all__ = ["add_plant_arguments", "plant_config_for", "plant_overrides"]

# key -> (lower bound, whether the bound is open, upper bound or None)
_RANGES: dict[str, tuple[float, bool, float | None]] = {
    "kp": (0.0, True, None), "kd": (0.0, False, None), "ki": (0.0, False, None),
    "accel_max_mps2": (0.0, True, None), "accel_noise_mps2": (0.0, False, None),
    "lag_s": (0.0, False, 5.0), "gust_sigma_mps": (0.0, False, 50.0),
    "gust_tau_s": (0.0, True, None), "drag_per_s": (0.0, False, None),
    "est_noise_m": (0.0, False, 10.0), "est_noise_mps": (0.0, False, 10.0),
    "est_bias_m": (0.0, False, 10.0), "est_bias_tau_s": (0.0, True, None),
    "est_dropout": (0.0, False, 0.99), "failsafe_s": (0.0, True, None), "seed": (0.0, False, None),
}

# key -> (flag, metavar, help); every PlantConfig field has one
_FLAGS: dict[str, tuple[str, str, str]] = {
    "wind_mps": ("--wind", "X,Y,Z", "steady wind [m/s, ENU]: X,Y,Z or one speed along +x"),
    "gust_sigma_mps": ("--gust", "M_S", "gust velocity std per axis [m/s] (OU per drone)"),
    "gust_tau_s": ("--gust-tau", "S", "gust correlation time [s] (default 2)"),
    "drag_per_s": ("--drag", "PER_S", "wind velocity -> acceleration [1/s] (default 0.5)"),
    "lag_s": ("--lag", "S", "first-order tracking lag of the acceleration [s] (default 0)"),
    "kp": ("--kp", "PER_S2", "position gain of the vehicles' controller [1/s^2] (default 12)"),
    "kd": ("--kd", "PER_S", "velocity gain [1/s] (default 7)"),
    "ki": ("--ki", "PER_S2", "velocity loop integral gain [1/s^2] (default 0: PD; > 0 "
           "removes the steady wind's offset)"),
    "accel_max_mps2": ("--accel-max", "M_S2", "acceleration authority per axis [m/s^2] "
                       "(default 6)"),
    "accel_noise_mps2": ("--noise", "M_S2", "white acceleration noise std [m/s^2] "
                         "(default 0.02)"),
    "est_noise_m": ("--est-noise", "M", "position estimate white noise std per axis [m]"),
    "est_noise_mps": ("--est-noise-vel", "M_S", "velocity estimate white noise std [m/s]"),
    "est_bias_m": ("--est-bias", "M", "position estimate bias std per axis [m] (OU drift)"),
    "est_bias_tau_s": ("--est-bias-tau", "S", "the bias's time constant [s] (default 60)"),
    "est_dropout": ("--est-dropout", "P", "probability that an estimate update is lost and "
                    "the last estimate repeats (0..0.99)"),
    "failsafe_s": ("--failsafe", "S", "setpoint loss before a drone brakes to a hover [s] "
                   "(default 0.5)"),
    "seed": ("--seed", "N", "seed of the plant's random processes (default: the scenario's "
             "[plant] seed, else 0)"),
}


def _defaults() -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list | tuple) else v
            for k, v in asdict(PlantConfig()).items()}


def _checked(src: str, raw: dict[str, Any], names: dict[str, str]) -> dict[str, Any]:
    """``raw`` typed (:func:`protocol.scenario.typed_settings`) and range-checked; errors
    name ``src`` and the key as ``names`` spells it."""
    typed = typed_settings(src, "plant", raw, _defaults())
    for k, v in typed.items():
        values = v if isinstance(v, tuple) else (v,)
        for x in values:
            if isinstance(x, float) and abs(x) > 1e6:
                raise ScenarioError(f"{src}: {names.get(k, 'plant.' + k)} = {v!r}: too large")
        if k not in _RANGES:
            continue
        lo, open_lo, hi = _RANGES[k]
        if v < lo or (open_lo and v == lo) or (hi is not None and v > hi):
            bound = f"{'>' if open_lo else '>='} {lo:g}" + (f" and <= {hi:g}" if hi else "")
            raise ScenarioError(f"{src}: {names.get(k, 'plant.' + k)} = {v!r}: must be {bound}")
    return typed


def plant_config_for(scenario: Scenario, overrides: dict[str, Any] | None = None
                     ) -> PlantConfig:
    """The plant of ``scenario``: its ``[plant]`` table over the defaults, then
    ``overrides`` (from :func:`plant_overrides`: the flags). The position loop must stay
    stable with its lag (kd > kp lag_s, Routh-Hurwitz of s^2 (lag_s s + 1) + kd s + kp).

    :raises ScenarioError: naming the file or ``command line``, the key and the value.
    """
    table = _checked(scenario.source, dict(scenario.plant), {})
    flags = {k: f"{_FLAGS[k][0]}" for k in _FLAGS}
    over = _checked("command line", dict(overrides or {}), flags)
    cfg = replace(PlantConfig(), **{**table, **over})
    if cfg.lag_s > 0 and not cfg.kd > cfg.kp * cfg.lag_s:
        where, key = (("command line", "--lag") if {"kp", "kd", "lag_s"} & set(over)
                      else (scenario.source, "plant.lag_s"))
        raise ScenarioError(f"{where}: {key} = {cfg.lag_s!r}: the position loop is "
                            f"unstable with kp = {cfg.kp:g}, kd = {cfg.kd:g} (needs kd > "
                            f"kp * lag_s = {cfg.kp * cfg.lag_s:g})")
    return cfg


def _wind(text: str) -> tuple[float, float, float] | float:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z or one number, got {text!r}") from None
    if len(parts) == 1:
        return (parts[0], 0.0, 0.0)
    if len(parts) != 3 or not all(math.isfinite(x) for x in parts):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z or one number, got {text!r}")
    return (parts[0], parts[1], parts[2])


def add_plant_arguments(parser: argparse.ArgumentParser) -> None:
    """The plant's flags (each overrides its ``[plant]`` key; default: not given)."""
    g = parser.add_argument_group("plant (override the scenario's [plant] table)")
    for key, (flag, metavar, text) in _FLAGS.items():
        kind: Any = _wind if key == "wind_mps" else int if key == "seed" else float
        g.add_argument(flag, dest=f"plant_{key}", type=kind, metavar=metavar, help=text,
                       default=None)


def plant_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The plant keys given as flags (parsed by :func:`add_plant_arguments`)."""
    out = {}
    for key in _FLAGS:
        v = getattr(args, f"plant_{key}", None)
        if v is not None:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out
