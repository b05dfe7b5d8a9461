"""`swarm sim`: the plant for every drone of a scenario, in real time, over Zenoh.

- Integrates :class:`sim.plant.Plant` at ``step_hz`` (100 Hz default, >= 50) on absolute
  wall-clock deadlines; a late step catches up (at most 10 steps at once, then time is
  dropped and counted in ``late_steps``).
- Publishes each drone's :class:`State` on ``agent/<id>/state`` at ``state_hz`` (>= 50).
- Subscribes to ``agent/*/setpoint`` (decoded, validated, sender = key id; drops counted):
  the newest setpoint of a drone is tracked from its arrival time; a drone whose setpoints
  stop for longer than the plant's failsafe time (0.5 s) brakes to a hover where it is.
- Subscribes to ``mission/*``: a drone that has not flown yet is placed at the mission's
  start (the coordinator places the drones).
- Ground truth every plant step: minimum distance over all pairs (so far), violations of
  r_min (plant steps with some pair closer than r_min), published as :class:`Truth` at
  ``truth_hz`` (~20 Hz) with the failsafe flags.
- Liveliness token ``alive/sim/sim``; prints ``sim ready`` once it is declared; stops on
  SIGINT/SIGTERM.

MAVLink: :class:`SimConfig.mavlink` is the hook for serving each drone as a PX4-like
MAVLink vehicle (:mod:`sim.mavlink_emulator`, UDP port ``14540 + i``): the emulators are
polled from the plant loop under the same lock.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from protocol import keys
from protocol.codec import DropCounter, decode_from_key, encode
from protocol.errors import ProtocolError
from protocol.messages import Mission, Setpoint, State, Truth
from protocol.scenario import Scenario, resolve_scenario
from protocol.session import ZenohConfig, declare_stream_publisher, open_session
from sim.plant import Plant, PlantConfig, min_pair_distance

__all__ = ["SimConfig", "SimProcess", "run"]

log = logging.getLogger("sim")

NO_PAIR_M = 1e6  # Truth.min_distance_m sentinel while fewer than two drones exist


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "paper-8"
    swarm: str = "default"
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        mode="client", connect=["tcp/127.0.0.1:7447"]))
    step_hz: float = 100.0
    state_hz: float = 50.0
    truth_hz: float = 20.0
    plant: PlantConfig = field(default_factory=PlantConfig)
    mavlink: bool = False  # serve MAVLink vehicles on UDP 14540 + i
    mavlink_base_port: int = 14540


class SimProcess:
    """The plant, its ground truth and its Zenoh endpoints (no signal handling here)."""

    def __init__(self, cfg: SimConfig, scenario: Scenario, session: zenoh.Session,
                 clock: Callable[[], float] = time.time) -> None:
        if cfg.step_hz < 50 or cfg.state_hz < 50:
            raise ValueError("step_hz and state_hz must be >= 50")
        self.cfg = cfg
        self.scenario = scenario
        self.session = session
        self.clock = clock
        self.ids = [a.id for a in scenario.agents]
        self.index = {a: i for i, a in enumerate(self.ids)}
        self.plant = Plant(scenario.starts(), cfg.plant)
        self.lock = threading.Lock()
        self.drops = DropCounter("sim")
        self.flown = np.zeros(self.plant.n, dtype=bool)
        self.min_distance = float("inf")
        self.violations = 0
        self.steps = 0
        self.late_steps = 0
        self.setpoints = 0
        sw = cfg.swarm
        self._state_pubs = [declare_stream_publisher(session, keys.state_key(sw, a))
                            for a in self.ids]
        self._truth_pub = declare_stream_publisher(session, keys.truth_key(sw))
        self._decl: list[Any] = [
            session.declare_subscriber(keys.all_setpoints_key(sw), self._on_setpoint),
            session.declare_subscriber(keys.all_missions_key(sw), self._on_mission),
        ]
        self._seq = 0
        self._emulators: Any = None

    # ------------------------------------------------------------------ callbacks
    def _decode(self, sample: zenoh.Sample, expected: type) -> Any:
        try:
            return decode_from_key(str(sample.key_expr), sample.payload, expected,
                                   self.cfg.swarm)
        except ProtocolError as exc:
            self.drops.drop("spoofed" if "spoofed" in str(exc) else "invalid", str(exc))
            return None

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Setpoint)
        if msg is None:
            return
        i = self.index.get(msg.sender)
        if i is None:
            self.drops.drop("unknown", f"no drone {msg.sender!r} in {self.scenario.name}")
            return
        now = self.clock()
        with self.lock:
            self.plant.set_setpoint(i, msg.position_m, msg.velocity_m_s, msg.accel_m_s2, now)
            self.flown[i] = True
            self.setpoints += 1

    def _on_mission(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Mission)
        if msg is None:
            return
        try:
            agent = keys.agent_id_from_key(str(sample.key_expr), self.cfg.swarm)
        except ProtocolError:
            return
        i = self.index.get(agent)
        if i is None:
            return
        with self.lock:
            if not self.flown[i] and not np.allclose(self.plant.positions[i], msg.start_m):
                self.plant.place(i, np.array(msg.start_m))

    # ------------------------------------------------------------------ loop
    def enable_mavlink(self) -> None:
        """Serve every drone as a PX4-like MAVLink vehicle on UDP ``base_port + i``."""
        from sim.mavlink_emulator import MavlinkEmulator

        self._emulators = [
            MavlinkEmulator(self.plant, i, self.cfg.mavlink_base_port + i, 1 + i, self.clock,
                            lock=self.lock)
            for i in range(self.plant.n)
        ]

    def run(self, stop: threading.Event, ready: Callable[[], None] | None = None) -> None:
        """Step in real time until ``stop`` is set."""
        cfg = self.cfg
        dt = 1.0 / cfg.step_hz
        state_every = max(1, round(cfg.step_hz / cfg.state_hz))
        truth_every = max(1, round(cfg.step_hz / cfg.truth_hz))
        token = self.session.liveliness().declare_token(
            keys.alive_key(cfg.swarm, keys.Role.SIM, "sim"))
        self._decl.append(token)
        if ready is not None:
            ready()
        t_sim = self.clock()
        t0 = t_sim
        try:
            while not stop.is_set():
                now = self.clock()
                n = 0
                while t_sim + dt <= now and n < 10:
                    with self.lock:
                        self.plant.step(dt, t_sim)
                        d, _, _ = min_pair_distance(self.plant.positions)
                    self.min_distance = min(self.min_distance, d)
                    if d < self.scenario.r_min:
                        self.violations += 1
                    t_sim += dt
                    n += 1
                    self.steps += 1
                    if self.steps % state_every == 0:
                        self._publish_states(t_sim)
                    if self.steps % truth_every == 0:
                        self._publish_truth(t_sim, t_sim - t0)
                if n == 10:
                    self.late_steps += max(0, round((now - t_sim) / dt))
                    t_sim = now
                if self._emulators is not None:
                    for em in self._emulators:
                        em.poll(now)
                stop.wait(max(0.0, t_sim + dt - self.clock()))
        finally:
            self.close()

    def _publish_states(self, t: float) -> None:
        with self.lock:
            pos = self.plant.positions.copy()
            vel = self.plant.velocities.copy()
            fs = self.plant.in_failsafe(t)
        stamp = max(0, round(t * 1e9))
        self._seq += 1
        for i, pub in enumerate(self._state_pubs):
            msg = State(sender=self.ids[i], seq=self._seq, stamp_ns=stamp, position_m=pos[i],
                        velocity_m_s=vel[i], failsafe=bool(fs[i]))
            pub.put(encode(msg))

    def truth(self, t: float, sim_time: float) -> Truth:
        with self.lock:
            pos = self.plant.positions.copy()
            vel = self.plant.velocities.copy()
            fs = self.plant.in_failsafe(t)
        dmin = self.min_distance if np.isfinite(self.min_distance) else NO_PAIR_M
        return Truth(sender="sim", seq=self.steps, stamp_ns=max(0, round(t * 1e9)),
                     positions_m=pos, velocities_m_s=vel, ids=tuple(self.ids),
                     min_distance_m=min(dmin, NO_PAIR_M), violations=self.violations,
                     failsafe=tuple(bool(x) for x in fs), sim_time_s=max(0.0, sim_time))

    def _publish_truth(self, t: float, sim_time: float) -> None:
        self._truth_pub.put(encode(self.truth(t, sim_time)))

    def close(self) -> None:
        if self._emulators is not None:
            for em in self._emulators:
                em.close()
            self._emulators = None
        for d in (*self._decl, *self._state_pubs, self._truth_pub):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decl.clear()
        self._state_pubs.clear()


def run(cfg: SimConfig) -> int:
    """Run the sim until SIGINT/SIGTERM (main thread: installs signal handlers)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    scenario = resolve_scenario(cfg.scenario)
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(cfg.zenoh) as session:
            sim = SimProcess(cfg, scenario, session)
            if cfg.mavlink:
                sim.enable_mavlink()

            def ready() -> None:
                print(f"sim ready: {scenario.name}, {scenario.n} drones, "
                      f"{cfg.step_hz:.0f} Hz", flush=True)

            sim.run(stop, ready)
            print(f"sim stopped: {sim.steps} steps, {sim.late_steps} late, min distance "
                  f"{sim.min_distance:.3f} m, {sim.violations} violations, "
                  f"{sim.drops.total} dropped", flush=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="swarm sim",
        description="Simulate every drone of a scenario in real time (plant at 100 Hz), "
        "publishing states and ground truth over Zenoh and tracking the agents' setpoints. "
        "A drone without setpoints for 0.5 s brakes to a hover. Prints 'sim ready' once up.")
    p.add_argument("scenario", nargs="?", default="paper-8",
                   help="preset, generator (antipodal:N, random:N:SEED) or .toml file")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--step-hz", type=float, default=100.0, help="plant rate (>= 50)")
    p.add_argument("--state-hz", type=float, default=50.0, help="state publish rate (>= 50)")
    p.add_argument("--truth-hz", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0, help="plant noise seed")
    p.add_argument("--mavlink", action="store_true",
                   help="also serve each drone i as a MAVLink vehicle on UDP 14540+i")
    p.add_argument("--zenoh-mode", choices=["client", "peer"], default="client")
    p.add_argument("--zenoh-connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-listen", default=None)
    args = p.parse_args(argv)
    from protocol.errors import SwarmError

    try:
        zc = ZenohConfig.from_cli(args.zenoh_mode, args.zenoh_listen, args.zenoh_connect)
        cfg = SimConfig(scenario=args.scenario, swarm=args.swarm_id, zenoh=zc,
                        step_hz=args.step_hz, state_hz=args.state_hz, truth_hz=args.truth_hz,
                        plant=PlantConfig(seed=args.seed), mavlink=args.mavlink)
        return run(cfg)
    except (SwarmError, ValueError) as exc:
        print(f"swarm sim: error: {exc}", file=sys.stderr, flush=True)
        return 2
