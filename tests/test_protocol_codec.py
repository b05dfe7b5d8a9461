"""Unit tests of protocol.messages and protocol.codec (no networking)."""

from __future__ import annotations

import logging
import threading
import timeit

import msgpack
import numpy as np
import pytest

from protocol import keys
from protocol.codec import (
    MAX_PAYLOAD_BYTES,
    DropCounter,
    check_sender,
    decode,
    decode_from_key,
    encode,
)
from protocol.errors import ConfigError, ProtocolError, SwarmError
from protocol.messages import (
    MESSAGE_TYPES,
    MIN_HORIZON_S,
    SCHEMA_VERSION,
    Command,
    Control,
    Message,
    Mission,
    Phase,
    Plan,
    PlanStatus,
    RunStatus,
    Setpoint,
    State,
    Telemetry,
    Truth,
)

RNG = np.random.default_rng(7)
HDR = {"sender": "a1", "seq": 3, "stamp_ns": 1_700_000_000_123_456_789}


def make_plan(**over: object) -> Plan:
    fields: dict[str, object] = {
        **HDR,
        "ctrl_pts_m": RNG.uniform(-5, 5, size=(8, 3)),
        "t0_ns": 1_700_000_000_000_000_000,
        "horizon_s": 2.5,
        "degree": 3,
        "r_safe_m": 0.35,
        "v_max_mps": 2.0,
        "status": "ok",
    }
    fields.update(over)
    return Plan(**fields)  # type: ignore[arg-type]


def sample_messages() -> list[Message]:
    """One valid instance of every message type."""
    return [
        make_plan(),
        State(**HDR, position_m=[1.0, 2.0, 3.0], velocity_m_s=[0.1, -0.2, 0.0], failsafe=False),
        Setpoint(**HDR, position_m=[1, 2, 3], velocity_m_s=[0, 0, 0], accel_m_s2=[0, 0, -0.5]),
        Telemetry(
            **HDR,
            qp_ms=1.25,
            step_ms=3.5,
            status="ok",
            slack_max=0.0,
            conflicts=2,
            neighbours=5,
            oldest_plan_age_s=0.12,
            missed_periods=0,
            invalid_dropped=1,
            arrived=False,
            goal_m=[4.0, 4.0, 1.5],
            blocked_by="a2",
            deadlocks=3,
        ),
        Telemetry(
            **HDR, qp_ms=0.4, step_ms=1.5, status="hold", slack_max=0.0, conflicts=0,
            neighbours=3, oldest_plan_age_s=0.2, missed_periods=1, invalid_dropped=0,
            arrived=True, goal_m=[1.0, -1.0, 1.0], blocked_by="", battery_remaining=0.873,
            battery_voltage_v=15.912,
        ),
        Mission(
            **{**HDR, "sender": "coordinator"},
            goal_m=[4.0, 4.0, 1.5],
            start_m=[0.0, 0.0, 0.0],
            r_min_m=0.5,
            bounds_min_m=[-10, -10, 0],
            bounds_max_m=[10, 10, 5],
        ),
        Control(**{**HDR, "sender": "coordinator"}, command="land"),
        Truth(
            **{**HDR, "sender": "sim"},
            positions_m=RNG.uniform(-5, 5, size=(3, 3)),
            velocities_m_s=RNG.uniform(-1, 1, size=(3, 3)),
            ids=["a1", "a2", "a3"],
            min_distance_m=0.83,
            violations=0,
            failsafe=[False, True, False],
            sim_time_s=12.5,
        ),
        Truth(
            **{**HDR, "sender": "sim"},
            positions_m=np.zeros((0, 3)),
            velocities_m_s=np.zeros((0, 3)),
            ids=[],
            min_distance_m=1e6,
            violations=0,
            failsafe=[],
            sim_time_s=0.0,
        ),
        RunStatus(
            **{**HDR, "sender": "coordinator"},
            phase="flying",
            alive=4,
            expected=4,
            arrived=1,
            min_distance_m=0.9,
            elapsed_s=7.25,
            message="3 of 4 agents en route; ünïcode ok",
        ),
    ]


def wire(msg: Message) -> dict:
    """The raw msgpack map of an encoded message, for tampering."""
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_is_identity(msg: Message) -> None:
    payload = encode(msg)
    out = decode(payload)
    assert type(out) is type(msg)
    assert out == msg
    assert decode(payload, type(msg)) == msg
    assert encode(out) == payload  # canonical: re-encoding gives the same bytes
    for name in type(msg).ARRAY_FIELDS:
        arr = getattr(out, name)
        assert arr.dtype == np.float64
        assert not arr.flags.writeable


def test_every_message_type_is_covered_by_samples() -> None:
    assert {type(m).__name__ for m in sample_messages()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_wire_has_version_type_and_flat_arrays(msg: Message) -> None:
    raw = wire(msg)
    assert raw["v"] == SCHEMA_VERSION == 5
    assert raw["type"] == type(msg).__name__
    assert set(raw) == {"v", "type", *type(msg).FIELD_NAMES}
    for name in type(msg).ARRAY_FIELDS:
        arr = getattr(msg, name)
        assert raw[name]["shape"] == list(arr.shape)
        assert raw[name]["data"] == pytest.approx(arr.ravel().tolist())
        assert all(type(x) is float for x in raw[name]["data"])


def test_enums_are_decoded_to_enum_members() -> None:
    plan = decode(encode(make_plan(status="fallback")), Plan)
    assert plan.status is PlanStatus.FALLBACK
    ctrl = decode(encode(Control(**HDR, command=Command.HOLD)), Control)
    assert ctrl.command is Command.HOLD
    assert ctrl.command == "hold"


def test_plan_preserves_control_points_exactly() -> None:
    pts = RNG.normal(size=(32, 3)) * 1e3
    plan = decode(encode(make_plan(ctrl_pts_m=pts)), Plan)
    assert np.array_equal(plan.ctrl_pts_m, pts)
    assert plan.n_ctrl == 32
    assert plan.t_end_ns == plan.t0_ns + 2_500_000_000


def test_message_arrays_are_private_copies() -> None:
    pts = np.ones((5, 3))
    plan = make_plan(ctrl_pts_m=pts)
    pts[0, 0] = 99.0
    assert plan.ctrl_pts_m[0, 0] == 1.0
    with pytest.raises(ValueError):
        plan.ctrl_pts_m[0, 0] = 2.0


def test_messages_are_frozen() -> None:
    plan = make_plan()
    with pytest.raises(AttributeError):
        plan.seq = 4  # type: ignore[misc]


def test_equality_detects_array_difference() -> None:
    a = make_plan(ctrl_pts_m=np.zeros((6, 3)))
    b = make_plan(ctrl_pts_m=np.zeros((6, 3)))
    c = make_plan(ctrl_pts_m=np.full((6, 3), 1e-12))
    assert a == b
    assert a != c
    assert a != make_plan(ctrl_pts_m=np.zeros((6, 3)), seq=4)


# --------------------------------------------------------------------------- rejection


def test_error_hierarchy() -> None:
    assert issubclass(ProtocolError, SwarmError)
    assert issubclass(ConfigError, SwarmError)
    assert not issubclass(ProtocolError, ConfigError)


def test_rejects_unsupported_version_with_clear_message() -> None:
    raw = wire(make_plan())
    raw["v"] = 7
    with pytest.raises(ProtocolError, match=r"unsupported schema version 7 \(only 5\)"):
        decode(pack(raw))


@pytest.mark.parametrize("version", [0, 1, 2, 3, 4, 6, -1, 5.0, True, "5", None, [5]])
def test_rejects_any_version_but_the_current_int(version: object) -> None:
    raw = wire(make_plan())
    raw["v"] = version
    with pytest.raises(ProtocolError, match="schema version"):
        decode(pack(raw))


def test_rejects_missing_version() -> None:
    raw = wire(make_plan())
    del raw["v"]
    with pytest.raises(ProtocolError, match="missing schema version"):
        decode(pack(raw))


@pytest.mark.parametrize("tag", ["Nope", "plan", "", 3, None, "Message"])
def test_rejects_unknown_type(tag: object) -> None:
    raw = wire(make_plan())
    raw["type"] = tag
    with pytest.raises(ProtocolError, match="unknown message type"):
        decode(pack(raw))


def test_rejects_unexpected_type() -> None:
    with pytest.raises(ProtocolError, match="expected State, got Plan"):
        decode(encode(make_plan()), State)


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x92\x01", b"\x81\xa1v", pack({"v": 1}) + b"\x00", b"not msgpack at all!"],
    ids=["empty", "reserved-byte", "truncated-array", "truncated-map", "trailing", "text"],
)
def test_rejects_garbage(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        decode(payload)


@pytest.mark.parametrize("obj", [[1, 2], 5, "Plan", None, 1.5])
def test_rejects_non_map_top_level(obj: object) -> None:
    with pytest.raises(ProtocolError, match="must be a msgpack map"):
        decode(pack(obj))


def test_rejects_non_bytes_payload() -> None:
    with pytest.raises(ProtocolError, match="payload must be bytes"):
        decode("a string")  # type: ignore[arg-type]


def test_rejects_oversized_payload_before_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_a: object, **_k: object) -> None:
        raise AssertionError("unpackb must not be called for oversized payloads")

    monkeypatch.setattr(msgpack, "unpackb", boom)
    with pytest.raises(ProtocolError, match="exceeds the 65536-byte limit"):
        decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1))


def test_rejects_non_string_map_keys() -> None:
    raw = wire(make_plan())
    raw[1] = 2
    with pytest.raises(ProtocolError, match="not a valid msgpack payload"):
        decode(pack(raw))


def test_rejects_bin_and_ext_values() -> None:
    raw = wire(make_plan())
    raw["status"] = b"ok"
    with pytest.raises(ProtocolError):
        decode(pack(raw))
    raw["status"] = msgpack.ExtType(5, b"ok")
    with pytest.raises(ProtocolError):
        decode(pack(raw))


def test_rejects_missing_field_and_names_it() -> None:
    raw = wire(make_plan())
    del raw["r_safe_m"]
    with pytest.raises(ProtocolError, match=r"Plan: missing fields \['r_safe_m'\]"):
        decode(pack(raw))


def test_rejects_extra_field_and_names_it() -> None:
    raw = wire(make_plan())
    raw["colour"] = "red"
    with pytest.raises(ProtocolError, match=r"Plan: unexpected fields \['colour'\]"):
        decode(pack(raw))


def test_rejects_swapped_field_with_both_names() -> None:
    raw = wire(make_plan())
    raw["radius"] = raw.pop("r_safe_m")
    with pytest.raises(ProtocolError, match=r"missing fields \['r_safe_m'\].*unexpected fields"):
        decode(pack(raw))


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("seq", True, r"Plan.seq: expected int, got bool"),
        ("seq", 1.0, r"Plan.seq: expected int, got float"),
        ("seq", -1, r"Plan.seq: -1 out of range"),
        ("seq", 2**63, r"Plan.seq: .* out of range"),
        ("stamp_ns", "5", r"Plan.stamp_ns: expected int, got str"),
        ("degree", False, r"Plan.degree: expected int, got bool"),
        ("horizon_s", True, r"Plan.horizon_s: expected float, got bool"),
        ("horizon_s", "2.0", r"Plan.horizon_s: expected float, got str"),
        ("horizon_s", float("nan"), r"Plan.horizon_s: non-finite"),
        ("horizon_s", float("inf"), r"Plan.horizon_s: non-finite"),
        ("horizon_s", 0.0, r"Plan.horizon_s: 0.0 outside \[0.05, 60\]"),
        ("horizon_s", 1e-300, r"Plan.horizon_s: 1e-300 outside \[0.05, 60\]"),
        ("horizon_s", 60.5, r"Plan.horizon_s: 60.5 outside"),
        ("degree", 0, r"Plan.degree: 0 outside 1..5"),
        ("degree", 6, r"Plan.degree: 6 outside 1..5"),
        ("r_safe_m", 0.0, r"Plan.r_safe_m: 0.0 outside \(0, 20\]"),
        ("v_max_mps", -1.0, r"Plan.v_max_mps: -1.0 outside \(0, 50\]"),
        ("r_safe_m", 1e308, r"Plan.r_safe_m: 1e\+308 outside \(0, 20\]"),
        ("v_max_mps", 1e308, r"Plan.v_max_mps: 1e\+308 outside \(0, 50\]"),
        ("status", "flying", r"Plan.status: 'flying' is not one of"),
        ("status", 1, r"Plan.status: expected str"),
        ("sender", "a/b", r"Plan.sender: invalid id 'a/b'"),
        ("sender", "", r"Plan.sender: invalid id ''"),
        ("sender", "x" * 33, r"Plan.sender: invalid id"),
        ("sender", "a*", r"Plan.sender: invalid id"),
        ("sender", 5, r"Plan.sender: invalid id 5"),
    ],
)
def test_rejects_bad_plan_scalar(field: str, value: object, pattern: str) -> None:
    raw = wire(make_plan())
    raw[field] = value
    with pytest.raises(ProtocolError, match=pattern):
        decode(pack(raw))
    with pytest.raises(ProtocolError, match=pattern):  # same rule for local construction
        make_plan(**{field: value})


@pytest.mark.parametrize("value", [1e308, -10_000.5, 10_000.5])
def test_plan_control_points_beyond_the_world_are_refused_on_both_paths(value: float) -> None:
    raw = wire(make_plan())
    raw["ctrl_pts_m"]["data"][4] = value
    with pytest.raises(ProtocolError, match=r"Plan.ctrl_pts_m: entry of magnitude"):
        decode(pack(raw))
    with pytest.raises(ProtocolError, match=r"entry of magnitude"):  # the fast path too
        decode_from_key(keys.plan_key("s", raw["sender"]), pack(raw), Plan)
    raw["ctrl_pts_m"]["data"][4] = 10_000.0  # the bound itself is a coordinate
    assert decode(pack(raw)).ctrl_pts_m.ravel()[4] == 10_000.0


def test_horizon_accepts_int_and_upper_bound() -> None:
    assert make_plan(horizon_s=60).horizon_s == 60.0
    assert type(make_plan(horizon_s=2).horizon_s) is float


@pytest.mark.parametrize("value", [1e-300, 5e-324, 1e-120, 0.0499999])
def test_a_horizon_below_the_minimum_is_refused_on_both_paths(value: float) -> None:
    """A horizon so short that its spline's basis cannot be built (1e-300 made every
    neighbour table that held it raise in every period) is refused by the fast path too."""
    raw = wire(make_plan())
    raw["horizon_s"] = value
    key = keys.plan_key("s", raw["sender"])
    with pytest.raises(ProtocolError, match=r"Plan.horizon_s: .* outside \[0.05, 60\]"):
        decode(pack(raw))
    with pytest.raises(ProtocolError, match=r"Plan.horizon_s"):
        decode_from_key(key, pack(raw), Plan)
    raw["horizon_s"] = MIN_HORIZON_S  # the bound itself is a horizon
    assert decode_from_key(key, pack(raw), Plan).horizon_s == MIN_HORIZON_S == 0.05


@pytest.mark.parametrize(
    ("array", "pattern"),
    [
        (
            {"shape": [3, 3], "data": [0.0] * 9},
            r"expected shape \(n, 3\) with 4 <= n <= 32, got \(3, 3\)",
        ),
        ({"shape": [33, 3], "data": [0.0] * 99}, r"got \(33, 3\)"),
        ({"shape": [8, 2], "data": [0.0] * 16}, r"got \(8, 2\)"),
        ({"shape": [24], "data": [0.0] * 24}, r"got \(24,\)"),
        ({"shape": [8, 3], "data": [0.0] * 23}, r"data must be a list of 24 numbers"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [float("nan")]}, r"non-finite entries"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [float("-inf")]}, r"non-finite entries"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [True]}, r"entries must be numbers, got bool"),
        ({"shape": [8, 3], "data": [0.0] * 23 + ["1"]}, r"entries must be numbers, got str"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [None]}, r"entries must be numbers, got NoneType"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [2**64 - 1]}, r"entry of magnitude 1.84e\+19"),
        ({"shape": [8, 3], "data": [0.0] * 23 + [10_000]}, None),
        ({"shape": [8, True], "data": [0.0] * 8}, r"bad shape"),
        ({"shape": [8, -3], "data": []}, r"bad shape"),
        ({"shape": [1, 2, 3], "data": [0.0] * 6}, r"shape must be a list of 1 or 2 ints"),
        ({"shape": "8x3", "data": [0.0] * 24}, r"shape must be a list"),
        ({"data": [0.0] * 24}, r"exactly 'shape' and 'data'"),
        ({"shape": [8, 3], "data": [0.0] * 24, "dtype": "f8"}, r"exactly 'shape' and 'data'"),
        ([[0.0, 0.0, 0.0]] * 8, r"exactly 'shape' and 'data'"),
    ],
)
def test_rejects_bad_plan_array(array: object, pattern: str | None) -> None:
    raw = wire(make_plan())
    raw["ctrl_pts_m"] = array
    if pattern is None:  # an int coordinate within the world's bound: must round-trip
        assert decode(pack(raw), Plan).ctrl_pts_m[-1, -1] == 10_000.0
        return
    with pytest.raises(ProtocolError, match=r"Plan\.ctrl_pts_m: .*" + pattern):
        decode(pack(raw))


def test_rejects_too_few_ctrl_pts_for_degree() -> None:
    with pytest.raises(ProtocolError, match="too few for degree 5"):
        make_plan(ctrl_pts_m=np.zeros((5, 3)), degree=5)
    assert make_plan(ctrl_pts_m=np.zeros((6, 3)), degree=5).degree == 5


def test_rejects_bad_local_arrays() -> None:
    with pytest.raises(ProtocolError, match=r"State.position_m: expected shape \(3,\), got \(2,\)"):
        State(**HDR, position_m=[0.0, 1.0], velocity_m_s=[0, 0, 0], failsafe=False)
    with pytest.raises(ProtocolError, match=r"State\.velocity_m_s: expected a float array"):
        State(
            **HDR,
            position_m=[0, 0, 0],
            velocity_m_s=np.array([True, False, True]),
            failsafe=False,
        )
    with pytest.raises(ProtocolError, match="not a numeric array"):
        State(**HDR, position_m=["a", "b", "c"], velocity_m_s=[0, 0, 0], failsafe=False)
    with pytest.raises(ProtocolError, match=r"State\.failsafe: expected bool, got int"):
        State(**HDR, position_m=[0, 0, 0], velocity_m_s=[0, 0, 0], failsafe=1)


def _sample(tp: type[Message]) -> Message:
    return next(m for m in sample_messages() if type(m) is tp)


@pytest.mark.parametrize(
    ("tp", "field", "value", "pattern"),
    [
        (State, "failsafe", 0, r"State.failsafe: expected bool, got int"),
        (State, "position_m", {"shape": [3], "data": [0.0, float("inf"), 0.0]}, "non-finite"),
        (Setpoint, "accel_m_s2", {"shape": [4], "data": [0.0] * 4}, r"got \(4,\)"),
        (Telemetry, "qp_ms", -0.5, r"Telemetry.qp_ms: must be >= 0"),
        (Telemetry, "conflicts", 1.5, r"Telemetry.conflicts: expected int, got float"),
        (Telemetry, "arrived", 1, r"Telemetry.arrived: expected bool, got int"),
        (Telemetry, "blocked_by", "no such/id", r"Telemetry.blocked_by: invalid id"),
        (Telemetry, "status", "x" * 65, r"Telemetry.status: string longer than 64"),
        (Telemetry, "battery_remaining", float("nan"), r"Telemetry.battery_remaining: non-finite"),
        (Telemetry, "battery_voltage_v", float("inf"), r"Telemetry.battery_voltage_v: non-finite"),
        (Telemetry, "battery_remaining", "87 %", r"battery_remaining: expected float, got str"),
        (Mission, "r_min_m", 0, r"Mission.r_min_m: 0(\.0)? outside \(0, 20\]"),
        (Mission, "r_min_m", 1e308, r"Mission.r_min_m: 1e\+308 outside"),
        (Mission, "goal_m", {"shape": [3], "data": [1e308, 0.0, 1.0]}, r"Mission.goal_m: entry of"),
        (State, "velocity_m_s", {"shape": [3], "data": [0.0, 51.0, 0.0]}, r"magnitude 51 over 50"),
        (Mission, "bounds_max_m", {"shape": [3], "data": [10.0, -20.0, 5.0]}, "bounds_min_m"),
        (Control, "command", "explode", r"Control.command: 'explode' is not one of 'start'"),
        (Truth, "ids", ["a1", "a2"], r"Truth.positions_m: length differs"),
        (Truth, "ids", ["a1", "a1", "a3"], r"Truth.ids: duplicate ids"),
        (Truth, "ids", ["a1", "a2", "bad id"], r"Truth.ids\[2\]: invalid id"),
        (Truth, "ids", "a1a2a3", r"Truth.ids: expected list, got str"),
        (Truth, "failsafe", [False, 0, False], r"Truth.failsafe\[1\]: expected bool"),
        (Truth, "failsafe", [False], r"Truth.failsafe: length differs"),
        (Truth, "min_distance_m", float("inf"), r"Truth.min_distance_m: non-finite"),
        (Truth, "sim_time_s", -1.0, r"Truth.sim_time_s: must be >= 0"),
        (RunStatus, "phase", "exploded", r"RunStatus.phase: 'exploded' is not one of"),
        (RunStatus, "alive", -1, r"RunStatus.alive: -1 out of range"),
        (RunStatus, "message", "m" * 1025, r"RunStatus.message: string longer than 1024"),
        (RunStatus, "elapsed_s", None, r"RunStatus.elapsed_s: expected float, got NoneType"),
    ],
)
def test_rejects_bad_field_of_each_type(
    tp: type[Message], field: str, value: object, pattern: str
) -> None:
    raw = wire(_sample(tp))
    raw[field] = value
    with pytest.raises(ProtocolError, match=pattern):
        decode(pack(raw))


def test_truth_size_limit_fits_payload_limit() -> None:
    n = 256
    truth = Truth(
        **{**HDR, "sender": "sim"},
        positions_m=RNG.uniform(-100, 100, size=(n, 3)),
        velocities_m_s=RNG.uniform(-5, 5, size=(n, 3)),
        ids=[f"agent-{i:03d}-with-a-long-name-x"[:32] for i in range(n)],
        min_distance_m=0.5,
        violations=0,
        failsafe=[True] * n,
        sim_time_s=1.0,
    )
    payload = encode(truth)
    assert len(payload) <= MAX_PAYLOAD_BYTES
    assert decode(payload) == truth
    with pytest.raises(ProtocolError, match=r"expected shape \(n, 3\) with 0 <= n <= 256"):
        Truth(
            **{**HDR, "sender": "sim"},
            positions_m=np.zeros((n + 1, 3)),
            velocities_m_s=np.zeros((n + 1, 3)),
            ids=[f"a{i}" for i in range(n + 1)],
            min_distance_m=0.5,
            violations=0,
            failsafe=[False] * (n + 1),
            sim_time_s=1.0,
        )


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(ProtocolError, match="not a protocol message"):
        encode({"v": 1})  # type: ignore[arg-type]


def test_decode_accepts_bytearray_and_memoryview() -> None:
    payload = encode(make_plan())
    assert decode(bytearray(payload)) == make_plan(ctrl_pts_m=decode(payload).ctrl_pts_m)
    assert isinstance(decode(memoryview(payload)), Plan)


def test_decode_plan_is_fast() -> None:
    """The full, checked decode of a plan costs a small multiple of msgpack's own unpacking
    of the same bytes, measured interleaved in the same run (3.9-7.8x here; an absolute
    bound failed on a slower machine: 53 us against 50). The absolute figures are in
    `swarm bench --only planner`."""
    payload = encode(make_plan(ctrl_pts_m=RNG.normal(size=(16, 3))))
    n = 1000
    full, base = [], []
    for _ in range(5):
        full.append(timeit.timeit(lambda: decode(payload, Plan), number=n) / n)
        base.append(timeit.timeit(lambda: msgpack.unpackb(payload), number=n) / n)
    ratio = min(full) / min(base)
    assert ratio < 20.0, (f"decode(Plan) took {min(full) * 1e6:.1f} us, {ratio:.1f}x "
                          f"msgpack.unpackb's {min(base) * 1e6:.1f} us")


# --------------------------------------------------------------------------- sender checks


def test_check_sender_accepts_matching_and_rejects_spoofed() -> None:
    plan = make_plan(sender="a1")
    check_sender("swarm/s1/agent/a1/plan", plan)
    with pytest.raises(ProtocolError, match=r"sender 'a1' does not match agent id 'a2'.*spoofed"):
        check_sender("swarm/s1/agent/a2/plan", plan)
    with pytest.raises(ProtocolError, match="not a per-agent key"):
        check_sender("swarm/s1/truth", plan)


def test_decode_from_key() -> None:
    plan = make_plan(sender="a1")
    assert decode_from_key(keys.plan_key("s1", "a1"), encode(plan), Plan, "s1") == plan
    assert decode_from_key(keys.plan_key("s1", "a1"), encode(plan)) == plan
    with pytest.raises(ProtocolError, match="spoofed"):
        decode_from_key(keys.plan_key("s1", "a2"), encode(plan))
    with pytest.raises(ProtocolError, match="expected State, got Plan"):
        decode_from_key(keys.state_key("s1", "a1"), encode(plan))
    with pytest.raises(ProtocolError, match="carries Plan, not State"):
        decode_from_key(keys.plan_key("s1", "a1"), encode(plan), State)
    with pytest.raises(ProtocolError, match="not in swarm 's2'"):
        decode_from_key(keys.plan_key("s1", "a1"), encode(plan), swarm="s2")
    with pytest.raises(ProtocolError, match="carries no protocol message"):
        decode_from_key(keys.claim_key("s1"), encode(plan))
    # Swarm-wide and mission keys carry no sender constraint.
    status = _sample(RunStatus)
    assert decode_from_key(keys.status_key("s1"), encode(status)) == status
    mission = _sample(Mission)
    assert decode_from_key(keys.mission_key("s1", "a1"), encode(mission), Mission) == mission


# --------------------------------------------------------------------------- DropCounter


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


def test_drop_counter_counts_and_rate_limits_logs(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    logger = logging.getLogger("test.drops")
    drops = DropCounter("a1", log_interval_s=5.0, logger=logger, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        for _ in range(10):
            drops.drop("invalid", "bad shape")
        drops.drop("spoofed", "a2 as a1")
        assert len(caplog.records) == 2  # one line per reason
        clock.t_s += 4.9
        drops.drop("invalid")
        assert len(caplog.records) == 2
        clock.t_s += 0.2
        drops.drop("invalid", "again")
        assert len(caplog.records) == 3
    last = caplog.records[-1].getMessage()
    # 9 suppressed after the first line, 1 at +4.9 s, and this one
    assert last == "a1: dropped 11 message(s) (invalid, 12 total): again"
    assert drops.count("invalid") == 12
    assert drops.count("spoofed") == 1
    assert drops.count("other") == 0
    assert drops.total == 13
    assert drops.as_dict() == {"invalid": 12, "spoofed": 1}
    drops.as_dict()["invalid"] = 0  # a copy
    assert drops.count("invalid") == 12


def test_drop_counter_is_thread_safe() -> None:
    drops = DropCounter(log_interval_s=3600.0, logger=logging.getLogger("test.quiet"))
    n_threads, per_thread = 8, 5000

    def work(i: int) -> None:
        for _ in range(per_thread):
            drops.drop(f"r{i % 2}")

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert drops.total == n_threads * per_thread
    assert drops.as_dict() == {"r0": 4 * per_thread, "r1": 4 * per_thread}


def test_phase_enum_values() -> None:
    assert [p.value for p in Phase] == ["waiting", "flying", "done", "failed"]
    assert [c.value for c in Command] == ["start", "stop", "land", "hold"]


def test_encode_states_matches_encode_of_state_objects() -> None:
    """The sim's batch encoder gives exactly the bytes of encode(State(...))."""
    from protocol.codec import encode_states

    rng = np.random.default_rng(3)
    pos, vel = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    fs = np.array([True, False, False, True, False])
    ids = [f"a{i}" for i in range(5)]
    got = encode_states(ids, 17, 123456789, pos, vel, fs)
    want = [encode(State(sender=ids[i], seq=17, stamp_ns=123456789, position_m=pos[i],
                         velocity_m_s=vel[i], failsafe=bool(fs[i]))) for i in range(5)]
    assert got == want
    assert decode(got[3], State).failsafe is True
    pos[2, 1] = np.nan
    with pytest.raises(ProtocolError, match="non-finite"):
        encode_states(ids, 18, 1, pos, vel, fs)
