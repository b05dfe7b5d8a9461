"""`swarm agent`: one drone's agent process (the shell around :mod:`agent.runtime`).

Opens a Zenoh session (client of the swarm's router by default), claims an id if asked
(``--id auto``: the lowest free id of the scenario, :mod:`protocol.claim`, held while the
agent runs; prints ``claimed agent id <id> ...``), builds the vehicle (``sim``: the sim
process over Zenoh; ``mavsdk``: PX4 through MAVSDK, imported only then) and the Zenoh
transport, and runs the control loop until SIGINT/SIGTERM. Prints ``agent <id> ready`` once
its liveliness token is declared and ``agent <id> flying`` once the vehicle started.

MAVSDK vehicle: the agent publishes the vehicle's own ``State`` (from MAVSDK telemetry, at up
to ``setpoint_hz``) on ``agent/<id>/state``, with ``failsafe`` set once the link is lost (the
sim does not publish the state of a MAVLink drone). Failures are never silent:

- the vehicle refuses to start (arming refused, offboard rejected after its retries, no
  autopilot, takeoff timeout): the error with its reason goes to stderr, a ``lost`` plan at
  the vehicle's last known position is published (so neighbours keep clear of it), exit 3;
- the link drops in flight: the vehicle's failsafe holds it, the runtime stops planning and
  publishes ``lost`` plans and telemetry (see :mod:`agent.runtime`), a log line says so; the
  agent keeps running until stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agent.planner import PlannerConfig
from agent.runtime import AgentRuntime, RuntimeConfig, runtime_config_for
from agent.vehicles.base import Vehicle, VehicleError
from protocol.auth import agent_user
from protocol.clock import to_ns
from protocol.commandline import EXIT_VEHICLE
from protocol.datagram import DatagramLink
from protocol.errors import ConfigError, ProtocolError, SwarmError
from protocol.geodetic import DEFAULT_SWARM_ORIGIN
from protocol.metrics import MetricsServer
from protocol.plan_keys import load_member_key
from protocol.scenario import resolve_scenario
from protocol.sequence import seq_origin
from protocol.session import ZenohConfig, open_session
from protocol.signals import stop_on_signals

__all__ = ["AUTO_ID", "AgentConfig", "make_vehicle", "run", "runtime_config"]

log = logging.getLogger("agent")

AUTO_ID = "auto"  # --id auto: claim the lowest free id of the scenario


@dataclass(frozen=True)
class AgentConfig:
    """Everything `swarm agent` needs. Positions [m, world ENU]."""

    agent_id: str
    swarm: str = "default"
    scenario: str | None = None
    goal: tuple[float, float, float] | None = None
    vehicle: str = "sim"  # "sim" or "mavsdk"
    mavlink: str = "udpin://0.0.0.0:14540"
    origin: tuple[float, float, float] | None = None  # mavsdk: hand-set; None: from GPS
    swarm_origin: tuple[float, float, float] = DEFAULT_SWARM_ORIGIN  # lat, lon, alt AMSL
    takeoff_alt_m: float | None = 1.0  # mavsdk: climb this much before offboard; None: hold
    end_action: str = "land"  # mavsdk: "land" or "hold" when the agent stops
    link_timeout_s: float = 0.6  # mavsdk: telemetry older than this means the link is lost
    land_after_s: float = 10.0  # nothing heard from the swarm this long: land (agent.ladder)
    fence_margin_m: float = 1.0  # mavsdk: geofence = the scenario's volume grown by this [m]
    fence_action: str = "hold"  # mavsdk: GF_ACTION on a breach, "hold" or "land"
    fix_failsafe: bool = True  # mavsdk: set PX4's failsafe parameters where they are unsafe
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        mode="client", connect=["tcp/127.0.0.1:7447"], lease_s=2.0))
    wait_for_start: bool = True
    setpoint_hz: float = 50.0
    planner_overrides: dict[str, Any] = field(default_factory=dict)
    connect_timeout_s: float = 30.0  # keep trying to reach the router this long [s]
    claim_timeout_s: float | None = None  # --id auto: give up after this long (None: wait)
    vehicle_zenoh: ZenohConfig | None = None  # sim vehicle on its own session (onboard link)
    plan_relay: tuple[str, int] | None = None  # plan datagrams to/from this relay (UDP)
    plan_copies: int = 2  # datagrams per plan
    plan_batches: bool = False  # take the router's plan batches instead of every plan
    near_plans: bool = False  # take this agent's personal batches only (protocol.batch)
    metrics_port: int | None = None  # serve Prometheus metrics here (None: off; 0: any)
    metrics_host: str = "127.0.0.1"
    publish_inputs: bool = False  # every planner call's inputs on agent/<id>/inputs


def make_vehicle(cfg: AgentConfig, session: Any, clock: Callable[[], float]) -> Vehicle:
    """The vehicle the configuration names; the MAVSDK adapter is imported only here."""
    if cfg.vehicle == "sim":
        from agent.vehicles.zenoh_sim import ZenohSimVehicle

        return ZenohSimVehicle(session, cfg.swarm, cfg.agent_id, clock, cfg.setpoint_hz)
    if cfg.vehicle == "mavsdk":
        from agent.vehicles.mavsdk_vehicle import MavsdkVehicle

        if cfg.end_action not in ("land", "hold"):
            raise SwarmError(f"--end-action: {cfg.end_action!r} is not land or hold")
        return MavsdkVehicle(cfg.mavlink, origin_enu=cfg.origin, swarm_origin=cfg.swarm_origin,
                             fence=_fence(cfg), fix_failsafe=cfg.fix_failsafe,
                             takeoff_alt_m=cfg.takeoff_alt_m,
                             end_action="land" if cfg.end_action == "land" else "hold",
                             setpoint_hz=cfg.setpoint_hz, clock=clock,
                             telemetry_timeout_s=cfg.link_timeout_s,
                             log=logging.getLogger(f"agent.{cfg.agent_id}.mavsdk"))
    raise SwarmError(f"--vehicle: unknown vehicle {cfg.vehicle!r} (sim or mavsdk)")


def _fence(cfg: AgentConfig) -> Any:
    """The geofence for a MAVSDK vehicle: the scenario's volume (None without a scenario)."""
    from agent.vehicles.px4_safety import FenceSpec

    if cfg.scenario is None:
        return None
    sc = resolve_scenario(cfg.scenario)
    return FenceSpec(sc.bounds_min, sc.bounds_max, cfg.fence_margin_m, cfg.fence_action)


def runtime_config(cfg: AgentConfig) -> RuntimeConfig:
    """Planner and loop settings: from the scenario if given
    (:func:`agent.runtime.runtime_config_for`, as the fast simulator configures its agents),
    else the defaults."""
    loop: dict[str, Any] = {"wait_for_start": cfg.wait_for_start,
                            "vehicle_loss_final": cfg.vehicle == "mavsdk",
                            "land_after_s": cfg.land_after_s}
    if cfg.scenario is not None:
        return runtime_config_for(resolve_scenario(cfg.scenario), cfg.agent_id, goal=cfg.goal,
                                  planner_overrides=cfg.planner_overrides, **loop)
    return RuntimeConfig(agent_id=cfg.agent_id, planner=PlannerConfig(**cfg.planner_overrides),
                         goal=cfg.goal, **loop)


async def _relay_state(session: Any, cfg: AgentConfig, vehicle: Vehicle,
                       runtime: AgentRuntime) -> None:
    """Publish the vehicle's own state on ``agent/<id>/state`` whenever a newer one arrived
    (polled at ``setpoint_hz``); ``failsafe`` once the vehicle is lost or unhealthy."""
    from protocol import keys
    from protocol.codec import encode
    from protocol.messages import State
    from protocol.session import declare_stream_publisher

    pub = declare_stream_publisher(session, keys.state_key(cfg.swarm, cfg.agent_id))
    seq, last = seq_origin(time.time()), -1.0  # protocol.sequence
    try:
        while True:
            st = vehicle.latest_state()
            if st is not None and st.stamp > last:
                last = st.stamp
                lost = runtime.vehicle_lost_at is not None or not vehicle.healthy()
                try:
                    msg = State(sender=cfg.agent_id, seq=seq, stamp_ns=to_ns(st.stamp),
                                position_m=st.position, velocity_m_s=st.velocity,
                                failsafe=lost)
                except ProtocolError as exc:  # an implausible reading: the runtime brakes
                    runtime.refused.drop("state", f"vehicle state not relayed: {exc}")
                else:
                    pub.put(encode(msg))
                    seq += 1
            await asyncio.sleep(1.0 / cfg.setpoint_hz)
    finally:
        with contextlib.suppress(Exception):
            pub.undeclare()


def _inputs_publisher(session: Any, cfg: AgentConfig) -> Any:
    """The :class:`protocol.plan_inputs.InputsLog` that publishes each planner call's
    inputs on ``agent/<id>/inputs`` (never blocking: a congested link drops them)."""
    from protocol import keys
    from protocol.plan_inputs import InputsLog, encode
    from protocol.session import declare_stream_publisher

    pub = declare_stream_publisher(session, keys.inputs_key(cfg.swarm, cfg.agent_id))
    return InputsLog(cfg.agent_id, lambda rec: pub.put(encode(rec)))


async def _announce_lost(runtime: AgentRuntime, vehicle: Vehicle, clock: Callable[[], float],
                         times: int = 3) -> None:
    """A vehicle that could not start stays where it is: tell the neighbours (a ``lost``
    plan at its last known position, a few times since streams may drop a sample)."""
    st = vehicle.latest_state()
    if st is None:
        return
    for _ in range(times):
        runtime.publish_lost(clock(), np.asarray(st.position, dtype=float))
        await asyncio.sleep(0.1)


async def _main(cfg: AgentConfig, session: Any, vehicle_session: Any = None) -> int:
    from agent.zenoh_transport import ZenohTransport

    clock = time.time  # plans carry wall-clock t0: one clock for every process on the host
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    datagrams = (None if cfg.plan_relay is None
                 else DatagramLink(cfg.plan_relay, copies=cfg.plan_copies,
                                   member=load_member_key(expect=agent_user(cfg.agent_id))))
    config = runtime_config(cfg)
    transport = ZenohTransport(session, cfg.swarm, cfg.agent_id, clock, datagrams,
                               plan_batches=cfg.plan_batches, layout=config.planner,
                               near_plans=cfg.near_plans)
    vehicle = make_vehicle(cfg, session if vehicle_session is None else vehicle_session, clock)
    runtime = AgentRuntime(config, vehicle, transport, clock)
    if cfg.publish_inputs:
        runtime.inputs = _inputs_publisher(session, cfg)
    relay: asyncio.Task[None] | None = None
    metrics = _serve_metrics(cfg, runtime, transport)
    try:
        runtime.start_transport()
        print(f"agent {cfg.agent_id} ready", flush=True)
        if cfg.vehicle == "mavsdk":
            relay = asyncio.create_task(_relay_state(session, cfg, vehicle, runtime))
        start = asyncio.ensure_future(vehicle.start())
        stopper = asyncio.ensure_future(stop.wait())
        done, _ = await asyncio.wait({start, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if start not in done:
            start.cancel()
            with contextlib.suppress(asyncio.CancelledError, VehicleError):
                await start
            return 0
        stopper.cancel()
        start.result()  # raises VehicleError
        print(f"agent {cfg.agent_id} flying", flush=True)
        await runtime.run(stop)
        log.info("%s: stopping after %d periods (%d missed)%s", cfg.agent_id, runtime.periods,
                 runtime.missed_periods,
                 "" if runtime.vehicle_lost_at is None else "; the vehicle was lost")
        return 0
    except VehicleError as exc:
        print(f"swarm agent {cfg.agent_id}: vehicle error: {exc}", file=sys.stderr, flush=True)
        log.error("%s: vehicle error: %s", cfg.agent_id, exc)
        with contextlib.suppress(Exception):
            await _announce_lost(runtime, vehicle, clock)
        return EXIT_VEHICLE
    finally:
        if relay is not None:
            relay.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await relay
        with contextlib.suppress(Exception):
            await vehicle.stop()
        transport.close()
        if metrics is not None:
            metrics.__exit__(None, None, None)


def _serve_metrics(cfg: AgentConfig, runtime: AgentRuntime, transport: Any
                   ) -> MetricsServer | None:
    """With ``cfg.metrics_port``: the agent's metrics (:mod:`agent.metrics`), observed each
    period and each plan received, served until the agent stops."""
    if cfg.metrics_port is None:
        return None
    from agent.metrics import AgentMetrics

    metrics = AgentMetrics(runtime, transport, cfg.agent_id)
    runtime.step_observer = metrics.observe_step
    transport.on_plan_latency = metrics.observe_plan_latency
    return MetricsServer(metrics.registry, cfg.metrics_port, cfg.metrics_host).__enter__()


def _claim(cfg: AgentConfig, session: Any) -> tuple[AgentConfig, Any]:
    """``--id auto``: claim the lowest free id of the scenario; SIGINT/SIGTERM interrupt."""

    from protocol.auth import credential_agent_id
    from protocol.claim import claim_agent_id

    assert cfg.scenario is not None
    ids = [a.id for a in resolve_scenario(cfg.scenario).agents]
    own = credential_agent_id(cfg.zenoh)  # per-agent credentials: that id or none
    ids = ids if own is None else [a for a in ids if a == own]
    with stop_on_signals() as stop:
        claim = claim_agent_id(session, cfg.swarm, ids, timeout_s=cfg.claim_timeout_s,
                               stop=stop)
    print(f"claimed agent id {claim.agent_id} (swarm {cfg.swarm}, {len(ids)} ids in "
          f"{cfg.scenario})", flush=True)
    return replace(cfg, agent_id=claim.agent_id), claim


def _open_retrying(stack: contextlib.ExitStack, zc: ZenohConfig, deadline: float,
                   who: str) -> Any:
    """Open a session (closed with ``stack``), retrying until ``deadline`` [monotonic s]:
    the router or the sim may not be up yet."""
    while True:
        try:
            return stack.enter_context(open_session(zc))
        except ConfigError as exc:  # nobody listening yet, or a loaded host: retry, bounded
            if time.monotonic() > deadline:
                raise
            log.warning("%s: %s; retrying", who, exc)
            time.sleep(0.5)


def run(cfg: AgentConfig) -> int:
    """Run one agent until SIGINT/SIGTERM; returns the exit code."""
    auto = cfg.agent_id == AUTO_ID
    if auto:
        if cfg.scenario is None:
            raise ConfigError("--id auto needs --scenario (the ids to claim from)")
        resolve_scenario(cfg.scenario)
    else:
        runtime_config(cfg)  # fail fast on a bad scenario or id, before touching the network
    with contextlib.ExitStack() as stack:
        deadline = time.monotonic() + cfg.connect_timeout_s
        session = _open_retrying(stack, cfg.zenoh, deadline, cfg.agent_id)
        if auto:
            cfg, claim = _claim(cfg, session)
            stack.callback(claim.release)
            runtime_config(cfg)
        vehicle_session = None
        if cfg.vehicle_zenoh is not None:
            vehicle_session = _open_retrying(stack, cfg.vehicle_zenoh,
                                             time.monotonic() + cfg.connect_timeout_s,
                                             cfg.agent_id)
        return asyncio.run(_main(cfg, session, vehicle_session))
