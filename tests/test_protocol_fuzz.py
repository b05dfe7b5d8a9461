"""Property tests: ``decode`` only ever returns a valid message or raises ProtocolError."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import codec
from protocol.codec import decode, decode_from_key, encode
from protocol.errors import ProtocolError
from protocol.messages import (
    MAX_COORD_M,
    MESSAGE_TYPES,
    MIN_HORIZON_S,
    SCHEMA_VERSION,
    Message,
    Mission,
    Plan,
    RunStatus,
    State,
    Truth,
)

FUZZ = settings(
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

HDR = {"sender": "a1", "seq": 0, "stamp_ns": 0}


def _valid_samples() -> list[Message]:
    rng = np.random.default_rng(3)
    return [
        Plan(
            **HDR,
            ctrl_pts_m=rng.normal(size=(6, 3)),
            t0_ns=10,
            horizon_s=3.0,
            degree=3,
            r_safe_m=0.3,
            v_max_mps=1.5,
            status="ok",
        ),
        State(**HDR, position_m=[0, 1, 2], velocity_m_s=[0, 0, 0], failsafe=True),
        Mission(
            **HDR,
            goal_m=[1, 1, 1],
            start_m=[0, 0, 0],
            r_min_m=0.4,
            bounds_min_m=[-1, -1, 0],
            bounds_max_m=[2, 2, 2],
        ),
        Truth(
            **HDR,
            positions_m=rng.normal(size=(2, 3)),
            velocities_m_s=rng.normal(size=(2, 3)),
            ids=["a1", "a2"],
            min_distance_m=1.0,
            violations=0,
            failsafe=[False, False],
            sim_time_s=0.5,
        ),
        RunStatus(
            **HDR,
            phase="waiting",
            alive=0,
            expected=2,
            arrived=0,
            min_distance_m=0.0,
            elapsed_s=0.0,
            message="",
        ),
    ]


SAMPLES = _valid_samples()
SAMPLE_WIRE = [msgpack.unpackb(encode(m), raw=False) for m in SAMPLES]


def assert_valid(msg: Message) -> None:
    """What a successfully decoded message must satisfy."""
    assert type(msg) in MESSAGE_TYPES.values()
    for name in type(msg).ARRAY_FIELDS:
        arr = getattr(msg, name)
        assert isinstance(arr, np.ndarray)
        assert arr.dtype == np.float64
        assert np.isfinite(arr).all()
        assert not arr.flags.writeable
    for name in type(msg).FIELD_NAMES:
        value = getattr(msg, name)
        if isinstance(value, float):
            assert math.isfinite(value)
        if isinstance(value, int) and not isinstance(value, bool):
            assert 0 <= value < 2**63
    # Anything accepted must survive a round trip unchanged.
    assert decode(encode(msg)) == msg


def check(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except ProtocolError:
        return
    assert_valid(msg)


# --------------------------------------------------------------------------- strategies

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=40),
    st.binary(max_size=20),
    st.sampled_from(["ok", "Plan", "State", "a1", "shape", "data", "v", "type", ""]),
)
values = st.recursive(
    scalars,
    lambda children: st.one_of(
        st.lists(children, max_size=8),
        st.dictionaries(st.text(max_size=12), children, max_size=8),
    ),
    max_leaves=40,
)
# values at the edges of the fields' ranges and types (for mutations of valid messages)
EDGES: list[Any] = [
    None, 0, -1, 1, 3, 6, 2**63 - 1, 2**63, 0.0, -0.0, -1.0, 1e-300, 3.0, 60.0, 60.0000001,
    1e308, math.inf, -math.inf, math.nan, True, False, "ok", "lost", "OK", "a1", "a2", "",
    [6, 3], [6, 3.0], [3, 3], [33, 3], [6, 3, 1], {"shape": [6, 3]}, b"\x00",
]
edgy_values = st.one_of(values, st.sampled_from(EDGES))
field_names = st.sampled_from(
    sorted({n for cls in MESSAGE_TYPES.values() for n in cls.FIELD_NAMES} | {"v", "type"})
)


def cut_and_flipped(payload: bytes, data: st.DataObject) -> tuple[bytes, bytes]:
    """``payload`` cut short at a drawn length, and with one drawn byte flipped."""
    cut = payload[: data.draw(st.integers(0, len(payload)))]
    flipped = bytearray(payload)
    flipped[data.draw(st.integers(0, len(payload) - 1))] ^= data.draw(st.integers(1, 255))
    return cut, bytes(flipped)


# --------------------------------------------------------------------------- properties


@FUZZ
@given(st.binary(max_size=4096))
def test_arbitrary_bytes(payload: bytes) -> None:
    check(payload)


@FUZZ
@given(values)
def test_arbitrary_msgpack_values(obj: Any) -> None:
    check(msgpack.packb(obj, use_bin_type=True))


@settings(FUZZ, max_examples=200)
@given(
    st.sampled_from(sorted(MESSAGE_TYPES)),
    st.dictionaries(st.one_of(field_names, st.text(max_size=12)), values, max_size=10),
)
def test_random_maps_with_valid_header(tag: str, body: dict[str, Any]) -> None:
    check(msgpack.packb({**body, "v": SCHEMA_VERSION, "type": tag}, use_bin_type=True))


@st.composite
def mutated(draw: st.DrawFn, sources: list[dict[str, Any]] = SAMPLE_WIRE) -> dict[str, Any]:
    """A valid wire map (one of ``sources``) with one to three random mutations."""
    raw = dict(draw(st.sampled_from(sources)))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "add", "replace", "array_item", "array_shape"]))
        names = sorted(raw)
        if op == "delete" and names:
            raw.pop(draw(st.sampled_from(names)))
        elif op == "add":
            raw[draw(st.one_of(field_names, st.text(max_size=12)))] = draw(edgy_values)
        elif op == "replace" and names:
            raw[draw(st.sampled_from(names))] = draw(edgy_values)
        else:
            arrays = [k for k, v in raw.items() if isinstance(v, dict) and "data" in v]
            if not arrays:
                continue
            name = draw(st.sampled_from(arrays))
            arr = {"shape": list(raw[name]["shape"]), "data": list(raw[name]["data"])}
            if op == "array_item" and arr["data"]:
                i = draw(st.integers(0, len(arr["data"]) - 1))
                arr["data"][i] = draw(st.one_of(
                    st.floats(allow_nan=True, allow_infinity=True), scalars,
                    st.sampled_from(EDGES)))
            else:
                arr["shape"] = draw(st.lists(st.integers(-2, 40), max_size=3))
            raw[name] = arr
    return raw


@FUZZ
@given(mutated())
def test_mutated_valid_messages(raw: dict[str, Any]) -> None:
    check(msgpack.packb(raw, use_bin_type=True))


@FUZZ
@given(st.sampled_from(SAMPLES), st.data())
def test_truncated_or_flipped_valid_payloads(msg: Message, data: st.DataObject) -> None:
    for payload in cut_and_flipped(encode(msg), data):
        check(payload)


@FUZZ
@given(
    st.lists(
        st.lists(st.floats(min_value=-MAX_COORD_M, max_value=MAX_COORD_M), min_size=3,
                 max_size=3),
        min_size=4,
        max_size=32,
    ),
    st.integers(1, 5),
    st.floats(min_value=MIN_HORIZON_S, max_value=60.0),
)
def test_valid_plans_round_trip(pts: list[list[float]], degree: int, horizon_s: float) -> None:
    try:
        plan = Plan(
            **HDR,
            ctrl_pts_m=pts,
            t0_ns=0,
            horizon_s=horizon_s,
            degree=degree,
            r_safe_m=0.2,
            v_max_mps=1.0,
            status="ok",
        )
    except ProtocolError as exc:
        assert len(pts) <= degree, exc  # the only rule these inputs can break
        return
    out = decode(encode(plan), Plan)
    assert out == plan
    assert np.array_equal(out.ctrl_pts_m, np.asarray(pts, dtype=np.float64))


# --------------------------------------------------------------------------- plan fast path
# decode_from_key takes plans a fast way (codec._fast_plan) and everything else the full way.
# The fast way may only ever accept what the full way accepts, with the same values.

PLAN_KEY = "swarm/s1/agent/a1/plan"


def agree(payload: bytes, key: str = PLAN_KEY) -> bool:
    """Both ways give the same plan, or the fast way declines; True if the fast way took it."""
    fast = codec._fast_plan(key, payload, "s1")
    try:
        full = codec._decode_from_key_full(key, payload, Plan, "s1")
    except ProtocolError:
        assert fast is None, f"fast path accepted what the full path rejects: {fast}"
        return False
    if fast is None:
        return False
    assert fast == full
    assert type(fast.status) is type(full.status) and fast.status is full.status
    assert not fast.ctrl_pts_m.flags.writeable and fast.ctrl_pts_m.dtype == np.float64
    assert_valid(fast)
    return True


PLAN_WIRE = msgpack.unpackb(encode(SAMPLES[0]), raw=False)


def _with(raw: dict[str, Any], path: tuple[str, ...], value: Any) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    if len(path) == 1:
        out[path[0]] = value
    elif path[1] == "data[i]":  # one control point coordinate
        data = list(out["ctrl_pts_m"]["data"])
        data[4] = value
        out["ctrl_pts_m"]["data"] = data
    else:
        out["ctrl_pts_m"][path[1]] = value
    return out


PLAN_PATHS = [(k,) for k in sorted(PLAN_WIRE)] + [("ctrl_pts_m", "shape"),
                                                  ("ctrl_pts_m", "data"),
                                                  ("ctrl_pts_m", "data[i]")]


def test_plan_fast_path_agrees_with_the_full_decode_on_every_field_edge() -> None:
    taken = 0
    for path in PLAN_PATHS:
        for value in EDGES:
            taken += agree(msgpack.packb(_with(PLAN_WIRE, path, value), use_bin_type=True))
        raw = {k: v for k, v in PLAN_WIRE.items() if k != path[0]}  # the field missing
        taken += agree(msgpack.packb(raw, use_bin_type=True))
    # the edges that are still valid plans took the fast path (not everything declined)
    assert taken >= 10, taken


@FUZZ
@given(mutated([PLAN_WIRE]))
def test_plan_fast_path_agrees_with_the_full_decode_on_mutated_plans(raw: dict[str, Any]) -> None:
    agree(msgpack.packb(raw, use_bin_type=True))


@FUZZ
@given(st.sampled_from(SAMPLES), st.data())
def test_plan_fast_path_agrees_on_truncated_flipped_and_foreign_payloads(
        msg: Message, data: st.DataObject) -> None:
    for payload in cut_and_flipped(encode(msg), data):
        agree(payload)
    key = data.draw(st.sampled_from([PLAN_KEY, "swarm/s1/agent/a2/plan", "swarm/s2/agent/a1/plan",
                                     "swarm/s1/agent/a1/trajectory", "swarm/s1/agent/a1/state",
                                     "swarm/s1/plans", "nonsense"]))
    agree(encode(msg), key)


@FUZZ
@given(
    st.lists(st.lists(st.floats(min_value=-MAX_COORD_M, max_value=MAX_COORD_M, width=64),
                      min_size=3, max_size=3), min_size=4, max_size=32),
    st.integers(1, 5),
    st.floats(min_value=MIN_HORIZON_S, max_value=60.0),
    st.sampled_from(["ok", "fallback", "brake", "hold", "lost", "landed"]),
    st.integers(0, 2**63 - 1),
)
def test_plan_fast_path_takes_every_valid_plan_as_the_full_decode_does(
        pts: list[list[float]], degree: int, horizon_s: float, status: str, seq: int) -> None:
    try:
        plan = Plan(sender="a1", seq=seq, stamp_ns=seq, ctrl_pts_m=pts, t0_ns=seq,
                    horizon_s=horizon_s, degree=degree, r_safe_m=0.2, v_max_mps=1.0,
                    status=status)
    except ProtocolError:
        return  # too few points for the degree
    payload = encode(plan)
    if math.isfinite(sum(x for row in pts for x in row)):
        assert agree(payload), "a plan as encode() writes it must take the fast path"
    else:
        agree(payload)  # a sum that overflows goes the full way (and is accepted there)
    assert decode_from_key(PLAN_KEY, payload, Plan, "s1") == plan
