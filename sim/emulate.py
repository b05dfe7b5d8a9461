"""`swarm emulate`: the autopilots of a scenario's drones, and nothing else.

N PX4-like autopilots (:mod:`sim.mavlink_emulator`) in one process, flying the scenario's
plant (its ``[plant]`` table and the plant flags, :mod:`sim.plant_config`) in real time: no
Zenoh, no ground truth on the network, as the vehicles of a real swarm would be. Drone ``i``
(scenario order) is MAVLink system ``1 + i``:

- its onboard link sends to UDP ``127.0.0.1:<base + i>`` (14540 + i), where its agent's
  MAVSDK listens (``--mavlink udpin://127.0.0.1:<base + i>``);
- its ground station link sends to UDP ``127.0.0.1:<gcs port>`` (14550), where MAVProxy
  (``--master=udpin:127.0.0.1:14550``) or QGroundControl listens; all vehicles share it;
- it sits landed on the floor of the scenario's bounds under its start, and its estimator's
  local origin lies ``--ekf-origin-offset`` metres from there (default 30; 0: where it sits),
  a different place per vehicle (:func:`sim.mavlink_emulator.ekf_origins`);
- its GPS positions are in the swarm's frame, whose ENU origin is the geodetic point
  ``--swarm-origin`` (:mod:`protocol.geodetic`).

``--truth-log FILE``: the plant's ground truth as JSON lines, for tests: a header line
(``scenario``, ``ids``, ``r_min_m``, ``swarm_origin``, ``ekf_origins_m``), one line per
``--truth-hz`` tick (``t_s`` since start, ``positions_m``, ``velocities_m_s``, ``armed``,
``modes``, ``battery_remaining`` (each pack's charge left, a fraction), ``min_distance_m``
now) and, at exit, a summary (``min_distance_m`` over the run
and ``violations``: plant steps with some pair closer than r_min).

Prints ``emulate ready`` once every vehicle is served; stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from protocol.geodetic import (
    DEFAULT_SWARM_ORIGIN,
    GeoPoint,
    add_swarm_origin_argument,
    enu_to_geodetic,
)
from protocol.scenario import Scenario, resolve_scenario
from protocol.separation import min_pair_distance
from protocol.signals import stop_on_signals
from sim.mavlink_emulator import EmulatedSwarm, EmulatorConfig, ekf_origins
from sim.plant import Plant
from sim.plant_config import add_plant_arguments, plant_config_for, plant_overrides
from sim.px4_battery import BatteryConfig

__all__ = ["EmulateConfig", "TruthLog", "main", "run"]

log = logging.getLogger("swarm.emulate")


@dataclass(frozen=True)
class EmulateConfig:
    """What ``swarm emulate`` serves; see the module's description."""

    scenario: str
    base_port: int = 14540
    gcs_port: int | None = 14550
    swarm_origin: GeoPoint = DEFAULT_SWARM_ORIGIN
    ekf_origin_offset_m: float = 30.0
    step_hz: float = 100.0
    truth_hz: float = 20.0
    truth_log: str | None = None
    battery_mah: float = BatteryConfig.capacity_mah
    plant_overrides: tuple[tuple[str, Any], ...] = ()


class TruthLog:
    """The plant's ground truth as JSON lines on ``out`` (see the module's description);
    :meth:`step` after every plant step, under the swarm's lock."""

    def __init__(self, out: IO[str], swarm: EmulatedSwarm, scenario: Scenario,
                 every_s: float, header: dict[str, Any]) -> None:
        self._out = out
        self._swarm = swarm
        self._r_min = scenario.r_min
        self._every = every_s
        self._t0: float | None = None
        self._next = -math.inf
        self.min_distance = math.inf
        self.violations = 0
        self._write({"scenario": scenario.name, "ids": [a.id for a in scenario.agents],
                     "r_min_m": scenario.r_min, **header})

    def _write(self, record: dict[str, Any]) -> None:
        self._out.write(json.dumps(record) + "\n")
        self._out.flush()

    def step(self, t: float) -> None:
        plant = self._swarm.plant
        d, _, _ = min_pair_distance(plant.positions)
        self.min_distance = min(self.min_distance, d)
        if d < self._r_min:
            self.violations += 1
        if self._t0 is None:
            self._t0 = t
        if t < self._next:
            return
        self._next = t + self._every
        ems = self._swarm.emulators
        self._write({
            "t_s": round(t - self._t0, 4),
            "positions_m": np.round(plant.positions, 4).tolist(),
            "velocities_m_s": np.round(plant.velocities, 4).tolist(),
            "armed": [em.armed for em in ems], "modes": [em.mode.name for em in ems],
            "battery_remaining": [round(em.vehicle.battery.remaining, 5) for em in ems],
            "min_distance_m": round(d, 4)})

    def close(self) -> None:
        self._write({"summary": True, "min_distance_m": self.min_distance,
                     "violations": self.violations})


def _ground(scenario: Scenario) -> np.ndarray:
    """Where each drone sits landed [m, ENU]: under its start, on the bounds' floor."""
    p = np.array([a.start for a in scenario.agents], dtype=float)
    p[:, 2] = float(scenario.bounds_min[2])
    return p


def run(cfg: EmulateConfig) -> int:
    """Serve the autopilots until SIGINT/SIGTERM (main thread: installs signal handlers)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    scenario = resolve_scenario(cfg.scenario)
    plant_cfg = plant_config_for(scenario, dict(cfg.plant_overrides))
    ground = _ground(scenario)
    origins = ekf_origins(ground, cfg.ekf_origin_offset_m)
    plant = Plant(ground.copy(), plant_cfg)
    config = EmulatorConfig(swarm_origin=cfg.swarm_origin,
                            battery=BatteryConfig(capacity_mah=cfg.battery_mah))
    out = open(cfg.truth_log, "w") if cfg.truth_log else None
    truth: TruthLog | None = None
    swarm = EmulatedSwarm(plant, scenario.n, cfg.base_port, origins_enu=list(origins),
                          step_hz=cfg.step_hz, config=config, gcs_port=cfg.gcs_port,
                          on_step=lambda t: truth.step(t) if truth is not None else None)
    try:
        if out is not None:
            truth = TruthLog(out, swarm, scenario, 1.0 / cfg.truth_hz, {
                "swarm_origin": list(cfg.swarm_origin),
                "ekf_origins_m": np.round(origins, 4).tolist()})
        with stop_on_signals() as stop:
            swarm.start()
            _announce(cfg, scenario, origins)
            stop.wait()
    finally:
        swarm.close()
        if truth is not None:
            truth.close()
        if out is not None:
            out.close()
    dropped = sum(em.drops.total for em in swarm.emulators)
    if truth is not None:
        print(f"emulate stopped: min distance {truth.min_distance:.3f} m, "
              f"{truth.violations} violations, {dropped} MAVLink messages dropped", flush=True)
    else:
        print(f"emulate stopped: {dropped} MAVLink messages dropped", flush=True)
    return 0


def _announce(cfg: EmulateConfig, scenario: Scenario, origins: np.ndarray) -> None:
    for i, a in enumerate(scenario.agents):
        lat, lon, alt = enu_to_geodetic(origins[i], cfg.swarm_origin)
        print(f"emulate {a.id}: system {1 + i}, onboard udp 127.0.0.1:{cfg.base_port + i}, "
              f"EKF origin {lat:.7f},{lon:.7f},{alt:.2f} "
              f"({origins[i][0]:.1f}, {origins[i][1]:.1f}, {origins[i][2]:.1f} m ENU)",
              flush=True)
    gcs = "no ground station link" if cfg.gcs_port is None else \
        f"ground station udp 127.0.0.1:{cfg.gcs_port}"
    print(f"emulate ready: {scenario.name}, {scenario.n} vehicles, {gcs}, swarm origin "
          f"{','.join(str(x) for x in cfg.swarm_origin)}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="swarm emulate",
        description="Run a scenario's drones as PX4-like MAVLink autopilots in one process, "
        "and nothing else: drone i is system 1+i, sends to its agent on UDP BASE+i and to a "
        "ground station on UDP GCS_PORT. Prints 'emulate ready' once up.")
    p.add_argument("scenario", help="preset, generator (antipodal:N, random:N:SEED) or .toml")
    p.add_argument("--base-port", type=int, default=14540, metavar="BASE",
                   help="UDP port of drone 0's onboard link (default 14540)")
    p.add_argument("--gcs-port", type=int, default=14550,
                   help="UDP port a ground station listens on (default 14550; 0: none)")
    add_swarm_origin_argument(p)
    p.add_argument("--ekf-origin-offset", type=float, default=30.0, metavar="M",
                   help="each vehicle's estimator origin lies M metres from where it sits, "
                   "in a direction of its own (default 30; 0: where it sits)")
    p.add_argument("--step-hz", type=float, default=100.0, help="plant rate (default 100)")
    p.add_argument("--truth-log", metavar="FILE", help="write the ground truth as JSON lines")
    p.add_argument("--truth-hz", type=float, default=20.0, help="truth log rate (default 20)")
    p.add_argument("--battery-mah", type=float, default=BatteryConfig.capacity_mah,
                   metavar="MAH", help="each vehicle's battery capacity (default %(default)g "
                   "mAh; hovering draws about 14 A)")
    add_plant_arguments(p)
    args = p.parse_args(argv)
    if not args.step_hz >= 50 or not 0 < args.truth_hz <= args.step_hz:
        p.error("--step-hz must be >= 50 and --truth-hz in (0, step-hz]")
    if not 0 <= args.ekf_origin_offset <= 10000:
        p.error("--ekf-origin-offset must be in [0, 10000] m")
    if not 1 <= args.battery_mah <= 1e6:
        p.error("--battery-mah must be in [1, 1e6] mAh")
    if args.truth_log:
        Path(args.truth_log).parent.mkdir(parents=True, exist_ok=True)
    cfg = EmulateConfig(scenario=args.scenario, base_port=args.base_port,
                        gcs_port=args.gcs_port or None, swarm_origin=args.swarm_origin,
                        ekf_origin_offset_m=args.ekf_origin_offset, step_hz=args.step_hz,
                        truth_hz=args.truth_hz, truth_log=args.truth_log,
                        battery_mah=args.battery_mah,
                        plant_overrides=tuple(plant_overrides(args).items()))
    return run(cfg)


if __name__ == "__main__":
    sys.exit(main())
