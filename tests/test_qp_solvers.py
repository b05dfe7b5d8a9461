"""The planner's QP solvers: DAQP (the first solver) against Clarabel on real planner QPs,
the fallback to Clarabel when DAQP fails, DAQP's dense form of the QP, and its warm start."""

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agent import qp_daqp
from agent.commitment import Commitment
from agent.neighbour_set import NeighbourPrediction
from agent.plan_layout import PlanLayout
from agent.planner import Planner, PlannerConfig, PlannerError, PlanStatus, Trajectory
from agent.qp import QpProblem, QpSolution, QpTemplates, with_data
from agent.qp_daqp import DaqpQp, carried, daqp_form
from agent.qp_structure import QpStructure

CFG = PlannerConfig(bounds_min=(-4, -4, 0), bounds_max=(4, 4, 3), solver="daqp")
CONFLICTS = (1, 3, 7, 15)


def _crossing(rng: np.random.Generator, k: int, ts: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[NeighbourPrediction]]:
    """A drone at a random place and speed heading for a random goal, and ``k`` neighbours
    that cross its straight-on path at random times from random directions."""
    p0 = rng.uniform([-2.5, -2.5, 0.8], [2.5, 2.5, 2.2])
    goal = rng.uniform([-3.5, -3.5, 0.5], [3.5, 3.5, 2.5])
    v0 = 0.7 * (goal - p0) / max(np.linalg.norm(goal - p0), 1e-3) + rng.normal(0, 0.05, 3)
    own = p0 + ts[:, None] * v0
    nbs = []
    for j in range(k):
        s = int(rng.integers(2, len(ts) - 1))
        ang = rng.uniform(0, 2 * np.pi)
        vel = 0.8 * np.array([np.cos(ang), np.sin(ang), rng.uniform(-0.1, 0.1)])
        pos = own[s] + rng.normal(0, 0.1, 3) + (ts - ts[s])[:, None] * vel
        nbs.append(NeighbourPrediction(f"n{j}", pos))
    return p0, v0, goal, nbs


def _straight(planner: Planner, p0: np.ndarray, v0: np.ndarray) -> Trajectory:
    """A previous plan straight on at ``v0`` (control points at the Greville abscissae)."""
    b = planner.basis
    greville = np.array([b.knots[m + 1 : m + 1 + b.degree].mean() for m in range(b.n_ctrl)])
    return Trajectory(ctrl=p0 + greville[:, None] * v0, t0=0.0, basis=b)


def _violation(st: QpStructure, x: np.ndarray) -> float:
    """The largest violation of ``A x <= b`` [m] (Clarabel's form of the QP as filled)."""
    return float(np.max(with_data(st.a_matrix, st.a_data) @ x - st.b))


@pytest.mark.parametrize("k", CONFLICTS)
def test_daqp_finds_clarabels_optimum_on_real_planner_qps(k: int) -> None:
    """80 planner QPs per conflict count (320 in all), each as the planner filled and
    DAQP solved it, solved again by Clarabel on the same buffers: the same objective
    within 1e-6 relative, DAQP's solution within 1e-6 m of every constraint, and DAQP
    never failed."""
    rng = np.random.default_rng(100 + k)
    planner = Planner(CFG)
    assert planner.solver == "daqp"
    worst_obj = worst_row = 0.0
    for _ in range(80):
        p0, v0, goal, nbs = _crossing(rng, k, planner.sample_times)
        planner.prev_plan = _straight(planner, p0, v0)
        res = planner.plan(p0, v0, goal, nbs, 0.0)
        assert res.status is PlanStatus.OK and res.solver == "daqp"
        st, sol = planner._last  # type: ignore[misc]
        assert sol.solver == "daqp" and planner.export_qp()["obj"] == sol.obj
        ref = st.clarabel().solve()
        assert ref.solved and ref.solver == "clarabel"
        worst_obj = max(worst_obj, abs(sol.obj - ref.obj) / max(1.0, abs(ref.obj)))
        worst_row = max(worst_row, _violation(st, sol.x))
    assert planner.solver_fallbacks == 0
    assert worst_obj < 1e-6
    assert worst_row < 1e-6


def _problem(cfg: PlannerConfig = CFG) -> QpProblem:
    layout = PlanLayout(cfg)
    return QpProblem(cfg, layout, Commitment(cfg, layout).rows_free)


@pytest.mark.parametrize("k", [0, 2, 9])
def test_the_dense_form_has_the_rows_of_the_qp(k: int) -> None:
    """For random A's neighbour entries, b and x, DAQP's form violates its bounds by as
    much as Clarabel's form its rows: the same constraints, paired and moved."""
    problem = _problem()
    templates = QpTemplates()
    st = QpStructure(templates.get(problem, k), k, problem.n_free)
    form = daqp_form(problem, templates.get(problem, k), k)
    assert templates.derived(problem, k, "daqp", daqp_form) is templates.derived(
        problem, k, "daqp", daqp_form)
    rng = np.random.default_rng(k)
    n_pairs = form.lower_rows.size
    assert form.a.shape == (n_pairs + k * problem.n_free, 9 + k)
    assert n_pairs == 21 + 15  # 3 axes x 7 dynamic rows, 3 axes x 5 commitment samples
    for _ in range(20):
        st.a_data[st.nb_pos] = rng.normal(size=(k, 1, 3))
        st.b[problem.n_box_rows :] = rng.uniform(0.0, 2.0, st.b.size - problem.n_box_rows)
        x = rng.normal(0, 2.0, st.q.size)
        x[9:] = np.abs(x[9:])  # slacks inside their bound; the rest anywhere
        a = form.a.copy()
        a.flat[form.nb_flat] = st.a_data[st.nb_pos]
        upper, lower = st.b[form.upper_rows], -st.b[form.lower_rows]
        ax = a @ x
        gaps = np.concatenate([ax - upper, lower - ax[:n_pairs], x - form.x_upper,
                               form.x_lower - x])
        assert gaps.max() == pytest.approx(_violation(st, x), abs=1e-12)


def _flight(planner: Planner, periods: int, seed: int):
    """A drone flying through crossing traffic for ``periods`` periods, following each
    plan exactly; yields each period's result."""
    rng = np.random.default_rng(seed)
    ts = planner.sample_times
    h = planner.config.h
    p, v, goal = np.array([-3.0, 0.0, 1.2]), np.zeros(3), np.array([3.0, 0.3, 1.4])
    starts = [(rng.uniform([-2, -4, 0.9], [2, -1, 1.5]), rng.uniform(0.3, 0.6))
              for _ in range(12)]
    for i in range(periods):
        now = i * h
        nbs = [NeighbourPrediction(f"n{j}", s + (now + ts)[:, None] * np.array([0, sp, 0]))
               for j, (s, sp) in enumerate(starts)]
        res = planner.plan(p, v, goal, nbs, now)
        yield res
        p, v, _ = res.plan.sample(now + h)


def test_a_warm_start_finds_the_cold_starts_solution_in_fewer_iterations() -> None:
    """Each period's QP along a flight, solved warm by the planner (from the previous
    period's working set) and cold by a new DAQP workspace on the same buffers: the same
    solution within 1e-6 m and objective within 1e-9 relative, with at most 60 % of the
    active-set iterations warm (57 % on this flight)."""
    planner = Planner(CFG)
    warm_iters = cold_iters = constrained = 0
    for res in _flight(planner, 60, seed=3):
        assert res.status is PlanStatus.OK and res.solver == "daqp"
        st, warm_sol = planner._last  # type: ignore[misc]
        warm: Any = st.first
        warm_iters += warm.iterations
        cold = DaqpQp(warm.form, st.q.copy(), st.a_data.copy(), st.b.copy(), st.nb_pos,
                      st.n_y)
        cold_sol = cold.solve()
        cold_iters += cold.iterations
        assert cold_sol.solved
        assert np.allclose(warm_sol.x, cold_sol.x, atol=1e-6, rtol=0)
        assert warm_sol.obj == pytest.approx(cold_sol.obj, rel=1e-9, abs=1e-12)
        constrained += res.conflicts > 0
    assert constrained >= 20  # neighbours constrained in most periods
    assert planner.solver_fallbacks == 0
    assert warm_iters < 0.6 * cold_iters


def test_the_next_solve_starts_from_the_first_solve_not_the_re_solve_without_commitment():
    """A period's QP, its re-solve with the commitment rows off, then the same QP again:
    it starts from the first solve's working set (the commitment rows the re-solve let
    go), and takes a single iteration to the same solution."""
    planner = Planner(CFG)
    rng = np.random.default_rng(9)
    p0, v0, _, nbs = _crossing(rng, 3, planner.sample_times)
    planner.prev_plan = _straight(planner, p0, v0)
    planner.plan(p0, v0, p0 - 2.0 * v0, nbs, 0.0)  # the goal behind: the commitment holds
    st, _ = planner._last  # type: ignore[misc]
    daqp: Any = st.first
    tail = st.b[-30:]
    kept = tail.copy()
    first = daqp.solve()
    n = st.q.size
    commit_rows = daqp.active[n + 21 : n + 36]  # the 15 commitment pairs' flags
    assert first.solved and np.count_nonzero(commit_rows) >= 2
    tail[:] = 1e6  # off, as the commitment's re-solve
    free = daqp.solve_again()
    assert free.solved and free.obj < first.obj - 1e-6
    tail[:] = kept
    daqp.start_from(daqp, st.ids, st.ids)
    again = daqp.solve()
    assert daqp.iterations == 1 and np.allclose(again.x, first.x, atol=1e-9)


def _cold(st: QpStructure) -> tuple[QpSolution, int]:
    """The QP of ``st``'s buffers as they are, solved cold by a new DAQP workspace: its
    solution and active-set iterations."""
    daqp: Any = st.first
    cold = DaqpQp(daqp.form, st.q.copy(), st.a_data.copy(), st.b.copy(), st.nb_pos, st.n_y)
    return cold.solve(), cold.iterations


def test_the_re_solve_without_commitment_starts_without_its_rows_and_finds_clarabels_optimum(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """60 planner QPs with 7 conflicts, each solved, then solved again with the commitment
    rows off (its re-solve) in a new workspace: from the first solve's working set less
    those rows, the same optimum as Clarabel's (objective within 1e-6 relative) and as a
    cold start's (within 1e-9 m), in fewer active-set iterations in all."""
    rng = np.random.default_rng(21)
    iters_less = iters_cold = 0
    monkeypatch.setattr(Commitment, "yield_to_separation", lambda self, st, sol: sol)
    for _ in range(60):
        planner = Planner(CFG)  # the re-solve's workspace made anew
        p0, v0, goal, nbs = _crossing(rng, 7, planner.sample_times)
        planner.prev_plan = _straight(planner, p0, v0)
        planner.plan(p0, v0, goal, nbs, 0.0)
        st, first = planner._last  # type: ignore[misc]
        daqp: Any = st.first
        tail = st.b[-planner.commitment.n_rows :]
        assert first.solved and not np.all(tail >= 1e6)
        tail[:] = 1e6  # off, as the commitment's re-solve
        free = daqp.solve_again()
        iters_less += daqp.iterations
        cold, iters = _cold(st)
        iters_cold += iters
        clar = st.clarabel().solve()
        assert free.solved and cold.solved and clar.solved
        assert free.obj == pytest.approx(clar.obj, rel=1e-6, abs=1e-9)
        assert np.allclose(free.x[: st.n_y], cold.x[: st.n_y], atol=1e-9, rtol=0)
    assert iters_less < iters_cold


def test_the_re_solves_keep_their_own_working_set_from_period_to_period(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """40 scenes with 7 crossing neighbours, each planned one period earlier first, as in
    flight: the commitment's re-solves, each from the previous re-solve's working set (its
    own workspace, carried over to the period's neighbours), find a cold start's solution
    (within 1e-9 m) in at most 60 % of its active-set iterations in all (53 % here; from
    the first solve's working set less the commitment rows, 102 %), and the first solves
    keep theirs (the first solve of the same QP again takes one iteration)."""
    rng = np.random.default_rng(5)
    planner = Planner(CFG)
    h = planner.config.h
    resolved = iters_warm = iters_cold = 0
    solve_again = DaqpQp.solve_again

    def checked(daqp: DaqpQp) -> QpSolution:
        nonlocal resolved, iters_warm, iters_cold
        sol = solve_again(daqp)
        iters_warm += daqp.iterations
        cold, iters = _cold(planner._structs[daqp.q.size - daqp.n_y])
        iters_cold += iters
        assert sol.solved and cold.solved
        assert np.allclose(sol.x, cold.x, atol=1e-9, rtol=0)
        resolved += 1
        return sol

    monkeypatch.setattr(DaqpQp, "solve_again", checked)
    for _ in range(40):
        p0, v0, goal, nbs = _crossing(rng, 7, planner.sample_times)
        before = [NeighbourPrediction(nb.id, nb.positions - (nb.positions[1] - nb.positions[0]))
                  for nb in nbs]  # one period earlier: h back along its straight line
        for p, t, scene in ((p0 - h * v0, -h, before), (p0, 0.0, nbs)):
            planner.prev_plan = _straight(planner, p, v0)
            planner.prev_plan = Trajectory(planner.prev_plan.ctrl, t, planner.basis)
            planner.plan(p, v0, goal, scene, t)
        st, sol = planner._last  # type: ignore[misc]
        daqp: Any = st.first
        tail = st.b[-planner.commitment.n_rows :]
        if sol.solved and not np.all(tail >= 1e6):  # the plan is the first solve's
            daqp.start_from(daqp, st.ids, st.ids)
            again = daqp.solve()
            assert daqp.iterations == 1 and np.allclose(again.x, sol.x, atol=1e-9)
    assert resolved >= 20
    assert iters_warm <= 0.6 * iters_cold


def test_a_working_set_is_carried_over_row_by_row_and_neighbour_by_neighbour() -> None:
    """From neighbours (a, b, c) to (c, d, a), 9 decision variables (3 free points) and 2
    two-sided rows: y's bounds and the pairs as they were, c's and a's slack bound and rows
    moved to their new places, d's inactive."""
    n_y, pairs, nf = 9, 2, 3
    old = np.arange(1, n_y + 3 + pairs + 3 * nf + 1, dtype=np.intc)  # distinct flags
    new = carried(old, ("a", "b", "c"), ("c", "d", "a"), n_y, pairs)
    assert new.shape == old.shape
    assert np.array_equal(new[:n_y], old[:n_y])
    assert list(new[n_y : n_y + 3]) == [old[n_y + 2], 0, old[n_y]]  # slack bounds
    rows_old, rows_new = old[n_y + 3 + pairs :], new[n_y + 3 + pairs :]
    assert np.array_equal(new[n_y + 3 : n_y + 3 + pairs], old[n_y + 3 : n_y + 3 + pairs])
    assert np.array_equal(rows_new, np.r_[rows_old[6:9], [0, 0, 0], rows_old[0:3]])
    fewer = carried(old, ("a", "b", "c"), ("b",), n_y, pairs)
    assert fewer.size == n_y + 1 + pairs + nf and fewer[n_y] == old[n_y + 1]
    assert np.array_equal(fewer[-nf:], rows_old[3:6])


# --------------------------------------------------------------------------- fallback
def _one_conflict(planner: Planner) -> list[NeighbourPrediction]:
    ts = planner.sample_times
    return [NeighbourPrediction("j", np.stack([1.0 - 0.8 * ts, 0 * ts, 1 + 0 * ts], axis=1))]


def _plan(planner: Planner):
    planner.prev_plan = None  # each plan from scratch, no commitment
    return planner.plan(np.array([-1.0, 0.0, 1.0]), np.array([0.5, 0, 0]),
                        np.array([1.5, 0.0, 1.0]), _one_conflict(planner), 0.0)


def test_clarabel_solves_what_daqp_fails_and_the_fallback_is_counted(monkeypatch) -> None:
    reference = _plan(Planner(replace(CFG, solver="clarabel")))
    assert reference.solver == "clarabel"
    planner = Planner(CFG)
    assert _plan(planner).solver == "daqp" and planner.solver_fallbacks == 0
    st = planner._structs[1]
    st.first.model.settings = {"iter_limit": 1}  # type: ignore[attr-defined]
    res = _plan(planner)  # DAQP stops at its iteration limit: Clarabel plans
    assert res.status is PlanStatus.OK and res.solver == "clarabel"
    assert planner.solver_fallbacks == 1 and st.failure == "daqp: MaxIterations"
    assert planner.solver_failure == "daqp: MaxIterations"
    assert np.allclose(res.plan.ctrl, reference.plan.ctrl, atol=1e-5)

    def broken(self: DaqpQp) -> Any:
        raise RuntimeError("workspace lost")

    monkeypatch.setattr(DaqpQp, "solve", broken)
    res = _plan(planner)
    assert res.status is PlanStatus.OK and res.solver == "clarabel"
    assert planner.solver_fallbacks == 2
    assert st.failure == "daqp: RuntimeError: workspace lost"

    def nan(self: DaqpQp) -> QpSolution:  # "solved", with a non-finite entry
        return QpSolution("Solved", np.full(self.q.size, np.nan), 0.0, 0.0, self.n_y, "daqp")

    monkeypatch.setattr(DaqpQp, "solve", nan)
    res = _plan(planner)
    assert res.solver == "clarabel" and planner.solver_fallbacks == 3
    assert st.failure == "daqp: non-finite solution"
    assert np.allclose(res.plan.ctrl, reference.plan.ctrl, atol=1e-5)


def test_a_solve_again_after_a_failed_solve_takes_all_the_data_again() -> None:
    """A re-solve (b changed) after a failed DAQP solve does not trust the workspace: with
    q and b both changed it finds Clarabel's optimum of the new QP."""
    planner = Planner(CFG)
    _plan(planner)
    st = planner._structs[1]
    daqp: Any = st.first
    daqp.model.settings = {"iter_limit": 1}
    assert daqp.solve().status == "MaxIterations" and not daqp.warm
    daqp.model.settings = {"iter_limit": qp_daqp.ITER_LIMIT}
    st.q[:9] *= 1.5
    st.b[-30:] += 0.05
    again = daqp.solve_again()
    ref = st.clarabel().solve()
    assert again.solved and ref.solved
    assert again.obj == pytest.approx(ref.obj, rel=1e-6)


def test_a_daqp_that_cannot_set_the_qp_up_leaves_clarabel_to_solve_it(monkeypatch) -> None:
    def refuse(self: DaqpQp, *args: Any) -> None:
        raise ValueError("DAQP could not set the QP up (exit flag -5)")

    monkeypatch.setattr(DaqpQp, "__init__", refuse)
    planner = Planner(CFG)
    res = _plan(planner)
    assert res.status is PlanStatus.OK and res.solver == "clarabel"
    assert planner._structs[1].failure == "daqp: ValueError: DAQP could not set the QP up " \
        "(exit flag -5)"


def test_an_infeasible_qp_falls_back_to_clarabel_then_to_braking() -> None:
    """A velocity beyond what the acceleration limit can absorb: DAQP finds the QP
    infeasible, Clarabel too, and the plan brakes from the measured state."""
    planner = Planner(replace(CFG, v_max=(0.2, 0.2, 0.2), a_max=(0.1, 0.1, 0.1)))
    v = np.array([1.0, 0.0, 0.0])
    res = planner.plan(np.array([0.0, 0.0, 1.0]), v, np.array([1.0, 0.0, 1.0]), [], 0.0)
    assert res.status is PlanStatus.FALLBACK and res.solver == ""
    assert planner.solver_fallbacks == 1
    assert planner._structs[0].failure == "daqp: PrimalInfeasible"
    assert res.solver_status not in ("Solved", "AlmostSolved")  # Clarabel's verdict
    p0, v0, _ = res.plan.sample(0.0)
    assert np.allclose(p0, [0, 0, 1]) and np.allclose(v0, v)
    # the next feasible period starts cold and is solved by DAQP again
    ok = planner.plan(np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0.0, 1.0]),
                      [], 3.0)
    assert ok.status is PlanStatus.OK and ok.solver == "daqp"


# --------------------------------------------------------------------------- settings
def test_the_solver_setting_is_checked_and_auto_picks_daqp_when_installed(monkeypatch):
    with pytest.raises(PlannerError, match=r"solver.*one of auto, daqp, clarabel"):
        Planner(replace(CFG, solver="osqp"))
    assert Planner(replace(CFG, solver="auto")).solver == "daqp"
    assert Planner(replace(CFG, solver="clarabel")).solver == "clarabel"
    monkeypatch.setattr(qp_daqp, "available", lambda: False)
    assert Planner(replace(CFG, solver="auto")).solver == "clarabel"
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "daqp" else real(name, *a))
    with pytest.raises(PlannerError, match="needs the daqp package"):
        Planner(CFG)


def test_the_agent_logs_a_fallback_to_clarabel_and_flies_on(monkeypatch, caplog) -> None:
    """DAQP failing in every period: the agent still flies to its goal on Clarabel's plans,
    and says so (at most once every 5 s)."""
    from tests.test_runtime import make, run_for

    def broken(self: DaqpQp) -> Any:
        raise RuntimeError("workspace lost")

    monkeypatch.setattr(DaqpQp, "solve", broken)
    rt, veh, _, clock = make(goal=(1.0, 0.0, 1.0), wait=False)
    assert rt.planner.solver == "daqp"
    with caplog.at_level("WARNING", logger="agent"):
        run_for(rt, clock, 6.0)
    assert np.linalg.norm(veh.p - [1.0, 0.0, 1.0]) < 0.1
    assert rt.planner.solver_fallbacks == 30 and rt.fallbacks == 0  # every period
    said = [r.getMessage() for r in caplog.records if "Clarabel solved it" in r.getMessage()]
    assert len(said) == 2  # at 0 s and 5 s
    assert "daqp: RuntimeError: workspace lost" in said[0]


def test_a_scenarios_planner_table_chooses_the_solver(tmp_path) -> None:
    from agent.config import planner_config_for
    from protocol.scenario import ScenarioError, load_scenario_file
    from tests.test_scenario_files import GOOD, write

    chosen = planner_config_for(load_scenario_file(write(tmp_path, GOOD.replace(
        "tilt_deg = 15.0", 'tilt_deg = 15.0\nsolver = "clarabel"', 1))))
    assert chosen.solver == "clarabel" and Planner(chosen).solver == "clarabel"
    bad = write(tmp_path, GOOD.replace("tilt_deg = 15.0", 'solver = "osqp"', 1))
    with pytest.raises(ScenarioError, match="solver"):
        planner_config_for(load_scenario_file(bad))
