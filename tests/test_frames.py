"""ENU <-> NED conversions and the origin offset (protocol.frames, re-exported by
agent.vehicles.frames)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vehicles import frames as agent_frames
from protocol import frames as f

RNG = np.random.default_rng(7)
RANDOM_VECTORS = [RNG.normal(0.0, 10.0, 3) for _ in range(20)]


@pytest.mark.parametrize(
    ("enu", "ned"),
    [
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # east
        ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),  # north
        ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up is minus down
        ((3.0, -2.0, 5.0), (-2.0, 3.0, -5.0)),
    ],
)
def test_known_vectors(enu: tuple[float, ...], ned: tuple[float, ...]) -> None:
    assert f.vector_enu_to_ned(enu) == pytest.approx(ned)
    assert f.vector_ned_to_enu(ned) == pytest.approx(enu)
    assert f.position_world_enu_to_local_ned(enu) == pytest.approx(ned)
    assert f.position_local_ned_to_world_enu(ned) == pytest.approx(enu)


@pytest.mark.parametrize("v", RANDOM_VECTORS)
def test_round_trips(v: np.ndarray) -> None:
    origin = np.array([12.5, -3.0, 1.25])
    assert f.vector_ned_to_enu(f.vector_enu_to_ned(v)) == pytest.approx(v)
    assert f.vector_enu_to_ned(f.vector_ned_to_enu(v)) == pytest.approx(v)
    p_ned = f.position_world_enu_to_local_ned(v, origin)
    assert f.position_local_ned_to_world_enu(p_ned, origin) == pytest.approx(v)
    p_enu = f.position_local_ned_to_world_enu(v, origin)
    assert f.position_world_enu_to_local_ned(p_enu, origin) == pytest.approx(v)


def test_norm_is_preserved() -> None:
    for v in RANDOM_VECTORS:
        assert np.linalg.norm(f.vector_enu_to_ned(v)) == pytest.approx(np.linalg.norm(v))


def test_origin_offset() -> None:
    origin = (10.0, -5.0, 2.0)  # world ENU of the vehicle's NED origin
    # At the origin the vehicle is at local (0, 0, 0).
    assert f.position_world_enu_to_local_ned(origin, origin) == pytest.approx((0.0, 0.0, 0.0))
    # 1 m north and 3 m up of the origin: local north 1, down -3.
    assert f.position_world_enu_to_local_ned((10.0, -4.0, 5.0), origin) == pytest.approx(
        (1.0, 0.0, -3.0)
    )
    # Local 2 m east and 1 m down: world (12, -5, 1).
    assert f.position_local_ned_to_world_enu((0.0, 2.0, 1.0), origin) == pytest.approx(
        (12.0, -5.0, 1.0)
    )


def test_two_vehicles_share_the_world_frame() -> None:
    origin_a, origin_b = np.array([0.0, 0.0, 0.0]), np.array([4.0, 3.0, 0.0])
    world = np.array([2.0, 1.0, 1.5])
    ned_a = f.position_world_enu_to_local_ned(world, origin_a)
    ned_b = f.position_world_enu_to_local_ned(world, origin_b)
    assert ned_a - ned_b == pytest.approx(f.vector_enu_to_ned(origin_b - origin_a))
    assert f.position_local_ned_to_world_enu(ned_a, origin_a) == pytest.approx(
        f.position_local_ned_to_world_enu(ned_b, origin_b)
    )


def test_free_vectors_ignore_the_origin() -> None:
    origin = (100.0, 200.0, 3.0)
    p, v, a = f.setpoint_world_enu_to_local_ned(
        (101.0, 200.0, 3.0), (1.0, 2.0, 3.0), (0.5, 0.0, -9.0), origin
    )
    assert p == pytest.approx((0.0, 1.0, 0.0))
    assert v == pytest.approx((2.0, 1.0, -3.0))
    assert a == pytest.approx((0.0, 0.5, 9.0))
    back = f.setpoint_local_ned_to_world_enu(p, v, a, origin)
    assert back[0] == pytest.approx((101.0, 200.0, 3.0))
    assert back[1] == pytest.approx((1.0, 2.0, 3.0))
    assert back[2] == pytest.approx((0.5, 0.0, -9.0))


def test_inputs_are_not_modified_and_outputs_are_new() -> None:
    v = np.array([1.0, 2.0, 3.0])
    out = f.vector_enu_to_ned(v)
    out[0] = 99.0
    assert v == pytest.approx((1.0, 2.0, 3.0))
    assert f.vector_enu_to_ned([1, 2, 3]).dtype == np.float64


@pytest.mark.parametrize("bad", [(1.0, 2.0), np.zeros((1, 3)), np.zeros(4)])
def test_wrong_shape_is_rejected(bad: object) -> None:
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        f.vector_enu_to_ned(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="origin_enu"):
        f.position_world_enu_to_local_ned((0.0, 0.0, 0.0), bad)  # type: ignore[arg-type]


def test_agent_reexports_the_single_implementation() -> None:
    assert agent_frames.vector_enu_to_ned is f.vector_enu_to_ned
    assert agent_frames.position_local_ned_to_world_enu is f.position_local_ned_to_world_enu
