"""`swarm agent`: one drone's agent process (the shell around :mod:`agent.runtime`).

Opens a Zenoh session (client of the swarm's router by default), builds the vehicle
(``sim``: the sim process over Zenoh; ``mavsdk``: PX4 through MAVSDK, imported only then)
and the Zenoh transport, and runs the control loop until SIGINT/SIGTERM. Prints
``agent <id> ready`` once its liveliness token is declared.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from agent.config import planner_config_for
from agent.planner import PlannerConfig
from agent.runtime import AgentRuntime, RuntimeConfig
from agent.vehicles.base import Vehicle, VehicleError
from protocol.errors import ConfigError, SwarmError
from protocol.scenario import resolve_scenario
from protocol.session import ZenohConfig, open_session

__all__ = ["AgentConfig", "make_vehicle", "run"]

log = logging.getLogger("agent")


@dataclass(frozen=True)
class AgentConfig:
    """Everything `swarm agent` needs. Positions [m, world ENU]."""

    agent_id: str
    swarm: str = "default"
    scenario: str | None = None
    goal: tuple[float, float, float] | None = None
    vehicle: str = "sim"  # "sim" or "mavsdk"
    mavlink: str = "udpin://0.0.0.0:14540"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    zenoh: ZenohConfig = field(default_factory=lambda: ZenohConfig(
        mode="client", connect=["tcp/127.0.0.1:7447"], lease_s=2.0))
    wait_for_start: bool = True
    setpoint_hz: float = 50.0
    planner_overrides: dict[str, Any] = field(default_factory=dict)
    connect_timeout_s: float = 30.0  # keep trying to reach the router this long [s]


def make_vehicle(cfg: AgentConfig, session: Any, clock: Callable[[], float]) -> Vehicle:
    """The vehicle the configuration names; the MAVSDK adapter is imported only here."""
    if cfg.vehicle == "sim":
        from agent.vehicles.zenoh_sim import ZenohSimVehicle

        return ZenohSimVehicle(session, cfg.swarm, cfg.agent_id, clock, cfg.setpoint_hz)
    if cfg.vehicle == "mavsdk":
        from agent.vehicles.mavsdk_vehicle import MavsdkVehicle

        return MavsdkVehicle(cfg.mavlink, origin_enu=cfg.origin, clock=clock)
    raise SwarmError(f"--vehicle: unknown vehicle {cfg.vehicle!r} (sim or mavsdk)")


def runtime_config(cfg: AgentConfig) -> RuntimeConfig:
    """Planner and loop settings: from the scenario if given, else the defaults."""
    goal = cfg.goal
    tol = 0.1
    if cfg.scenario is not None:
        sc = resolve_scenario(cfg.scenario)
        planner = planner_config_for(sc, **cfg.planner_overrides)
        spec = sc.agent(cfg.agent_id)
        goal = goal if goal is not None else spec.goal
        tol = sc.goal_tolerance
    else:
        planner = PlannerConfig(**cfg.planner_overrides)
    return RuntimeConfig(agent_id=cfg.agent_id, planner=planner, goal=goal, goal_tolerance=tol,
                         wait_for_start=cfg.wait_for_start)


async def _main(cfg: AgentConfig, session: Any) -> int:
    from agent.zenoh_transport import ZenohTransport

    clock = time.time  # plans carry wall-clock t0: one clock for every process on the host
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    transport = ZenohTransport(session, cfg.swarm, cfg.agent_id, clock)
    vehicle = make_vehicle(cfg, session, clock)
    runtime = AgentRuntime(runtime_config(cfg), vehicle, transport, clock)
    try:
        runtime.start_transport()
        print(f"agent {cfg.agent_id} ready", flush=True)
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
        log.info("%s: stopping after %d periods (%d missed)", cfg.agent_id, runtime.periods,
                 runtime.missed_periods)
        return 0
    except VehicleError as exc:
        print(f"swarm agent {cfg.agent_id}: vehicle error: {exc}", file=sys.stderr, flush=True)
        return 3
    finally:
        with contextlib.suppress(Exception):
            await vehicle.stop()
        transport.close()


def run(cfg: AgentConfig) -> int:
    """Run one agent until SIGINT/SIGTERM; returns the exit code."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    runtime_config(cfg)  # fail fast on a bad scenario or id, before touching the network
    with contextlib.ExitStack() as stack:
        deadline = time.monotonic() + cfg.connect_timeout_s
        while True:
            try:
                session = stack.enter_context(open_session(cfg.zenoh))
                break
            except ConfigError as exc:  # no router yet, or a loaded host: retry, bounded
                if time.monotonic() > deadline:
                    raise
                log.warning("%s: %s; retrying", cfg.agent_id, exc)
                time.sleep(0.5)
        return asyncio.run(_main(cfg, session))
