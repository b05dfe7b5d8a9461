"""A vehicle's battery from the agent to the dashboard, unit by unit: the telemetry's battery
figures on the wire (round trip, nil for none, non-finite refused, an older schema refused),
their plausibility bounds, the MAVSDK adapter's readings and the agent's check of them, and
the dashboard's table data, low-battery alert and battery gauge."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from test_runtime import make

from agent.battery_check import BatteryCheck
from agent.vehicles.base import BatteryReading
from dashboard.bridge import SwarmStore, ZenohBridge
from dashboard.metrics import DashboardMetrics
from dashboard.views import LOW_BATTERY, alerts
from protocol import keys
from protocol.codec import DropCounter, decode, encode
from protocol.errors import ProtocolError
from protocol.messages import SCHEMA_VERSION, Telemetry
from protocol.plausible import MAX_BATTERY_V, Plausible
from protocol.session import ZenohConfig

SW = "bat"


def telemetry(aid: str = "a0", seq: int = 1, **battery: Any) -> Telemetry:
    return Telemetry(sender=aid, seq=seq, stamp_ns=time.time_ns(), qp_ms=0.3, step_ms=1.0,
                     status="ok", slack_max=0.0, conflicts=0, neighbours=1,
                     oldest_plan_age_s=0.1, missed_periods=0, invalid_dropped=0,
                     arrived=False, goal_m=(1.0, 1.0, 1.0), blocked_by="", **battery)


# --------------------------------------------------------------------------- wire


@pytest.mark.parametrize(("charge", "volts"), [(0.0, 0.0), (0.42, 15.1), (1.0, 100.0),
                                               (None, None), (0.5, None), (None, 12.6)])
def test_battery_figures_round_trip_and_none_travels_as_nil(charge: Any, volts: Any) -> None:
    msg = telemetry(battery_remaining=charge, battery_voltage_v=volts)
    payload = encode(msg)
    raw = msgpack.unpackb(payload)
    assert raw["v"] == SCHEMA_VERSION == 5
    assert raw["battery_remaining"] == charge and raw["battery_voltage_v"] == volts
    out = decode(payload, Telemetry)
    assert out == msg and encode(out) == payload
    assert out.battery_remaining == charge and out.battery_voltage_v == volts


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, True, "0.5", [0.5]])
def test_a_battery_figure_not_a_finite_number_is_refused_by_the_codec(value: Any) -> None:
    raw = msgpack.unpackb(encode(telemetry(battery_remaining=0.5, battery_voltage_v=15.0)))
    for field in ("battery_remaining", "battery_voltage_v"):
        bad = {**raw, field: value}
        with pytest.raises(ProtocolError, match=f"Telemetry.{field}"):
            decode(msgpack.packb(bad), Telemetry)


def test_telemetry_of_the_schema_before_battery_is_refused_by_version() -> None:
    raw = msgpack.unpackb(encode(telemetry()))
    for field in ("battery_remaining", "battery_voltage_v"):
        del raw[field]
    old = msgpack.packb({**raw, "v": 4})
    with pytest.raises(ProtocolError, match=r"unsupported schema version 4 \(only 5\)"):
        decode(old, Telemetry)
    with pytest.raises(ProtocolError, match=r"missing fields \['battery_remaining', "
                                            r"'battery_voltage_v'\]"):
        decode(msgpack.packb({**raw, "v": 5}), Telemetry)  # the version says what is there


# --------------------------------------------------------------------------- bounds


@pytest.mark.parametrize(("charge", "volts", "why"), [
    (1.0001, 15.0, r"battery remaining 1 outside \[0, 1\]"),
    (-0.01, 15.0, r"battery remaining -0.01 outside \[0, 1\]"),
    (87.0, None, r"battery remaining 87 outside"),  # a percentage sent as a fraction
    (math.nan, None, r"battery remaining nan outside"),
    (0.5, -1.0, r"battery voltage -1 V outside \[0, 100\] V"),
    (0.5, MAX_BATTERY_V + 0.5, r"battery voltage 100.5 V outside"),
    (None, math.inf, r"battery voltage inf V outside"),
])
def test_plausible_refuses_battery_figures_out_of_bounds(charge: Any, volts: Any,
                                                         why: str) -> None:
    assert Plausible.battery(charge, volts) is not None
    assert __import__("re").search(why, Plausible.battery(charge, volts) or "")


def test_plausible_passes_battery_figures_in_bounds_and_none() -> None:
    for charge, volts in [(0.0, 0.0), (1.0, MAX_BATTERY_V), (0.3, 14.8), (None, None)]:
        assert Plausible.battery(charge, volts) is None
        assert Plausible().check(telemetry(battery_remaining=charge,
                                           battery_voltage_v=volts)) is None
    assert "battery remaining 1.5" in (Plausible().check(telemetry(battery_remaining=1.5))
                                       or "")


def test_the_dashboard_counts_an_implausible_battery_and_keeps_the_last_telemetry() -> None:
    br = ZenohBridge(SwarmStore(SW), ZenohConfig(mode="peer"))
    key = keys.telemetry_key(SW, "a0")

    def sample(msg: Telemetry) -> Any:
        return SimpleNamespace(key_expr=key, payload=encode(msg), kind=zenoh.SampleKind.PUT)

    br._on_agent_msg(sample(telemetry(seq=1, battery_remaining=0.8, battery_voltage_v=15.6)))
    br._on_agent_msg(sample(telemetry(seq=2, battery_remaining=1.7, battery_voltage_v=15.6)))
    br._on_agent_msg(sample(telemetry(seq=3, battery_remaining=0.7, battery_voltage_v=250.0)))
    raw = msgpack.unpackb(encode(telemetry(seq=4, battery_remaining=0.7)))
    br._on_agent_msg(SimpleNamespace(key_expr=key, payload=msgpack.packb(
        {**raw, "battery_remaining": math.nan}), kind=zenoh.SampleKind.PUT))
    snap = br.store.snapshot()
    (a,) = snap["agents"]
    assert a["telemetry"]["battery_remaining"] == 0.8  # the last believed one
    assert a["telemetry"]["battery_voltage_v"] == 15.6
    assert snap["dropped"] == {"implausible": 2, "invalid": 1}


# --------------------------------------------------------------------------- the agent


def figures(check: BatteryCheck, reading: BatteryReading | None) -> tuple[Any, Any]:
    """What ``check`` reports once ``reading`` is the vehicle's newest."""
    check.read = lambda: reading
    f = check.fields()
    return f["battery_remaining"], f["battery_voltage_v"]


def test_the_agent_checks_each_new_reading_once_and_keeps_the_last_good_figures() -> None:
    drops = DropCounter("a0")
    check = BatteryCheck(drops)
    assert figures(check, None) == (None, None)  # a vehicle without a battery
    good = BatteryReading(remaining=0.93, voltage_v=16.4, stamp=1.0)
    assert figures(check, good) == (0.93, 16.4)
    nan = BatteryReading(remaining=math.nan, voltage_v=16.3, stamp=2.0)
    for _ in range(5):  # the same reading each period: counted once
        assert figures(check, nan) == (0.93, 16.3)  # the voltage is still believed
    assert drops.as_dict() == {"battery": 1}
    absurd = BatteryReading(remaining=93.0, voltage_v=-2.0, stamp=3.0)
    assert figures(check, absurd) == (0.93, 16.3)
    junk = BatteryReading(remaining="full", voltage_v=None, stamp=4.0)  # type: ignore[arg-type]
    assert figures(check, junk) == (0.93, 16.3)
    assert drops.as_dict() == {"battery": 4}
    assert figures(check, BatteryReading(0.91, 16.2, 5.0)) == (0.91, 16.2)


def test_the_runtime_reports_its_vehicles_battery_in_every_telemetry() -> None:
    rt, veh, tr, clock = make(goal=(1.0, 0.0, 1.0), wait=False)
    rt.step(clock())
    assert (tr.telemetry[-1].battery_remaining, tr.telemetry[-1].battery_voltage_v) == (
        None, None)  # no battery: none reported, not a number made up
    reported = []
    for k, charge in enumerate([0.99, 0.98, 1.5, 0.97]):
        veh.reading = BatteryReading(charge, 16.0 - 0.1 * k, clock())
        clock.t += 0.2
        rt.step(clock())
        t = tr.telemetry[-1]
        reported.append((t.battery_remaining, t.battery_voltage_v))
    assert reported == [(0.99, 16.0), (0.98, 15.9), (0.98, 15.8), (0.97, 15.7)]
    assert rt.refused.count("battery") == 1
    assert tr.telemetry[-1].invalid_dropped == 1  # the refusal shows in the telemetry
    assert all(decode(encode(t), Telemetry) == t for t in tr.telemetry)


# --------------------------------------------------------------------------- the dashboard


def test_the_snapshot_shows_each_drones_battery_and_alerts_when_low() -> None:
    store = SwarmStore(SW)
    for aid, charge, volts in [("a0", 0.62, 15.3), ("a1", 0.14, 14.1),
                               ("a2", None, None)]:
        store.set_alive("agent", aid, True)
        store.add_telemetry(telemetry(aid, battery_remaining=charge, battery_voltage_v=volts))
    snap = store.snapshot()
    shown = {a["id"]: (a["telemetry"]["battery_remaining"], a["telemetry"]["battery_voltage_v"])
             for a in snap["agents"]}
    assert shown == {"a0": (0.62, 15.3), "a1": (0.14, 14.1), "a2": (None, None)}
    low = [al for al in snap["alerts"] if al["kind"] == "low_battery"]
    assert low == [{"kind": "low_battery", "agents": ["a1"], "remaining": 0.14,
                    "text": "a1: battery low, 14 % left, 14.10 V"}]
    text = DashboardMetrics(store, lambda: None).text().decode()
    assert 'swarm_agent_battery_ratio{agent="a0"} 0.62' in text
    assert 'swarm_alerts{kind="low_battery"} 1.0' in text
    assert "swarm_agent_battery_ratio{agent=\"a2\"}" not in text


def test_low_battery_alert_threshold_is_strict_and_ignores_unknown() -> None:
    def agent(aid: str, charge: float | None) -> dict[str, Any]:
        return {"id": aid, "status": "ok", "alive": True, "plan_age_s": 0.1, "lost_for_s": None,
                "position_m": None, "telemetry": {"battery_remaining": charge,
                                                  "battery_voltage_v": None}}

    out = alerts([agent("a0", LOW_BATTERY), agent("a1", 0.0), agent("a2", None)], None, 0.5)
    assert [(a["kind"], a["agents"], a["text"]) for a in out] == [
        ("low_battery", ["a1"], "a1: battery low, 0 % left")]
    assert np.isclose(LOW_BATTERY, 0.15)


def test_the_mavsdk_adapter_passes_mavsdks_battery_reports_on_as_fractions() -> None:
    pytest.importorskip("mavsdk")
    import asyncio

    from agent.vehicles.mavsdk_vehicle import MavsdkVehicle

    class FakeTelemetry:
        async def subscribe_battery(self) -> Any:
            for percent, volts in ((87.0, 16.21), (math.nan, 16.2), (86.0, math.nan)):
                yield SimpleNamespace(remaining_percent=percent, voltage_v=volts)
                seen.append(veh.battery())

    seen: list[BatteryReading | None] = []
    veh = MavsdkVehicle("udpin://0.0.0.0:14999", origin_enu=(0.0, 0.0, 0.0), clock=lambda: 7.0)
    assert veh.battery() is None  # before MAVSDK reported any
    asyncio.run(veh._track_battery(FakeTelemetry()))  # type: ignore[arg-type]
    assert all(r is not None for r in seen) and len(seen) == 3
    first, second = seen[0], seen[1]
    assert first is not None and (first.remaining, first.voltage_v, first.stamp) == (
        0.87, 16.21, 7.0)
    assert second is not None and math.isnan(second.remaining or 0.0)
    assert second.voltage_v == 16.2
    drops = DropCounter("a0")
    check = BatteryCheck(drops)
    assert [figures(check, r) for r in seen] == [(0.87, 16.21), (0.87, 16.2), (0.86, 16.2)]
    assert drops.as_dict() == {"battery": 2}  # the NaN charge, the NaN voltage
