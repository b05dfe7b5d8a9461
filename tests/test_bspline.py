"""The B-spline mathematics: partition of unity, derivative maps, endpoints, convex hull."""

import numpy as np
import pytest

from agent.bspline import SplineBasis, basis_matrix, clamped_uniform_knots

LAYOUTS = [(3, 6, 3.0), (3, 8, 4.0), (2, 5, 2.0), (4, 9, 3.0)]


@pytest.mark.parametrize(("p", "n", "T"), LAYOUTS)
def test_partition_of_unity_and_nonnegative(p, n, T):
    b = SplineBasis(p, n, T)
    ts = np.linspace(0, T, 301)
    m = b.basis(ts)
    assert m.shape == (301, n)
    assert np.allclose(m.sum(axis=1), 1.0, atol=1e-12)
    assert m.min() >= -1e-12


def test_knots_clamped_uniform():
    k = clamped_uniform_knots(3, 6, 3.0)
    assert k.tolist() == [0, 0, 0, 0, 1, 2, 3, 3, 3, 3]
    with pytest.raises(ValueError):
        clamped_uniform_knots(3, 3, 3.0)


@pytest.mark.parametrize(("p", "n", "T"), LAYOUTS)
def test_derivatives_match_finite_differences(p, n, T):
    rng = np.random.default_rng(1)
    b = SplineBasis(p, n, T)
    ctrl = rng.normal(size=(n, 3))
    ts = np.linspace(0.01, T - 0.01, 97)
    eps = 1e-6
    pos = lambda t: b.basis(t) @ ctrl  # noqa: E731
    fd_v = (pos(ts + eps) - pos(ts - eps)) / (2 * eps)
    assert np.allclose(b.basis(ts, 1) @ ctrl, fd_v, atol=1e-5)
    vel = lambda t: b.basis(t, 1) @ ctrl  # noqa: E731
    fd_a = (vel(ts + eps) - vel(ts - eps)) / (2 * eps)
    # the acceleration of a cubic is piecewise linear: away from the knots FD is exact
    knots = np.unique(b.knots)
    away = np.min(np.abs(ts[:, None] - knots[None, :]), axis=1) > 1e-4
    assert np.allclose((b.basis(ts, 2) @ ctrl)[away], fd_a[away], atol=1e-4)


def test_polynomial_form_matches_cox_de_boor():
    b = SplineBasis()
    ts = np.linspace(0, 3, 1001)
    assert np.allclose(b.basis(ts), basis_matrix(b.knots, 3, ts), atol=1e-12)


def test_endpoint_interpolation_and_derivatives_at_start():
    rng = np.random.default_rng(2)
    b = SplineBasis()
    ctrl = rng.normal(size=(6, 3))
    p0, v0, _ = b.evaluate(ctrl, 0.0)
    p1, _, _ = b.evaluate(ctrl, 3.0)
    assert np.allclose(p0, ctrl[0]) and np.allclose(p1, ctrl[-1])
    # start velocity = 3 / (T/3) * (P1 - P0)
    assert np.allclose(v0, 3.0 * (ctrl[1] - ctrl[0]))
    # past the horizon the plan holds its end point
    p_late, v_late, a_late = b.evaluate(ctrl, 5.0)
    assert np.allclose(p_late, ctrl[-1]) and not v_late.any() and not a_late.any()


def test_convex_hull_containment_per_segment():
    rng = np.random.default_rng(3)
    b = SplineBasis()
    for _ in range(20):
        ctrl = rng.uniform(-1, 1, size=(6, 3))
        for seg in range(3):
            ts = np.linspace(seg, seg + 1, 50)
            pts = b.basis(ts) @ ctrl
            hull = ctrl[seg : seg + 4]
            # componentwise bounds of the segment's 4 control points bound the curve
            assert np.all(pts >= hull.min(axis=0) - 1e-12)
            assert np.all(pts <= hull.max(axis=0) + 1e-12)
        # and the derivative control points bound the velocity everywhere
        vel = b.basis(np.linspace(0, 3, 200), 1) @ ctrl
        vc = b.vel_map @ ctrl
        assert np.all(np.abs(vel) <= np.abs(vc).max(axis=0) + 1e-12)


def _fitted(b: SplineBasis) -> bool:
    """Whether ``b``'s basis evaluates: finite values, derivatives, and a partition of 1."""
    try:
        with np.errstate(all="ignore"):
            ts = np.linspace(0.0, b.horizon_s, 2 * (b.n_ctrl - b.degree) + 1)
            rows = [b.basis(ts, d) for d in (0, 1, 2)]
    except Exception:  # LinAlgError, ZeroDivisionError, IndexError (no knot span)
        return False
    return bool(all(np.isfinite(r).all() for r in rows)
                and np.allclose(rows[0].sum(axis=1), 1.0))


def test_check_accepts_every_wire_layout_and_refuses_the_ones_that_cannot_be_fitted():
    """Every layout a Plan may carry passes check() and evaluates to rounding; horizons whose
    powers leave the floats (1e-300: a singular fit, 5e-324: a division by zero) are refused
    by check() without fitting, and each such horizon does fail to fit."""
    from protocol.messages import MAX_CTRL_PTS, MAX_DEGREE, MAX_HORIZON_S, MIN_HORIZON_S

    for p in range(1, MAX_DEGREE + 1):
        for n in range(max(4, p + 1), MAX_CTRL_PTS + 1):
            for T in (MIN_HORIZON_S, MAX_HORIZON_S):
                b = SplineBasis(p, n, T)
                b.check()
                assert np.allclose(b.basis(np.linspace(0, T, 37)),
                                   basis_matrix(b.knots, p, np.linspace(0, T, 37)), atol=1e-12)
    for T in (1e-300, 1e-120, 5e-324, 0.0, float("inf"), float("nan")):
        b = SplineBasis(3, 6, T)
        with pytest.raises(ValueError):
            b.check()
        assert "_poly_flat" not in b.__dict__  # refused before any fit
        assert not _fitted(b)


@pytest.mark.parametrize("p", [1, 2, 3, 4, 5])
def test_every_piece_length_check_accepts_fits(p):
    """check()'s float-range rule is sound: over piece lengths from 2**-1100 to 2**1000 s,
    each layout it accepts fits, and it accepts every length of 2**(±900 / p) or closer to 1."""
    accepted = []
    for e in range(-1100, 1000, 7):
        b = SplineBasis(p, p + 1, 2.0 ** e)
        try:
            b.check()
        except ValueError:
            continue
        accepted.append(e)
        assert _fitted(b), (p, e)
    assert min(accepted) <= -900 / p + 7 and max(accepted) >= 900 / p - 7  # |e| <= 900 / p
    assert not _fitted(SplineBasis(p, p + 1, 2.0 ** (-1030 / p)))  # where the fit fails


@pytest.mark.parametrize("layout", [(3, 6, 3.0), (2, 5, 1.7), (5, 12, 6.0), (1, 4, 0.05)])
def test_the_basis_at_one_time_is_the_row_of_many(layout) -> None:
    """One time goes through Python floats, many through arrays: the same row (to the
    rounding of the product), at every derivative, inside, at the knots, at both ends and
    beyond them; the position rows sum to 1."""
    basis = SplineBasis(*layout)
    seg = basis.segment_s
    ts = np.concatenate([[0.0, -0.0, -1.0, seg, 2 * seg, basis.horizon_s,
                          np.nextafter(basis.horizon_s, 0.0), 1.5 * basis.horizon_s],
                         np.random.default_rng(4).uniform(-0.2, 1.2, 200) * basis.horizon_s])
    for d in (0, 1, 2):
        many = basis.basis(ts, d)
        scale = max(1.0, float(np.abs(many).max()))
        for k, t in enumerate(ts):
            one = basis.basis(np.array([t]), d)
            assert one.shape == (1, basis.n_ctrl)
            assert np.abs(one[0] - many[k]).max() <= 1e-12 * scale, (t, d)
            if d == 0:
                assert one.sum() == pytest.approx(1.0, abs=1e-12)
