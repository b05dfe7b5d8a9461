"""`swarm sim`: the plant for every drone of a scenario, in real time, over Zenoh.

- Integrates :class:`sim.plant.Plant` at ``step_hz`` (100 Hz default, >= 50) on absolute
  wall-clock deadlines; a late step catches up (at most 10 steps at once, then time is
  dropped and counted in ``late_steps``).
- The plant is the scenario's ``[plant]`` (:func:`sim.plant_config.plant_config_for`; the
  plant flags override it), seeded from it, so a run is reproducible: wind, tracking lag,
  the vehicles' state estimates.
- Publishes each drone's :class:`State` on ``agent/<id>/state`` at ``state_hz`` (>= 50): its
  *estimate* (what its vehicle reports); a drone whose estimate update was lost publishes
  nothing that round (its agent keeps the last one, as from a stale estimator).
- Subscribes to ``agent/*/trajectory`` (a ``Plan``: the spline the agent's vehicle should
  fly; held in a ring buffer by zenoh and drained by the plant loop, no Python callback per
  sample) and ``agent/*/setpoint`` (decoded, validated, sender = key id; drops counted). The
  newest command of a drone wins: a trajectory is sampled at every plant step on the shared
  wall clock (the plan's ``t0_ns`` is on it), a setpoint is tracked from its arrival time.
  A drone whose commands stop for longer than the plant's failsafe time (0.5 s after the
  last one arrived) brakes to a hover where it is.
- No message moves a drone: every drone starts where the scenario says (a MAVLink drone on
  the floor under its start), or where ``--state-file`` left it; only its agent's commands
  fly it. Commands are checked by meaning: a trajectory with a seq no sender can have yet
  (:mod:`protocol.sequence`) or starting more than ``MAX_TRAJ_LEAD_S`` ahead is dropped
  (``seq``, ``future``), a setpoint or trajectory outside the scenario's bounds grown by
  ``VOLUME_MARGIN_M`` is dropped (``volume``), and at most ``MAX_LAYOUTS`` spline layouts
  are kept (``layout``).
- Ground truth every plant step: minimum distance over all pairs (so far), violations of
  r_min (plant steps with some pair closer than r_min), each flown drone's tracking error
  (truth vs its setpoint) and estimate error (estimate vs truth), published as
  :class:`Truth` at ``truth_hz`` (~20 Hz) with the failsafe flags and the errors' p50, p99
  and max per drone.
- ``--state-file FILE``: a checkpoint of every drone (position, velocity, flown) at 20 Hz
  and at exit; a sim started with an existing FILE resumes from it (a restarted sim).
- ``--vehicle-listen ENDPOINT``: states and commands go over a second session instead, a
  router on ENDPOINT whose ACL lets each agent command only its own drone
  (:func:`protocol.auth.vehicle_link_config`; it refuses to start without one).
- Liveliness token ``alive/sim/sim``; prints ``sim ready`` once it is declared; stops on
  SIGINT/SIGTERM.

MAVLink (``--mavlink`` for every drone, ``--mavlink-ids a0,a1`` for some): drone ``i`` (scenario
order) is also served as a PX4-like MAVLink vehicle (:mod:`sim.mavlink_emulator`, system id
``1 + i``, sending from an ephemeral port to UDP ``127.0.0.1:<base + i>``, base 14540 by
default), driven by the same plant and polled from the plant loop under the same lock. Such a
drone is flown *only* through MAVLink (``SET_POSITION_TARGET_LOCAL_NED`` in OFFBOARD; Zenoh
setpoints for it are dropped as ``mavlink``); it starts landed, on the floor of the scenario
bounds under its start (its local NED origin, like PX4's home: ``(start x, start y,
bounds_min z)``, or ``--ekf-origin-offset`` metres from there, a direction per drone:
:func:`sim.mavlink_emulator.ekf_origins`), and the sim does not publish its ``State`` (its agent publishes the state it
gets from the vehicle, as on a real drone). Ground truth covers every drone. Test hooks:
``refuse_arming`` (ids whose arming is denied) and ``drop_link`` ((id, s): the MAVLink link
of that drone goes silent that long after it entered OFFBOARD; its offboard-loss failsafe
then holds it).
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from agent.bspline import SplineBasis
from protocol import keys
from protocol.auth import vehicle_link_config
from protocol.clock import from_ns, to_ns
from protocol.codec import DropCounter, SampleDecoder, encode, encode_states
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.error_figures import ErrorStats
from protocol.errors import SwarmError
from protocol.files import write_atomic
from protocol.messages import NO_PAIR_M, Plan, Setpoint, Truth
from protocol.metrics import MetricsServer, add_metrics_arguments, metrics_endpoint
from protocol.scenario import Scenario, resolve_scenario
from protocol.separation import min_pair_distance
from protocol.sequence import seq_plausible
from protocol.session import (
    ZenohConfig,
    add_zenoh_arguments,
    declare_stream_publisher,
    drain,
    open_session,
    parse_endpoints,
    zenoh_config_from_args,
)
from protocol.signals import stop_on_signals
from sim.plant import Plant, PlantConfig
from sim.plant_config import add_plant_arguments, plant_config_for, plant_overrides

__all__ = ["SimConfig", "SimProcess", "run"]

log = logging.getLogger("sim")
FAILSAFE_LOGGED = 10  # failsafe brakes logged one by one; after that every 100th
TRAJ_STATS = 100_000  # trajectory gaps and ages kept for the stop line's percentiles

STATE_VERSION = 1  # of the --state-file checkpoint
FIGURES_PERIOD_S = 1.0  # the error figures in Truth are recomputed this often [s]
MAX_TRAJ_LEAD_S = 1.0  # a trajectory may start at most this far ahead of the sim's clock [s]
VOLUME_MARGIN_M = 2.0  # commands must stay inside the scenario's bounds grown by this [m]
MAX_LAYOUTS = 16  # spline layouts of trajectories kept (each is sampled every plant step)


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "paper-8"
    swarm: str = "default"
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        mode="client", connect=["tcp/127.0.0.1:7447"]))
    step_hz: float = 100.0
    state_hz: float = 50.0
    truth_hz: float = 20.0
    plant: PlantConfig | None = None  # None: the scenario's [plant] with plant_overrides
    plant_overrides: tuple[tuple[str, Any], ...] = ()  # [plant] keys from the flags
    mavlink: bool = False  # serve every drone as a MAVLink vehicle on UDP base + i
    mavlink_ids: tuple[str, ...] = ()  # ... or only these drones
    mavlink_base_port: int = 14540
    ekf_origin_offset_m: float = 0.0  # a MAVLink drone's NED origin this far from its ground
    vehicle_listen: tuple[str, ...] = ()  # own session for the vehicle link (states, commands)
    refuse_arming: tuple[str, ...] = ()  # MAVLink drones whose arming is denied (tests)
    drop_link: tuple[tuple[str, float], ...] = ()  # (id, s after entering OFFBOARD)
    state_file: str | None = None  # checkpoint the drones here; resume from it at start
    metrics_port: int | None = None  # serve Prometheus metrics here (None: off; 0: any)
    metrics_host: str = "127.0.0.1"

    def mavlink_set(self, ids: list[str]) -> list[str]:
        """The drones served over MAVLink, in scenario order; raises ConfigError for an id
        that is not in the scenario."""
        from protocol.errors import ConfigError

        named = set(self.mavlink_ids) | set(self.refuse_arming) | {a for a, _ in self.drop_link}
        unknown = sorted(named - set(ids))
        if unknown:
            raise ConfigError(f"--mavlink-ids/--refuse-arming/--drop-link: {unknown} not in "
                              f"the scenario ({', '.join(ids)})")
        if self.mavlink:
            return list(ids)
        chosen = set(self.mavlink_ids)
        missing = sorted((set(self.refuse_arming) | {a for a, _ in self.drop_link}) - chosen)
        if missing:
            raise ConfigError(f"--refuse-arming/--drop-link: {missing} not MAVLink drones "
                              "(add them to --mavlink-ids or use --mavlink)")
        return [a for a in ids if a in chosen]


class SimProcess:
    """The plant, its ground truth and its Zenoh endpoints (no signal handling here)."""

    def __init__(self, cfg: SimConfig, scenario: Scenario, session: zenoh.Session,
                 clock: Callable[[], float] = time.time,
                 vehicle_session: zenoh.Session | None = None) -> None:
        if cfg.step_hz < 50 or cfg.state_hz < 50:
            raise ValueError("step_hz and state_hz must be >= 50")
        self.cfg = cfg
        self.scenario = scenario
        self.session = session
        self.clock = clock
        self.ids = [a.id for a in scenario.agents]
        self.index = {a: i for i, a in enumerate(self.ids)}
        plant_cfg = (cfg.plant if cfg.plant is not None
                     else plant_config_for(scenario, dict(cfg.plant_overrides)))
        self.plant = Plant(scenario.starts(), plant_cfg)
        self.tracking, self.estimate = ErrorStats(self.plant.n), ErrorStats(self.plant.n)
        self._figures = (self.tracking.figures(), self.estimate.figures())
        self._figures_at = -np.inf  # when the figures Truth carries were computed [s]
        self.lock = threading.Lock()
        self.drops = DropCounter("sim")
        self._decode = SampleDecoder(self.cfg.swarm, self.drops)
        self.flown = np.zeros(self.plant.n, dtype=bool)
        self.min_distance = float("inf")
        self.violations = 0
        self.steps = 0
        self.late_steps = 0
        self.setpoints = 0
        # failsafe brakes of flown drones (commands stopped for the failsafe time), per drone
        self.failsafe_entries = np.zeros(self.plant.n, dtype=int)
        self._in_failsafe = np.zeros(self.plant.n, dtype=bool)
        self._traj_arrival = np.zeros(self.plant.n)
        # the latest TRAJ_STATS of: [s] between a drone's trajectories as they arrive, and
        # from a trajectory's start to its arrival (bounded: a sim may run for hours)
        self.traj_gaps: deque[float] = deque(maxlen=TRAJ_STATS)
        self.traj_ages: deque[float] = deque(maxlen=TRAJ_STATS)
        sw = cfg.swarm
        vs = session if vehicle_session is None else vehicle_session  # the vehicle link
        self._state_pubs = [declare_stream_publisher(vs, keys.state_key(sw, a))
                            for a in self.ids]
        self._truth_pub = declare_stream_publisher(session, keys.truth_key(sw))
        self._traj_sub = vs.declare_subscriber(
            keys.all_trajectories_key(sw), zenoh.handlers.RingChannel(8 * self.plant.n + 64))
        self._decl: list[Any] = [
            self._traj_sub,
            vs.declare_subscriber(keys.all_setpoints_key(sw), self._on_setpoint),
        ]
        self.trajectories = 0
        # Per drone, the trajectory it follows: its layout (index into self._layouts; -1 for
        # none, i.e. setpoint mode), control points, start [s] and newest seq.
        self._layouts: list[SplineBasis] = []
        self._traj_layout = np.full(self.plant.n, -1)
        self._traj_ctrl: list[np.ndarray] = []  # per layout: (n, n_ctrl, 3)
        self._traj_t0 = np.zeros(self.plant.n)
        self._traj_seq = np.full(self.plant.n, -1)
        self._seq = 0
        self._emulators: dict[int, Any] = {}
        self.mavlink_ids = cfg.mavlink_set(self.ids)
        self._mavlink = np.array([a in self.mavlink_ids for a in self.ids], dtype=bool)
        self.floor_z = float(scenario.bounds_min[2])
        self._volume = (np.asarray(scenario.bounds_min, float) - VOLUME_MARGIN_M,
                        np.asarray(scenario.bounds_max, float) + VOLUME_MARGIN_M)
        for i in np.flatnonzero(self._mavlink):
            self.plant.place(int(i), self.ground_position(int(i)))
        self._offboard_at: dict[int, float] = {}  # MAVLink drone -> when it entered OFFBOARD
        self._offboard_count: dict[int, int] = {}  # its setpoints_received then
        self._dropped: set[int] = set()
        self.final_mavlink_rates: dict[str, tuple[int, float]] = {}

    # ------------------------------------------------------------------ checkpoint
    def save_state(self, path: str, t: float) -> None:
        """Checkpoint every drone's position, velocity and whether it flew (atomic JSON)."""
        with self.lock:
            pos = self.plant.positions.round(6).tolist()
            vel = self.plant.velocities.round(6).tolist()
            flown = self.flown.tolist()
        write_atomic(path, json.dumps({
            "version": STATE_VERSION, "scenario": self.scenario.name, "ids": self.ids,
            "stamp_s": t, "positions_m": pos, "velocities_m_s": vel, "flown": flown,
        }).encode(), fsync=False)

    def resume_state(self, path: str) -> bool:
        """Put the drones where a checkpoint left them (a restarted sim); False if there is
        no checkpoint yet.

        :raises SwarmError: the file is not a checkpoint of this scenario (names the file
            and the field).
        """
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            return False
        except OSError as exc:
            raise SwarmError(f"{path}: cannot read the sim state: {exc}") from None
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise SwarmError(f"{path}: not JSON: {exc}") from None
        n = self.plant.n

        def field_of(name: str, shape: tuple[int, ...]) -> np.ndarray:
            try:
                a = np.asarray(data[name], dtype=float)
            except (KeyError, TypeError, ValueError):
                raise SwarmError(f"{path}: field {name!r} missing or not numbers") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise SwarmError(f"{path}: field {name!r} must be finite, shape {shape}, "
                                 f"got {a.shape}")
            return a

        if not isinstance(data, dict) or data.get("version") != STATE_VERSION:
            raise SwarmError(f"{path}: field 'version' must be {STATE_VERSION}")
        if data.get("ids") != self.ids:
            raise SwarmError(f"{path}: field 'ids' {data.get('ids')!r} are not the drones of "
                             f"{self.scenario.name} ({self.ids})")
        pos, vel = field_of("positions_m", (n, 3)), field_of("velocities_m_s", (n, 3))
        flown = field_of("flown", (n,)).astype(bool)
        with self.lock:
            for i in range(n):
                self.plant.place(i, pos[i])
            self.plant.velocities[:] = vel  # no command yet: each brakes to a hover (failsafe)
            self.flown[:] = flown
        return True

    def ground_position(self, i: int, start: Any = None) -> np.ndarray:
        """Where MAVLink drone ``i`` sits landed: under its start, on the bounds' floor."""
        p = np.array(self.scenario.agents[i].start if start is None else start, dtype=float)
        p[2] = self.floor_z
        return p

    # ------------------------------------------------------------------ callbacks
    def _commanded(self, sample: zenoh.Sample, expected: type) -> tuple[Any, int] | None:
        """A valid command (setpoint or trajectory) for a drone the sim flies over Zenoh,
        with that drone's index; None (counted) for anything else."""
        msg = self._decode(sample, expected)
        if msg is None:
            return None
        i = self.index.get(msg.sender)
        if i is None:
            self.drops.drop("unknown", f"no drone {msg.sender!r} in {self.scenario.name}")
            return None
        if self._mavlink[i]:
            self.drops.drop("mavlink", f"{msg.sender} is flown over MAVLink only")
            return None
        points = msg.ctrl_pts_m if isinstance(msg, Plan) else msg.position_m
        if (points < self._volume[0]).any() or (points > self._volume[1]).any():
            self.drops.drop("volume", f"{msg.sender}: {type(msg).__name__} outside the flight "
                            f"volume grown by {VOLUME_MARGIN_M:g} m")
            return None
        return msg, i

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        got = self._commanded(sample, Setpoint)
        if got is None:
            return
        msg, i = got
        now = self.clock()
        with self.lock:
            self._traj_layout[i] = -1  # the newest command wins
            self.plant.set_setpoint(i, msg.position_m, msg.velocity_m_s, msg.accel_m_s2, now)
            self.flown[i] = True
            self.setpoints += 1

    def _drain_trajectories(self) -> None:
        """Adopt every trajectory that arrived since the last plant step (newest seq per
        drone wins); the arrival time restarts the drone's failsafe timer. A sample that
        cannot be adopted is dropped and counted (``invalid``): none ends the plant loop."""
        for sample in drain(self._traj_sub):
            try:
                self._adopt_trajectory(sample)
            except Exception as exc:  # no input may end the sim
                self.drops.drop("invalid", f"{sample.key_expr}: trajectory refused "
                                f"({type(exc).__name__}: {exc})")

    def _adopt_trajectory(self, sample: zenoh.Sample) -> None:
        """Take one trajectory sample if it is valid and newer (else drop and count it)."""
        if (got := self._commanded(sample, Plan)) is None:
            return
        msg, i = got
        if self._traj_layout[i] >= 0 and msg.seq <= self._traj_seq[i]:
            return  # older or repeated
        now = self.clock()
        if not seq_plausible(msg.seq, now):
            self.drops.drop("seq", f"{msg.sender}: implausible trajectory seq {msg.seq}")
            return
        if from_ns(msg.t0_ns) > now + MAX_TRAJ_LEAD_S:
            self.drops.drop("future", f"{msg.sender}: trajectory starts "
                            f"{from_ns(msg.t0_ns) - now:.1f} s ahead")
            return
        if (k := self._layout_index(msg)) is None:
            return
        t0, now = from_ns(msg.t0_ns), self.clock()
        ctrl = np.array(msg.ctrl_pts_m, dtype=float)
        p, v, a = self._layouts[k].evaluate(ctrl, now - t0)
        if self.flown[i]:
            self.traj_gaps.append(now - self._traj_arrival[i])
        self.traj_ages.append(now - t0)
        self._traj_arrival[i] = now
        with self.lock:
            self._traj_layout[i] = k
            self._traj_ctrl[k][i] = ctrl
            self._traj_t0[i] = t0
            self._traj_seq[i] = msg.seq
            self.plant.set_setpoint(i, p, v, a, now)
            self.flown[i] = True
            self.trajectories += 1

    def _layout_index(self, msg: Plan) -> int | None:
        """The index in :attr:`_layouts` of ``msg``'s spline layout, added if new; None
        (counted) beyond MAX_LAYOUTS or for a layout whose basis cannot be built."""
        layout = SplineBasis(msg.degree, len(msg.ctrl_pts_m), msg.horizon_s)
        if layout in self._layouts:
            return self._layouts.index(layout)
        if len(self._layouts) >= MAX_LAYOUTS:
            self.drops.drop("layout", f"{msg.sender}: more than {MAX_LAYOUTS} layouts")
            return None
        try:
            layout.check()
        except ValueError as exc:
            self.drops.drop("invalid", f"{msg.sender}: trajectory layout: {exc}")
            return None
        self._layouts.append(layout)
        self._traj_ctrl.append(np.zeros((self.plant.n, layout.n_ctrl, 3)))
        return len(self._layouts) - 1

    def _sample_trajectories(self, t: float) -> None:
        """Set every trajectory-following drone's reference to its spline at ``t`` [s]
        (caller holds the lock)."""
        for k, basis in enumerate(self._layouts):
            idx = np.flatnonzero(self._traj_layout == k)
            if len(idx) == 0:
                continue
            p, v, a = basis.evaluate_many(self._traj_ctrl[k][idx], t - self._traj_t0[idx])
            self.plant.set_reference(idx, p, v, a)

    # ------------------------------------------------------------------ loop
    def enable_mavlink(self) -> None:
        """Serve the MAVLink drones as PX4-like vehicles: drone ``i`` as system ``1 + i``
        towards UDP ``127.0.0.1:<base_port + i>``, its local NED origin at
        :meth:`ground_position` (or ``ekf_origin_offset_m`` from there)."""
        from sim.mavlink_emulator import MavlinkEmulator, ekf_origins

        ground = np.array([self.ground_position(i) for i in range(len(self.ids))])
        origins = ekf_origins(ground, self.cfg.ekf_origin_offset_m)
        for aid in self.mavlink_ids:
            i = self.index[aid]
            port = self.cfg.mavlink_base_port + i
            self._emulators[i] = MavlinkEmulator(
                self.plant, i, port, 1 + i, self.clock, origins[i],
                aid in self.cfg.refuse_arming, lock=self.lock, drops=self.drops)
            log.info("%s: MAVLink system %d -> udp 127.0.0.1:%d", aid, 1 + i, port)

    def _poll_emulators(self, now: float) -> None:
        from sim.mavlink_emulator import Px4Mode

        drops = dict(self.cfg.drop_link)
        with self.lock:
            for i, em in self._emulators.items():
                em.poll(now)
                if em.armed:
                    self.flown[i] = True
                aid = self.ids[i]
                if em.mode is Px4Mode.OFFBOARD and i not in self._offboard_at:
                    self._offboard_at[i] = now
                    self._offboard_count[i] = em.setpoints_received
                at = self._offboard_at.get(i)
                if aid in drops and at is not None and i not in self._dropped \
                        and now - at >= drops[aid]:
                    em.drop_link()
                    self._dropped.add(i)
                    print(f"sim: MAVLink link of {aid} dropped {now - at:.1f} s after "
                          "OFFBOARD (test hook)", flush=True)

    def mavlink_rates(self, now: float) -> dict[str, tuple[int, float]]:
        """Per MAVLink drone: (setpoints received since it entered OFFBOARD, their rate [Hz]
        over that time, up to its link drop if any)."""
        out = {}
        for i, em in self._emulators.items():
            at = self._offboard_at.get(i)
            if at is None:
                continue
            end = em.last_setpoint_time if i in self._dropped else now
            n = em.setpoints_received - self._offboard_count[i]
            out[self.ids[i]] = (n, n / max(1e-9, end - at))
        return out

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
        save_every = max(1, round(cfg.step_hz / 20.0))  # checkpoint at 20 Hz
        try:
            while not stop.is_set():
                now = self.clock()
                n = 0
                self._drain_trajectories()
                while t_sim + dt <= now and n < 10:
                    with self.lock:
                        self._sample_trajectories(t_sim)
                        self.plant.step(dt, t_sim)
                        d, _, _ = min_pair_distance(self.plant.positions)
                        self._count_failsafe(self.plant.braking)
                        self._count_errors()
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
                    if cfg.state_file and self.steps % save_every == 0:
                        self.save_state(cfg.state_file, t_sim)
                if n == 10:
                    self.late_steps += max(0, round((now - t_sim) / dt))
                    t_sim = now
                if self._emulators:
                    self._poll_emulators(now)
                stop.wait(max(0.0, t_sim + dt - self.clock()))
        finally:
            if cfg.state_file:
                self.save_state(cfg.state_file, t_sim)  # exact, for a restart after SIGTERM
            self.close()

    def _count_failsafe(self, braking: np.ndarray) -> None:
        """Count (and log) every flown drone that enters the failsafe brake; ``braking``:
        the plant's failsafe mask of its last step (:attr:`sim.plant.Plant.braking`)."""
        fs = braking & self.flown
        new = fs & ~self._in_failsafe
        self._in_failsafe = fs
        if new.any():
            for i in np.flatnonzero(new):
                total = int(self.failsafe_entries.sum()) + 1
                if total <= FAILSAFE_LOGGED or total % 100 == 0:  # bounded log
                    log.warning("sim: %s: no command for %.1f s: failsafe, braking to a hover "
                                "(%d so far)", self.ids[i], self.plant.config.failsafe_s, total)
                self.failsafe_entries[i] += 1

    def _count_errors(self) -> None:
        """The last plant step's tracking and estimate errors of the flown drones (caller
        holds the lock)."""
        if self.flown.any():
            self.tracking.add(self.plant.tracking_errors(), self.flown)
            self.estimate.add(self.plant.estimate_errors(), self.flown)

    def _publish_states(self, t: float) -> None:
        """Every Zenoh drone's estimated state, stamped ``t`` [s]; none for a drone whose
        estimate is stale (its last update was lost)."""
        with self.lock:
            pos = self.plant.est_positions.copy()
            vel = self.plant.est_velocities.copy()
            fresh = self.plant.est_age_s <= 0.0
            fs = self.plant.in_failsafe(t)
        stamp = to_ns(t)
        self._seq += 1
        payloads = encode_states(self.ids, self._seq, stamp, pos, vel, fs)
        for i, pub in enumerate(self._state_pubs):
            if not self._mavlink[i] and fresh[i]:  # a MAVLink drone's agent publishes its own
                pub.put(payloads[i])

    def truth(self, t: float, sim_time: float) -> Truth:
        with self.lock:
            pos = self.plant.positions.copy()
            vel = self.plant.velocities.copy()
            fs = self.plant.in_failsafe(t)
            if t - self._figures_at >= FIGURES_PERIOD_S:
                self._figures = (self.tracking.figures(), self.estimate.figures())
                self._figures_at = t
            tracking, estimate = self._figures
        dmin = self.min_distance if np.isfinite(self.min_distance) else NO_PAIR_M
        return Truth(sender="sim", seq=self.steps, stamp_ns=to_ns(t),
                     positions_m=pos, velocities_m_s=vel, ids=tuple(self.ids),
                     min_distance_m=min(dmin, NO_PAIR_M), violations=self.violations,
                     failsafe=tuple(bool(x) for x in fs), sim_time_s=max(0.0, sim_time),
                     tracking_error_m=tracking, estimate_error_m=estimate)

    def _publish_truth(self, t: float, sim_time: float) -> None:
        self._truth_pub.put(encode(self.truth(t, sim_time)))

    def close(self) -> None:
        if self._emulators:
            self.final_mavlink_rates = self.mavlink_rates(self.clock())
        for em in self._emulators.values():
            em.close()
        self._emulators = {}
        for d in (*self._decl, *self._state_pubs, self._truth_pub):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decl.clear()
        self._state_pubs.clear()
        self._layouts.clear()
        self._traj_ctrl.clear()


def _per_drone(ids: list[str], counts: np.ndarray) -> str:
    """`` (a0: 2, a5: 1)`` for the drones with a count, or ``""``."""
    got = [f"{a}: {int(k)}" for a, k in zip(ids, counts, strict=True) if k]
    return f" ({', '.join(got)})" if got else ""


def run(cfg: SimConfig) -> int:
    """Run the sim until SIGINT/SIGTERM (main thread: installs signal handlers)."""
    scenario = resolve_scenario(cfg.scenario)
    vehicle_conf = vehicle_link_config(cfg.vehicle_listen) if cfg.vehicle_listen else None
    with contextlib.ExitStack() as stack:
        stop = stack.enter_context(stop_on_signals())
        session = stack.enter_context(open_session(cfg.zenoh))
        vehicle_session = (None if vehicle_conf is None
                           else stack.enter_context(open_session(vehicle_conf)))
        sim = SimProcess(cfg, scenario, session, vehicle_session=vehicle_session)
        if cfg.state_file:
            if sim.resume_state(cfg.state_file):
                print(f"sim resumed from {cfg.state_file}", flush=True)
        if sim.mavlink_ids:
            sim.enable_mavlink()
        if cfg.metrics_port is not None:
            from sim.metrics import sim_registry
            stack.enter_context(MetricsServer(sim_registry(sim), cfg.metrics_port,
                                              cfg.metrics_host))

        def ready() -> None:
            print(f"sim ready: {scenario.name}, {scenario.n} drones, "
                  f"{cfg.step_hz:.0f} Hz", flush=True)

        sim.run(stop, ready)
        rates = sim.final_mavlink_rates
        print(f"sim stopped: {sim.steps} steps, {sim.late_steps} late, min distance "
              f"{sim.min_distance:.3f} m, {sim.violations} violations, "
              f"{sim.drops.total} dropped, {int(sim.failsafe_entries.sum())} failsafe brakes"
              f"{_per_drone(sim.ids, sim.failsafe_entries)}", flush=True)
        for name, xs in (("between trajectories", sim.traj_gaps),
                         ("trajectory age on arrival", sim.traj_ages)):  # the latest ones
            if xs:
                q = np.percentile(xs, [50, 99, 100])
                print(f"sim {name} [s]: median {q[0]:.3f}, p99 {q[1]:.3f}, max {q[2]:.3f}",
                      flush=True)
        for aid, (n, hz) in rates.items():
            print(f"sim mavlink {aid}: {n} setpoints in offboard, {hz:.1f} Hz", flush=True)
        _print_errors(sim)
    return 0


def _print_errors(sim: SimProcess) -> None:
    """The stop line of the flown drones' worst tracking and estimate errors [m]."""
    for name, stats in (("tracking error", sim.tracking), ("estimate error", sim.estimate)):
        flown = stats.count() > 0
        if flown.any():
            f = stats.figures()[flown].max(axis=0)
            print(f"sim {name} [m], worst drone: p50 {f[0]:.3f}, p99 {f[1]:.3f}, "
                  f"max {f[2]:.3f}", flush=True)


def _ids(text: str) -> tuple[str, ...]:
    return tuple(a.strip() for a in text.split(",") if a.strip())


def main(argv: list[str] | None = None) -> int:
    p = commandline_parser(
        prog="swarm sim",
        description="Simulate every drone of a scenario in real time (plant at 100 Hz), "
        "publishing states and ground truth over Zenoh and tracking the agents' trajectories "
        "(or setpoints). A drone without a new command for 0.5 s brakes to a hover. Prints "
        "'sim ready' once up.")
    p.add_argument("scenario", nargs="?", default="paper-8",
                   help="preset, generator (antipodal:N, random:N:SEED) or .toml file")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--step-hz", type=float, default=100.0, help="plant rate (>= 50)")
    p.add_argument("--state-hz", type=float, default=50.0, help="state publish rate (>= 50)")
    p.add_argument("--truth-hz", type=float, default=20.0)
    p.add_argument("--mavlink", action="store_true",
                   help="serve every drone i as a PX4-like MAVLink vehicle (system id 1+i, "
                   "to UDP 127.0.0.1:BASE+i); it is then flown only over MAVLink")
    p.add_argument("--mavlink-ids", metavar="IDS", default="",
                   help="serve only these drones (comma-separated) over MAVLink; the others "
                   "take Zenoh setpoints (a mixed swarm)")
    p.add_argument("--mavlink-base-port", type=int, default=14540, metavar="BASE",
                   help="UDP port of drone 0's MAVLink endpoint (default 14540)")
    p.add_argument("--ekf-origin-offset", type=float, default=0.0, metavar="M",
                   help="a MAVLink drone's local NED origin lies M metres from where it sits, "
                   "in a direction of its own (default 0: where it sits)")
    p.add_argument("--refuse-arming", metavar="IDS", default="",
                   help="test hook: these MAVLink drones deny arming")
    p.add_argument("--drop-link", metavar="ID@S", action="append", default=[],
                   help="test hook: drone ID's MAVLink link goes silent S seconds after it "
                   "entered OFFBOARD (repeatable)")
    p.add_argument("--vehicle-listen", metavar="ENDPOINT", default=None,
                   help="serve the vehicle link (states, trajectories, setpoints) on this "
                   "endpoint with a second zenoh session (agents: --vehicle-connect), apart "
                   "from the swarm's router: a drone's onboard link, off the radio. It is a "
                   "router with its own access control (each agent commands only its own "
                   "drone), from the file $SWARM_VEHICLE_CONFIG names (router-vehicle.json5 "
                   "of swarm credentials)")
    p.add_argument("--state-file", metavar="FILE", default=None,
                   help="checkpoint every drone's position and velocity to FILE (atomic, "
                   "20 Hz and at exit) and, if FILE exists at start, resume from it: a "
                   "restarted sim continues where the drones were (each brakes to a hover "
                   "until its agent's next trajectory arrives)")
    add_zenoh_arguments(p)
    add_metrics_arguments(p)
    add_plant_arguments(p)
    args = p.parse_args(argv)
    setup_logging(args)

    try:
        zc = zenoh_config_from_args(args)
        drops = []
        for item in args.drop_link:
            aid, sep, secs = item.partition("@")
            try:
                drops.append((aid, float(secs)))
            except ValueError:
                raise SwarmError(f"--drop-link: expected ID@SECONDS, got {item!r}") from None
            if not sep:
                raise SwarmError(f"--drop-link: expected ID@SECONDS, got {item!r}")
        metrics_port, metrics_host = metrics_endpoint(args)
        cfg = SimConfig(scenario=args.scenario, swarm=args.swarm_id, zenoh=zc,
                        step_hz=args.step_hz, state_hz=args.state_hz, truth_hz=args.truth_hz,
                        plant_overrides=tuple(plant_overrides(args).items()),
                        mavlink=args.mavlink,
                        mavlink_ids=_ids(args.mavlink_ids),
                        mavlink_base_port=args.mavlink_base_port,
                        ekf_origin_offset_m=args.ekf_origin_offset,
                        refuse_arming=_ids(args.refuse_arming), drop_link=tuple(drops),
                        vehicle_listen=tuple(parse_endpoints(args.vehicle_listen,
                                                             "--vehicle-listen")),
                        state_file=args.state_file,
                        metrics_port=metrics_port, metrics_host=metrics_host)
        return run(cfg)
    except (SwarmError, ValueError) as exc:
        print(f"swarm sim: error: {exc}", file=sys.stderr, flush=True)
        return 2
