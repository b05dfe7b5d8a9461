"""The planner's parts alone: the plan layout, the braking plan, the commitment, the QP
templates and structures, the deadlock machine, yielding, and the planner's timer."""

from dataclasses import replace

import numpy as np
import pytest

from agent.braking import BrakingPlan
from agent.commitment import COMMIT_YIELD_M, Commitment
from agent.deadlock import DEADLOCK_ESCAPES, DeadlockResolver, GoalYield
from agent.neighbour_set import NeighbourPrediction
from agent.plan_layout import PlanLayout
from agent.planner import Planner, PlanResult, PlanStatus, Trajectory
from agent.planner_config import PlannerConfig
from agent.qp import OFF, QpProblem, QpSolution, QpTemplates
from agent.qp_structure import QpStructure

CFG = PlannerConfig()


# --------------------------------------------------------------------------- layout
def test_the_pinned_points_start_the_plan_at_the_measured_state() -> None:
    layout = PlanLayout(CFG)
    assert (layout.n_fixed, layout.n_free) == (2, 3)
    assert np.allclose(layout.sample_times, 0.2 * np.arange(16))
    p, v = np.array([0.5, -0.2, 1.0]), np.array([0.3, 0.1, -0.2])
    fixed = layout.fixed_points(p, v)
    ctrl = layout.ctrl(fixed, np.array([[1.0, 0.0, 1.0], [1.2, 0.1, 1.0], [1.5, 0.2, 1.1]]))
    assert ctrl.shape == (6, 3) and np.array_equal(ctrl[-1], ctrl[-2])  # ends at rest
    p0, v0, _ = layout.basis.evaluate(ctrl, 0.0)
    assert np.allclose(p0, p) and np.allclose(v0, v)
    y_part, fixed_part = layout.split(layout.basis.basis(layout.sample_times))
    assert y_part.shape == (16, 3) and fixed_part.shape == (16, 2)


# --------------------------------------------------------------------------- braking
def test_the_braking_plan_stops_in_0_353_m_from_1_m_s_within_2_m_s2() -> None:
    layout = PlanLayout(CFG)
    ctrl = BrakingPlan(layout).ctrl(layout.fixed_points(np.zeros(3), np.array([1.0, 0, 0])))
    end, v_end, _ = layout.basis.evaluate(ctrl, CFG.horizon_s - 1e-9)
    assert end[0] == pytest.approx(0.353, abs=5e-4) and np.allclose(end[1:], 0.0)
    assert np.allclose(v_end, 0.0, atol=1e-6)
    assert np.abs(layout.basis.acc_map @ ctrl).max() == pytest.approx(1.969, abs=1e-3)
    p0, v0, _ = layout.basis.evaluate(ctrl, 0.0)
    assert np.allclose(p0, 0.0) and np.allclose(v0, [1.0, 0.0, 0.0])


# --------------------------------------------------------------------------- commitment
def test_the_commitment_bound_is_offset_plus_accel_tau2_over_2_plus_the_tracking_error():
    c = Commitment(CFG, PlanLayout(CFG))
    assert c.n == 5 and c.n_rows == 30
    assert np.allclose(c.tau, [0.2, 0.4, 0.6, 0.8, 1.0])
    assert np.allclose(c.delta, [0.016, 0.034, 0.064, 0.106, 0.16])  # 0.01 + 0.15 tau^2
    bound = c.bound(np.array([0.02, 0.0, 0.0]), np.array([0.1, 0.0, 0.05]))
    assert np.allclose(bound[0], c.delta + 0.02 + 0.1 * c.tau)
    assert np.allclose(bound[1], c.delta)
    assert np.allclose(bound[2], c.delta + 0.05 * c.tau)
    assert Commitment(replace(CFG, commit_accel=0.0), PlanLayout(CFG)).n == 0


def test_the_commitment_rows_hold_the_previous_plan_within_the_bound() -> None:
    """For a previous plan that hovers at p, the rows say: at each committed sample, the
    new plan's free points' share of the position is within delta of p less the pinned
    points' share (+ row, then - row, per axis and sample)."""
    layout = PlanLayout(CFG)
    c = Commitment(CFG, layout)
    p = np.array([0.5, -0.5, 1.0])
    fixed = layout.fixed_points(p, np.zeros(3))
    own = np.repeat(p[None], 16, 0)
    tail = np.zeros(c.n_rows)
    c.fill(tail, own, fixed, np.zeros(3), np.zeros(3))
    rows = tail.reshape(3, c.n, 2)
    rest = p[:, None] - (c.rows_fixed @ fixed).T  # (3, n)
    assert np.allclose(rows[..., 0], c.delta + rest)
    assert np.allclose(rows[..., 1], c.delta - rest)
    c.release(tail)
    assert np.all(tail == OFF)


def test_the_commitment_rows_add_the_tracking_error_to_the_bound() -> None:
    """Any previous plan and tracking error: + rows bound + rest, - rows bound - rest, with
    bound = delta + track_p + track_v tau and rest = the previous plan less the pinned
    points' share, per axis and sample."""
    layout = PlanLayout(CFG)
    c = Commitment(CFG, layout)
    rng = np.random.default_rng(8)
    tail = np.zeros(c.n_rows)
    for _ in range(20):
        own, fixed = rng.normal(size=(16, 3)), rng.normal(size=(2, 3))
        track_p, track_v = rng.uniform(0, 0.1, 3), rng.uniform(0, 0.3, 3)
        c.fill(tail, own, fixed, track_p, track_v)
        rows = tail.reshape(3, c.n, 2)
        rest = own[1 : c.n + 1].T - (c.rows_fixed @ fixed).T  # (3, n)
        bound = c.bound(track_p, track_v)
        assert np.allclose(rows[..., 0], bound + rest, rtol=1e-13, atol=1e-13)
        assert np.allclose(rows[..., 1], bound - rest, rtol=1e-13, atol=1e-13)


class _FakeQp:
    """A QP with a b whose tail is the commitment rows, solved again on demand."""

    def __init__(self, n_rows: int, again: QpSolution) -> None:
        self.b = np.arange(40.0 + n_rows)
        self.again, self.solved_with = again, []

    def solve_again(self) -> QpSolution:
        self.solved_with.append(self.b.copy())
        return self.again


def _solution(slack_m: float, status: str = "Solved") -> QpSolution:
    return QpSolution(status, np.array([0.0, 0.0, 0.0, slack_m / 0.01]), 0.0, 0.1, 3)


@pytest.mark.parametrize(("slack", "again", "kept", "rows_off"), [
    (COMMIT_YIELD_M / 2, 0.0, "first", False),  # little slack: no re-solve
    (0.2, 0.0, "again", True),  # the separation wins
    (0.2, 0.3, "first", False),  # the re-solve needs more slack: keep the commitment
    (0.2, None, "first", False),  # the re-solve fails
])
def test_the_separation_wins_over_the_commitment_only_when_it_needs_less_slack(
        slack: float, again: float | None, kept: str, rows_off: bool) -> None:
    c = Commitment(CFG, PlanLayout(CFG))
    first = _solution(slack)
    second = _solution(0.0, "PrimalInfeasible") if again is None else _solution(again)
    qp = _FakeQp(c.n_rows, second)
    b0 = qp.b.copy()
    out = c.yield_to_separation(qp, first)  # type: ignore[arg-type]
    assert out is (second if kept == "again" else first)
    assert len(qp.solved_with) == (0 if slack < COMMIT_YIELD_M else 1)
    if qp.solved_with:  # solved with the commitment rows off, the rest as it was
        assert np.all(qp.solved_with[0][-c.n_rows:] == OFF)
        assert np.array_equal(qp.solved_with[0][:-c.n_rows], b0[:-c.n_rows])
    assert np.all(qp.b[-c.n_rows:] == OFF) == rows_off
    assert rows_off or np.array_equal(qp.b, b0)
    assert c.yields == int(rows_off)


# --------------------------------------------------------------------------- QP
def _problem(cfg: PlannerConfig = CFG) -> QpProblem:
    layout = PlanLayout(cfg)
    return QpProblem(cfg, layout, Commitment(cfg, layout).rows_free)


def test_the_refills_of_q_and_the_dynamic_rows_are_their_formulas() -> None:
    """q on y is G_fix P_fixed + g_goal target per axis plus the cruise term's
    G_cruise v_cruise, and each dynamic row pair's bounds are limit -+ M_fix P_fixed (the
    affine maps made once agree with the formulas)."""
    problem = _problem()
    st = QpStructure(QpTemplates().get(problem, 2), 2, problem.n_free)
    problem.fill_slack_cost(st)
    rng = np.random.default_rng(4)
    for i in range(40):  # targets near (braking at some samples) and far (cruising at all)
        fixed, target = rng.normal(size=(2, 3)), rng.normal(size=3) * (1.0 if i % 2 else 10.0)
        problem.fill_cost(st, fixed, target)
        problem.fill_limits(st, fixed)
        q_y = np.einsum("afx,xa->af", problem.g_fix, fixed) + problem.g_goal * target[:, None]
        q_y += (problem.g_cruise @ problem.cruise_velocity(fixed[0], target)).T
        assert np.allclose(st.q[: 3 * problem.n_free], q_y.ravel(), rtol=1e-13, atol=1e-15)
        assert np.all(st.q[3 * problem.n_free :] > 0)  # the slacks' linear weight
        r = 6 * problem.n_free
        rows = st.b[r : r + 2 * problem.dyn_lim.size].reshape(*problem.dyn_lim.shape, 2)
        share = (problem.dyn_x @ fixed).T
        assert np.allclose(rows[..., 0], problem.dyn_lim - share, rtol=1e-13, atol=1e-13)
        assert np.allclose(rows[..., 1], problem.dyn_lim + share, rtol=1e-13, atol=1e-13)


def test_the_templates_cache_gives_the_same_structure_for_the_same_config_and_k() -> None:
    templates = QpTemplates()
    a, b = _problem(), _problem()  # two planners' problems of one configuration
    t5 = templates.get(a, 5)
    assert templates.get(b, 5) is t5 and templates.get(a, 5) is t5
    assert (CFG, 5) in templates and (CFG, 8) in templates and len(templates) == 2  # cut from 8
    assert templates.get(a, 8) is not t5 and len(templates) == 2
    other = _problem(replace(CFG, max_conflicts=9))
    assert templates.get(other, 5) is not t5 and len(templates) == 4
    assert QpTemplates().get(a, 5) is not t5  # a cache of its own


def test_a_structure_has_the_rows_and_columns_of_its_k() -> None:
    """Per k: 6 n_free box rows, 6 per dynamic-limit row (3 velocity and 4 acceleration
    rows touch the free points), n_free + 1 per neighbour, 30 commitment rows; 3 n_free
    columns and a slack per neighbour."""
    problem = _problem()
    assert problem.dyn_f.shape == (7, 3) and problem.n_box_rows == 60
    for k in (0, 3, 9):
        st = QpStructure(QpTemplates().get(problem, k), k, 3)
        assert st.a_matrix.shape == (60 + 4 * k + 30, 9 + k) and st.q.shape == (9 + k,)
        assert st.nb_pos.shape == (k, 3, 3)


def test_planners_sharing_templates_plan_as_planners_with_their_own() -> None:
    shared = QpTemplates()
    pos, goal = np.array([-1.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    ts = np.arange(16) * 0.2
    nb = NeighbourPrediction("j", np.stack([1.0 - 0.8 * ts, 0 * ts, 1 + 0 * ts], axis=1))
    plans = []
    for templates in (shared, shared, None):
        pl = Planner(CFG, templates)
        plans.append(pl.plan(pos, np.array([0.5, 0, 0]), goal, [nb], 0.0).plan.ctrl)
    assert len(shared) == 2  # k = 1, cut from the template for 8
    assert all(np.array_equal(plans[0], c) for c in plans[1:])


# --------------------------------------------------------------------------- deadlock
def _hold(resolver: DeadlockResolver, times, dist=1.5, in_conflict=True) -> list[bool]:
    goal = np.array([1.5, 0.0, 1.2])
    return [resolver.update(t, goal, dist, in_conflict) for t in times]


def test_a_stall_is_detected_after_the_window_and_escapes_for_the_hold() -> None:
    r = DeadlockResolver(CFG)
    flags = _hold(r, [k * 0.2 for k in range(25)])
    assert flags.index(True) == 10  # 2.0 s: a whole window without progress
    assert flags[10:20] == [True] * 10 and flags[20:] == [False] * 5  # held 2 s
    assert r.detections == 1 and r.level == 1
    assert not any(_hold(DeadlockResolver(CFG), [k * 0.2 for k in range(25)],
                         in_conflict=False))  # nobody in the way: no deadlock
    near = DeadlockResolver(CFG)  # at the goal (within r_plan): no deadlock
    assert not any(_hold(near, [k * 0.2 for k in range(25)], dist=0.4))


def test_the_escapes_come_in_order_right_right_left_over_and_round_again() -> None:
    """Held in place: detections at 2, 6, 10, ... s (a 2 s escape, then a whole window);
    the targets' sides of the goal direction (+x; right is -y) and heights."""
    r = DeadlockResolver(CFG)
    pos, goal = np.array([0.0, 0.0, 1.2]), np.array([1.5, 0.0, 1.2])
    targets, level = [], 0
    for k in range(116):
        r.update(k * 0.2, goal, 1.5, True)
        if r.level != level:
            level = r.level
            targets.append(r.target(pos, goal))
    assert r.detections == 6 and level == 6
    expect = [(1.0, False), *DEADLOCK_ESCAPES, DEADLOCK_ESCAPES[0]]
    top = CFG.bounds_max[2] - CFG.deadlock_climb_m
    for t, (side, climb) in zip(targets, expect, strict=True):
        assert t[0] == pytest.approx(1.5)
        assert t[1] == pytest.approx(-side * CFG.deadlock_offset_m)
        assert t[2] == pytest.approx(top if climb else 1.2)


def test_restarting_the_progress_window_delays_the_detection() -> None:
    r = DeadlockResolver(CFG)
    assert not any(_hold(r, [k * 0.2 for k in range(6)]))  # 0 .. 1.0 s
    r.restart_progress()
    flags = _hold(r, [1.2 + k * 0.2 for k in range(15)])
    assert flags.index(True) == 10  # a whole window after 1.2 s


def test_an_agent_at_its_goal_yields_away_from_an_escaping_neighbour() -> None:
    y = GoalYield(CFG)
    goal = np.array([0.0, 0.0, 1.0])
    nbs = [NeighbourPrediction("a", np.repeat([[0.5, 0.0, 1.0]], 16, 0), escaping=True),
           NeighbourPrediction("b", np.repeat([[0.0, 0.5, 1.0]], 16, 0), escaping=True),
           NeighbourPrediction("c", np.repeat([[-0.5, 0.0, 1.0]], 16, 0))]  # not escaping
    t = y.target(goal, goal, nbs)
    assert np.allclose(t, goal + CFG.yield_m * np.array([-1.0, -1.0, 0.0]) / np.sqrt(2))
    assert y.count == 1
    assert np.array_equal(y.target(goal + [0.45, 0, 0], goal, nbs), goal)  # not at its goal
    assert y.count == 1


# --------------------------------------------------------------------------- planner
def test_the_injected_timer_is_the_only_clock_behind_qp_ms_and_step_ms() -> None:
    ticks = iter(range(100))
    pl = Planner(CFG, timer=lambda: float(next(ticks)))
    res = pl.plan(np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0.0, 1.0]), [], 5.0)
    # start (0), before the solve (1), after it (2), at the end (3) [s]
    assert res.qp_ms == 1000.0 and res.step_ms == 3000.0
    assert res.plan.t0 == 5.0  # planning runs on the caller's time
    brake = pl.brake(np.zeros(3), np.zeros(3), 6.0)
    assert brake.step_ms == 1000.0 and brake.status is PlanStatus.BRAKE


def test_the_flown_status_is_a_protocol_plan_status() -> None:
    traj = Trajectory(np.zeros((6, 3)), 0.0, PlanLayout(CFG).basis)

    def result(status: PlanStatus, deadlock: bool) -> PlanResult:
        return PlanResult(traj, status, "Solved", 0.0, 0.0, 0.0, 0.0, 0, deadlock)

    assert result(PlanStatus.OK, True).flown_status is PlanStatus.ESCAPE
    assert result(PlanStatus.OK, False).flown_status is PlanStatus.OK
    assert result(PlanStatus.FALLBACK, True).flown_status is PlanStatus.FALLBACK
    assert result(PlanStatus.BRAKE, True).flown_status is PlanStatus.BRAKE
