"""A real MavsdkVehicle (MAVSDK 4, in-process C library) against a real MavlinkEmulator over
UDP on 127.0.0.1, with the plant as ground truth.

Each test runs its own event loop under a hard timeout, on a free UDP port, and closes the
emulator and stops the vehicle whatever happens.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Literal

import numpy as np
import pytest

from agent.vehicles.base import VehicleError
from agent.vehicles.mavsdk_vehicle import MavsdkVehicle
from sim.mavlink_emulator import EmulatedSwarm, EmulatorConfig, Px4Mode, run_emulated_swarm
from sim.plant import Plant

ORIGIN = np.array([10.0, -5.0, 0.0])  # world ENU of the vehicle's local NED origin
TAKEOFF_ALT_M = 1.5
TEST_TIMEOUT_S = 90.0


def free_udp_port() -> int:
    """A UDP port in 24540..25539 that nobody holds right now."""
    for _ in range(100):
        port = 24540 + random.randrange(1000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free UDP port in 24540..25539")


def run(body: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(body(), TEST_TIMEOUT_S))


@asynccontextmanager
async def flying(
    refuse_arming: bool = False,
    end_action: Literal["land", "hold"] = "land",
    config: EmulatorConfig | None = None,
) -> AsyncIterator[tuple[MavsdkVehicle, EmulatedSwarm, Plant]]:
    """An emulated drone at ORIGIN and a vehicle for it (not started yet)."""
    port = free_udp_port()
    plant = Plant(np.array([ORIGIN]))
    swarm = run_emulated_swarm(
        plant, 1, base_port=port, origins_enu=[ORIGIN], refuse_arming=refuse_arming, config=config
    )
    vehicle = MavsdkVehicle(
        f"udpin://127.0.0.1:{port}",
        origin_enu=ORIGIN,
        takeoff_alt_m=TAKEOFF_ALT_M,
        end_action=end_action,
        setpoint_hz=30.0,
        connect_timeout_s=10.0,
        health_timeout_s=10.0,
        takeoff_timeout_s=15.0,
    )
    try:
        yield vehicle, swarm, plant
    finally:
        try:
            await asyncio.wait_for(vehicle.stop(), 20.0)
        finally:
            swarm.close()


def straight_line(p0: np.ndarray, p1: np.ndarray, t0: float, duration_s: float):
    """p0 -> p1 at constant speed over duration_s from t0, then hold p1 (ENU)."""
    d = (p1 - p0) / duration_s

    def traj(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = min(max((t - t0) / duration_s, 0.0), 1.0)
        v = d if 0.0 < s < 1.0 else np.zeros(3)
        return p0 + s * (p1 - p0), v, np.zeros(3)

    return traj


async def wait_until(cond: Callable[[], bool], timeout_s: float, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(period_s)
    return cond()


def child_pids() -> list[int]:
    """Processes whose parent is this test process (e.g. a stray mavsdk_server)."""
    me = os.getpid()
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == me:
            kids.append(int(entry))
    return kids


def test_start_follow_and_arrive() -> None:
    async def body() -> None:
        async with flying() as (vehicle, swarm, plant):
            await vehicle.start()
            emulator = swarm.emulators[0]
            assert emulator.armed
            assert emulator.mode is Px4Mode.OFFBOARD
            assert plant.positions[0][2] == pytest.approx(ORIGIN[2] + TAKEOFF_ALT_M, abs=0.2)
            assert vehicle.healthy()

            # Telemetry arrives in the world ENU frame, origin offset applied.
            state = vehicle.latest_state()
            assert state is not None
            assert state.position == pytest.approx(plant.positions[0], abs=0.1)

            p0 = np.array(plant.positions[0])
            p1 = p0 + np.array([1.0, 0.0, 0.0])  # 1 m east
            vehicle.follow(straight_line(p0, p1, time.monotonic(), 2.0))
            arrived = await wait_until(
                lambda: float(np.linalg.norm(plant.positions[0] - p1)) < 0.1, 8.0
            )
            assert arrived, f"at {plant.positions[0]}, wanted {p1}"
            await asyncio.sleep(0.5)
            assert float(np.linalg.norm(plant.positions[0] - p1)) < 0.1
            assert float(np.linalg.norm(plant.velocities[0])) < 0.2
            state = vehicle.latest_state()
            assert state is not None
            assert state.position == pytest.approx(plant.positions[0], abs=0.1)

            # Setpoint stream over 2 s: what we sent and what arrived, both >= 20 Hz.
            sent0, got0, t0 = vehicle.setpoints_sent, emulator.setpoints_received, time.monotonic()
            await asyncio.sleep(2.0)
            dt = time.monotonic() - t0
            sent_hz = (vehicle.setpoints_sent - sent0) / dt
            got_hz = (emulator.setpoints_received - got0) / dt
            assert sent_hz >= 20.0, sent_hz
            assert got_hz >= 20.0, got_hz
            assert emulator.mode is Px4Mode.OFFBOARD

            await vehicle.stop()
            assert not vehicle.healthy()
            assert await wait_until(lambda: emulator.mode is Px4Mode.LAND, 2.0)
        assert child_pids() == []

    run(body)


def test_the_setpoint_stream_outlives_a_failing_send() -> None:
    """A send that raises something other than OffboardError (MAVSDK's gRPC link to its
    server, say) ends no stream: the next setpoints go out and PX4 stays in offboard."""
    async def body() -> None:
        async with flying() as (vehicle, swarm, _plant):
            await vehicle.start()
            offboard = vehicle._offboard
            real, calls = offboard.set_position_velocity_acceleration_ned, []

            async def flaky(*args: object) -> None:
                calls.append(1)
                if len(calls) <= 5:
                    raise RuntimeError("link hiccup")
                await real(*args)
            offboard.set_position_velocity_acceleration_ned = flaky
            sent0 = vehicle.setpoints_sent
            assert await wait_until(lambda: vehicle.setpoints_sent - sent0 >= 20, 5.0), \
                (len(calls), vehicle.setpoints_sent - sent0)
            assert len(calls) >= 25 and swarm.emulators[0].mode is Px4Mode.OFFBOARD
            await vehicle.stop()
        assert child_pids() == []

    run(body)


def test_arming_refusal_names_the_reason() -> None:
    async def body() -> None:
        async with flying(refuse_arming=True) as (vehicle, swarm, plant):
            with pytest.raises(VehicleError) as info:
                await vehicle.start()
            message = str(info.value)
            assert "arming refused" in message
            assert "COMMAND_DENIED" in message
            assert swarm.emulators[0].config.refusal_reason in message
            assert not swarm.emulators[0].armed
            assert not vehicle.healthy()
            assert plant.positions[0] == pytest.approx(ORIGIN, abs=0.05)
        assert child_pids() == []

    run(body)


def test_link_loss_makes_vehicle_unhealthy_and_drone_hover() -> None:
    async def body() -> None:
        async with flying(end_action="hold") as (vehicle, swarm, plant):
            await vehicle.start()
            emulator = swarm.emulators[0]
            p0 = np.array(plant.positions[0])
            # Mid-flight: moving at 1 m/s north when the link drops.
            vehicle.follow(straight_line(p0, p0 + np.array([0.0, 3.0, 0.0]), time.monotonic(), 3.0))
            assert await wait_until(lambda: float(np.linalg.norm(plant.velocities[0])) > 0.8, 3.0)
            emulator.drop_link()
            t_drop = time.monotonic()

            assert await wait_until(lambda: not vehicle.healthy(), 2.0), "still healthy after 2 s"
            assert time.monotonic() - t_drop <= 2.0

            await asyncio.sleep(max(0.0, t_drop + 2.0 - time.monotonic()))
            assert bool(plant.in_failsafe(time.monotonic())[0])
            assert float(np.linalg.norm(plant.velocities[0])) < 0.1
            assert emulator.mode is Px4Mode.LOITER
            # It braked where it was, well short of the trajectory's end.
            assert float(plant.positions[0][1] - p0[1]) < 2.5
        assert child_pids() == []

    run(body)


def test_offboard_rejection_is_retried_then_reported() -> None:
    async def body() -> None:
        # Setpoints never count as fresh, so PX4 keeps denying OFFBOARD.
        config = EmulatorConfig(offboard_entry_s=-1.0)
        async with flying(config=config) as (vehicle, swarm, plant):
            with pytest.raises(VehicleError) as info:
                await vehicle.start()
            message = str(info.value)
            assert "offboard rejected: COMMAND_DENIED" in message
            assert "Switching to Offboard denied" in message
            emulator = swarm.emulators[0]
            assert emulator.commands_received.count(176) == 1 + vehicle.offboard_retries
            assert emulator.mode is Px4Mode.LOITER  # still hovering after the takeoff
            assert plant.positions[0][2] == pytest.approx(ORIGIN[2] + TAKEOFF_ALT_M, abs=0.2)
            assert not vehicle.healthy()
        assert child_pids() == []

    run(body)


def test_no_autopilot_times_out() -> None:
    async def body() -> None:
        port = free_udp_port()  # nobody sends there
        vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", connect_timeout_s=1.0)
        t0 = time.monotonic()
        with pytest.raises(VehicleError, match="no autopilot heard"):
            await vehicle.start()
        assert time.monotonic() - t0 < 5.0
        assert not vehicle.healthy()
        await vehicle.stop()  # idempotent after a failed start
        assert child_pids() == []

    run(body)
