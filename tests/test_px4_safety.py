"""Fences and failsafe parameters on the autopilot before arming: the rules as numbers, and
a real MavsdkVehicle (MAVSDK 4) against a real emulated PX4 over UDP on 127.0.0.1: the fence
it uploads is on the vehicle and holds a drone pushed out of it; a refused upload and an
unsafe parameter set each refuse arming with the reason."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest
from emulate_helpers import free_udp_ports

from agent.vehicles.base import VehicleError
from agent.vehicles.mavsdk_vehicle import MavsdkVehicle
from agent.vehicles.px4_safety import (
    FenceSpec,
    ceiling_above_home,
    failsafe_fixes,
    failsafe_problems,
    fence_polygon,
)
from protocol.geodetic import DEFAULT_SWARM_ORIGIN, geodetic_to_enu
from sim.mavlink_emulator import EmulatorConfig, Px4Mode, run_emulated_swarm
from sim.plant import Plant

PX4_DEFAULTS = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0, "NAV_DLL_ACT": 0,
                "COM_DL_LOSS_T": 10, "GF_ACTION": 2}
FENCE = FenceSpec((-1.8, -1.8, 0.0), (1.8, 1.8, 2.0), margin_m=1.0, action="hold")


# --------------------------------------------------------------------------- the rules

def test_px4_defaults_leave_a_drone_hovering_and_the_fix_lands_it() -> None:
    problems = failsafe_problems(PX4_DEFAULTS)
    assert len(problems) == 1
    assert "COM_OBL_RC_ACT = 0" in problems[0] and "NAV_DLL_ACT = 0" in problems[0]
    fix = failsafe_fixes(PX4_DEFAULTS, "hold")
    assert fix == {"NAV_DLL_ACT": 3}
    assert failsafe_problems({**PX4_DEFAULTS, **fix}) == []
    assert failsafe_problems({**PX4_DEFAULTS, "COM_OBL_RC_ACT": 4}) == []  # land: enough


@pytest.mark.parametrize(("name", "value", "named"), [
    ("COM_OF_LOSS_T", 30.0, "COM_OF_LOSS_T = 30 s"),
    ("COM_DL_LOSS_T", 120, "COM_DL_LOSS_T = 120 s"),
    ("GF_ACTION", 1, "GF_ACTION = 1"),
    ("GF_ACTION", 0, "GF_ACTION = 0"),
])
def test_each_unsafe_value_is_named(name: str, value: float, named: str) -> None:
    params = {**PX4_DEFAULTS, "NAV_DLL_ACT": 3, name: value}
    problems = failsafe_problems(params)
    assert len(problems) == 1 and named in problems[0], problems
    assert failsafe_problems({**params, **failsafe_fixes(params, "land")}) == []


def test_fence_polygon_is_the_volume_grown_by_the_margin() -> None:
    corners = np.array([geodetic_to_enu((lat, lon, DEFAULT_SWARM_ORIGIN[2]),
                                        DEFAULT_SWARM_ORIGIN)[:2]
                        for lat, lon in fence_polygon(FENCE, DEFAULT_SWARM_ORIGIN)])
    assert corners == pytest.approx(np.array([[-2.8, -2.8], [2.8, -2.8], [2.8, 2.8],
                                              [-2.8, 2.8]]), abs=0.01)  # 1e-7 deg steps
    assert ceiling_above_home(FENCE, 0.0) == pytest.approx(3.0)
    assert ceiling_above_home(FENCE, 0.5) == pytest.approx(2.5)


# --------------------------------------------------------------------------- on a vehicle

@asynccontextmanager
async def vehicle_on(config: EmulatorConfig | None = None, start=(1.0, 0.0, 0.0),
                     **kw: Any) -> AsyncIterator[tuple[MavsdkVehicle, Any, Plant]]:
    port = free_udp_ports(1)
    plant = Plant(np.array([start], dtype=float))
    swarm = run_emulated_swarm(plant, 1, base_port=port, origins_enu=[(5.0, 5.0, 0.0)],
                               config=config)
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", takeoff_alt_m=1.0,
                            connect_timeout_s=10.0, health_timeout_s=10.0, **kw)
    try:
        yield vehicle, swarm.emulators[0], plant
    finally:
        try:
            await asyncio.wait_for(vehicle.stop(), 20.0)
        finally:
            swarm.close()


def run(body: Any) -> None:
    asyncio.run(asyncio.wait_for(body(), 90.0))


async def wait_until(cond: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(0.05)
    return bool(cond())


def test_fence_is_on_the_vehicle_and_holds_a_drone_pushed_out() -> None:
    async def body() -> None:
        async with vehicle_on(fence=FENCE) as (vehicle, em, plant):
            await vehicle.start()
            fence = em.vehicle.fence
            assert len(fence.areas) == 1 and fence.areas[0].inclusion
            box = np.array([[-2.8, -2.8], [2.8, -2.8], [2.8, 2.8], [-2.8, 2.8]])
            assert fence.areas[0].polygon == pytest.approx(box, abs=0.01)  # 1e-7 deg steps
            assert em.params["GF_MAX_VER_DIST"] == pytest.approx(3.0, abs=0.02)
            assert em.params["GF_ACTION"] == 2
            assert em.params["NAV_DLL_ACT"] == 3  # PX4's defaults made to land, then checked
            assert vehicle.failsafe_params["NAV_DLL_ACT"] == 3
            p0 = vehicle.latest_state().position  # type: ignore[union-attr]
            t0 = time.monotonic()

            def outward(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
                s = min(max(t - t0, 0.0) / 4.0, 1.0)  # 4 m east in 4 s: across x = 2.8
                v = np.array([1.0, 0.0, 0.0]) if s < 1 else np.zeros(3)
                return p0 + s * np.array([4.0, 0.0, 0.0]), v, np.zeros(3)

            vehicle.follow(outward)
            assert await wait_until(lambda: em.mode is Px4Mode.LOITER, 10.0), em.mode
            assert em.vehicle.fence_breach == "outside the fence"
            await asyncio.sleep(3.0)
            x = float(plant.positions[0][0])
            assert 2.8 < x < 4.0, x  # held just past the edge, short of the 5 m end
            assert float(np.linalg.norm(plant.velocities[0])) < 0.05

    run(body)


def test_refused_fence_upload_refuses_arming_with_the_reason() -> None:
    async def body() -> None:
        async with vehicle_on(EmulatorConfig(refuse_fence=True), fence=FENCE) as (
                vehicle, em, plant):
            with pytest.raises(VehicleError) as info:
                await vehicle.start()
            assert "arming refused: geofence upload refused" in str(info.value)
            assert not em.armed and em.commands_received.count(400) == 0  # never asked
            assert float(plant.positions[0][2]) == pytest.approx(0.0, abs=0.02)

    run(body)


@pytest.mark.parametrize(("params", "named"), [
    ({}, "COM_OBL_RC_ACT = 0 holds on offboard loss and NAV_DLL_ACT = 0"),
    ({"NAV_DLL_ACT": 3, "COM_OF_LOSS_T": 30.0}, "COM_OF_LOSS_T = 30 s"),
])
def test_unsafe_failsafe_parameters_refuse_arming(params: dict[str, float],
                                                  named: str) -> None:
    async def body() -> None:
        async with vehicle_on(fence=FENCE, fix_failsafe=False) as (vehicle, em, plant):
            for name, value in params.items():
                assert em.params.set(name, value)
            with pytest.raises(VehicleError) as info:
                await vehicle.start()
            assert "arming refused: " in str(info.value) and named in str(info.value)
            assert not em.armed
            assert float(plant.positions[0][2]) == pytest.approx(0.0, abs=0.02)

    run(body)


# --------------------------------------------------------------------------- the agent process

def test_agent_with_unsafe_parameters_exits_3_naming_them(tmp_path: Any) -> None:
    """`swarm agent --px4-failsafe check` against `swarm emulate` (PX4's defaults: offboard
    loss holds, no data-link action): exit 3, the reason on stderr, the drone on the ground."""
    import json
    import socket
    import subprocess
    import sys

    from emulate_helpers import start_emulate, stop

    from coordinator.swarm import ROOT

    base, gcs = free_udp_ports(4), free_udp_ports(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    truth = tmp_path / "truth.jsonl"
    emulate = start_emulate(tmp_path, base, gcs, "--truth-log", str(truth))
    router = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{port}", "--insecure"], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        agent = subprocess.run(
            [sys.executable, "-m", "coordinator.cli", "agent", "--id", "a0", "--scenario",
             "paper-4", "--vehicle", "mavsdk", "--mavlink", f"udpin://127.0.0.1:{base}",
             "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--px4-failsafe", "check"],
            capture_output=True, text=True, cwd=ROOT, timeout=90)
    finally:
        router.terminate()
        router.wait(10)
        stop(emulate)
    assert agent.returncode == 3, agent.stdout[-2000:] + agent.stderr[-2000:]
    assert "swarm agent a0: vehicle error:" in agent.stderr
    assert "arming refused: COM_OBL_RC_ACT = 0 holds on offboard loss and NAV_DLL_ACT = 0" \
        in agent.stderr, agent.stderr[-2000:]
    ticks = [json.loads(line) for line in truth.read_text().splitlines()[1:]]
    assert not any(r["armed"][0] for r in ticks if "armed" in r)
