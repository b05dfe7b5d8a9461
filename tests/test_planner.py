"""The planner: constraint satisfaction, half-plane geometry, fallback, deadlock."""

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from agent.bvc import buffered_half_plane, first_conflict, select_constraints
from agent.planner import NeighbourPrediction, Planner, PlannerConfig, PlannerError, PlanStatus
from agent.qp import QpTemplates, build_template


def check_limits(plan, cfg, tol=1e-5):
    ctrl = plan.ctrl
    b = plan.basis
    ts = np.linspace(0, b.horizon_s, 301)
    pos, vel, acc = b.basis(ts) @ ctrl, b.basis(ts, 1) @ ctrl, b.basis(ts, 2) @ ctrl
    # position box holds on the free control points (the pinned start is the state)
    assert np.all(ctrl[2:] >= np.array(cfg.bounds_min) - tol)
    assert np.all(ctrl[2:] <= np.array(cfg.bounds_max) + tol)
    assert np.all(pos >= np.array(cfg.bounds_min) - tol)
    assert np.all(np.abs(vel) <= np.array(cfg.v_max) + tol)
    assert np.all(np.abs(acc) <= np.array(cfg.a_max) + tol)


def test_free_flight_respects_limits_and_heads_to_goal():
    cfg = PlannerConfig()
    pl = Planner(cfg)
    res = pl.plan(np.array([-1.2, -1.2, 1.0]), np.zeros(3), np.array([1.2, 1.2, 1.0]), [], 0.0)
    assert res.status == PlanStatus.OK and res.solver_status == "Solved"
    check_limits(res.plan, cfg)
    p_end, v_end, _ = res.plan.basis.evaluate(res.plan.ctrl, cfg.horizon_s - 1e-9)
    assert np.linalg.norm(p_end - [1.2, 1.2, 1.0]) < 0.6  # 3.4 m away: most of it in 3 s
    assert np.linalg.norm(v_end) < 1e-6  # plans end at rest
    # continuity with the measured state
    p0, v0, _ = res.plan.sample(0.0)
    assert np.allclose(p0, [-1.2, -1.2, 1.0]) and np.allclose(v0, 0.0)


def test_continuity_with_moving_state():
    pl = Planner()
    v = np.array([0.5, -0.3, 0.1])
    res = pl.plan(np.zeros(3) + [0, 0, 1], v, np.array([1.0, 1.0, 1.0]), [], 2.0)
    p0, v0, _ = res.plan.sample(2.0)
    assert np.allclose(p0, [0, 0, 1]) and np.allclose(v0, v)


def test_half_plane_geometry():
    xi, xj = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0])
    hp = buffered_half_plane(xi, xj, 0.4, np.ones(3))
    assert np.allclose(hp.w, [1, 0, 0])
    assert hp.beta == pytest.approx(0.5 - 0.2)
    hj = buffered_half_plane(xj, xi, 0.4, np.ones(3))
    # i's and j's sides are r apart
    assert (-hj.beta) - hp.beta == pytest.approx(0.4)
    # tilted planes stay parallel and r apart for the pair
    ti = buffered_half_plane(xi, xj, 0.4, np.ones(3), tilt_rad=math.radians(20))
    tj = buffered_half_plane(xj, xi, 0.4, np.ones(3), tilt_rad=math.radians(20))
    assert np.allclose(ti.w, -tj.w)
    assert (-tj.beta) - ti.beta == pytest.approx(0.4)
    # an obstacle takes the whole radius
    ho = buffered_half_plane(xi, xj, 0.4, np.ones(3), cooperative=False)
    assert ho.beta == pytest.approx(1.0 - 0.4)
    # ellipsoidal scaling: stretched z counts less
    hz = buffered_half_plane(np.zeros(3), np.array([0, 0, 1.0]), 0.4, np.array([1, 1, 2.0]))
    assert hz.w @ np.array([0, 0, 1.0]) - hz.beta == pytest.approx(0.3 / 2 + 0.2 * 2 - 0.2 * 2 + 0.05,
                                                                    abs=0.3)


def test_first_conflict_entry_keeps_approach_side():
    # two agents jump from 0.54 m apart to crossed between two samples
    t = np.linspace(0, 1, 6)[:, None]
    pi = np.hstack([0.6 - 1.2 * t, np.zeros_like(t), np.ones_like(t)])
    pj = np.hstack([-0.6 + 1.2 * t, np.zeros_like(t), np.ones_like(t)])
    _s, xi, xj = first_conflict(pi, pj, 0.4, np.ones(3))
    assert np.linalg.norm(xi - xj) == pytest.approx(0.4)
    assert xi[0] > xj[0]  # i still on its own side at the entry
    assert first_conflict(pi + [0, 5, 0], pj, 0.4, np.ones(3)) is None


def _passing(y: float, at: int) -> np.ndarray:
    """A prediction (16, 3) along -x at 0.1 m a sample, y [m] beside the origin at ``at``."""
    s = np.arange(16)
    return np.stack([0.1 * (at - s), np.full(16, y), np.zeros(16)], axis=1)


@pytest.mark.parametrize("guard_at_current", [False, True])
def test_conflicts_come_first_earliest_first_then_the_guarded_neighbours(
        guard_at_current: bool) -> None:
    """Around a hovering agent: conflicts (inside 0.3 m) first by their first sample inside,
    index order on a tie; then the neighbours passing within 1.0 m by the sample of their
    face (the closest approach, or the current positions: sample 0); one 2 m away is left
    out; at most max_count. Each face is the one-pair functions' at the same points."""
    own = np.zeros((16, 3))
    preds = np.stack([_passing(0.0, 9), _passing(0.1, 6), _passing(-0.1, 6),
                      _passing(0.6, 11), _passing(0.6, 4), _passing(2.0, 8)])
    kw = {"detect_radius": 0.3, "guard_radius": 1.0, "r_plan": 0.3, "theta": np.ones(3),
          "tilt_rad": math.radians(20), "guard_at_current": guard_at_current}
    sel, first, w, beta = select_constraints(own, preds, np.zeros(6), np.ones(6, bool),
                                             max_count=64, **kw)
    if guard_at_current:
        assert sel.tolist() == [1, 2, 0, 3, 4] and first.tolist() == [4, 4, 7, 0, 0]
    else:
        assert sel.tolist() == [1, 2, 0, 4, 3] and first.tolist() == [4, 4, 7, 4, 11]
    for j, s, wj, bj in zip(sel.tolist(), first.tolist(), w, beta, strict=True):
        hit = first_conflict(own, preds[j], 0.3, np.ones(3))
        x_i, x_j = (hit[1], hit[2]) if hit is not None else (own[s], preds[j, s])
        hp = buffered_half_plane(x_i, x_j, 0.3, np.ones(3), tilt_rad=kw["tilt_rad"])
        assert np.array_equal(wj, hp.w) and bj == hp.beta
    fewer = select_constraints(own, preds, np.zeros(6), np.ones(6, bool), max_count=4, **kw)
    assert np.array_equal(fewer[0], sel[:4]) and np.array_equal(fewer[2], w[:4])


def _head_on(pl, cfg, now=0.0):
    # j flies straight at i's path
    ts = now + pl.sample_times
    pj = np.stack([1.0 - 0.8 * (ts - now), np.zeros_like(ts), np.ones_like(ts)], axis=1)
    return NeighbourPrediction("j", pj)


def test_conflict_adds_constraint_and_plan_stays_on_its_side():
    cfg = PlannerConfig()
    pl = Planner(cfg)
    nb = _head_on(pl, cfg)
    res = pl.plan(np.array([-1.0, 0.0, 1.0]), np.array([0.5, 0, 0]), np.array([1.5, 0.0, 1.0]),
                  [nb], 0.0)
    assert res.conflicts == 1 and res.conflict_ids == ("j",)
    assert res.slack_max < 1e-6
    check_limits(res.plan, cfg)
    # the free control points lie on i's side of the buffered face
    own = pl.hover_plan(np.array([-1.0, 0.0, 1.0]), 0.0).positions_at(pl.sample_times)
    hit = first_conflict(own, nb.positions, cfg.r_plan, np.ones(3))
    assert hit is not None
    hp = buffered_half_plane(hit[1], hit[2], cfg.r_plan, np.ones(3),
                             tilt_rad=math.radians(cfg.tilt_deg))
    assert np.all(res.plan.ctrl[2:] @ hp.w <= hp.beta + 1e-6)


def test_slack_penalty_is_exact_far_from_the_goal() -> None:
    """4 m from the goal the tracking cost pulls hard; a feasible face must still hold
    without slack (with a linear weight of 1e4 the QP pays slack to get closer)."""
    p, goal = np.array([-1.5, 0.0, 1.0]), np.array([2.5, 0.0, 1.0])
    nb = NeighbourPrediction("j", np.tile([-0.5, 0.0, 1.0], (16, 1)))  # hovering 1 m ahead
    res = Planner(PlannerConfig()).plan(p, np.zeros(3), goal, [nb], 0.0)
    assert res.conflicts == 1 and res.slack_max < 1e-6
    weak = Planner(replace(PlannerConfig(), eta_linear=1e4)).plan(p, np.zeros(3), goal, [nb], 0.0)
    assert weak.slack_max > 0.01


def test_far_neighbour_adds_no_rows():
    pl = Planner()
    far = NeighbourPrediction("far", np.tile([5.0, 5.0, 1.0], (len(pl.sample_times), 1)))
    res = pl.plan(np.zeros(3) + [0, 0, 1], np.zeros(3), np.array([1, 0, 1.0]), [far], 0.0)
    assert res.conflicts == 0


def test_infeasible_problem_falls_back_to_braking():
    # a velocity beyond what the acceleration limit can absorb: the QP is infeasible
    cfg = replace(PlannerConfig(), v_max=(0.2, 0.2, 0.2), a_max=(0.1, 0.1, 0.1))
    pl = Planner(cfg)
    v = np.array([1.0, 0.0, 0.0])
    res = pl.plan(np.array([0.0, 0.0, 1.0]), v, np.array([1.0, 0.0, 1.0]), [], 0.0)
    assert res.status == PlanStatus.FALLBACK
    assert res.solver_status not in ("Solved", "AlmostSolved")
    p0, v0, _ = res.plan.sample(0.0)
    assert np.allclose(p0, [0, 0, 1]) and np.allclose(v0, v)  # continuous with the state
    _, v_end, _ = res.plan.sample(cfg.horizon_s - 1e-9)
    assert np.linalg.norm(v_end) < 0.05  # brakes to a stop


def test_bad_input_raises_planner_error():
    pl = Planner()
    with pytest.raises(PlannerError):
        pl.plan(np.array([np.nan, 0, 1]), np.zeros(3), np.zeros(3), [], 0.0)
    with pytest.raises(PlannerError):
        Planner(replace(PlannerConfig(), h=-1.0))


def _in_the_way(pos, cfg=PlannerConfig()):
    """A neighbour hovering 0.6 m ahead of ``pos`` (+x): constrained in every plan."""
    at = np.asarray(pos, float) + [0.6, 0.0, 0.0]
    return [NeighbourPrediction("w", np.repeat(at[None, :], cfg.n_samples + 1, 0))]


def test_deadlock_detected_and_target_moves_right():
    cfg = PlannerConfig()
    pl = Planner(cfg)
    # an agent held in place far from its goal, behind a neighbour: no progress for longer
    # than the window
    pos, goal = np.array([0.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    flags = []
    statuses = set()
    for k in range(20):
        res = pl.plan(pos, np.zeros(3), goal, _in_the_way(pos), k * cfg.h)
        flags.append(res.deadlock)
        statuses.add((res.deadlock, res.flown_status))
    assert any(flags)
    assert statuses == {(False, "ok"), (True, "escape")}  # what its plans carry on the wire
    target = pl.deadlock_resolver.target(pos, goal)
    assert target[1] < goal[1]  # to the right of +x is -y


def _stall_targets(pl, pos, goal, periods, t0=0.0):
    """Plan ``periods`` times held at ``pos`` behind a neighbour; the target at each new
    deadlock detection."""
    resolver = pl.deadlock_resolver
    targets, level = [], resolver.level
    for k in range(periods):
        pl.plan(pos, np.zeros(3), goal, _in_the_way(pos), t0 + k * pl.config.h)
        if resolver.level != level:
            level = resolver.level
            targets.append(resolver.target(pos, goal))
    return targets


def test_a_deadlock_that_persists_escalates_right_left_over():
    """Held in place, the agent is detected stalled every 4 s (a 2 s escape, then a whole
    window toward the goal that gets no closer than where the escape began); after the
    right-hand rule it tries it once more, then left, left and over, right and over, and round again; the
    climbing targets 0.1 m under the box's top (the agent is in the box's upper half)."""
    cfg = PlannerConfig()
    pl = Planner(cfg)
    pos, goal = np.array([0.0, 0.0, 1.2]), np.array([1.5, 0.0, 1.2])
    targets = _stall_targets(pl, pos, goal, 116)  # 23 s: detections at 2, 6, ..., 22 s
    assert len(targets) == 6
    side = [float(np.sign(t[1] - goal[1])) for t in targets]
    assert side == [-1.0, -1.0, 1.0, 1.0, -1.0, -1.0]  # right of +x is -y
    z = [round(float(t[2]), 6) for t in targets]
    top = cfg.bounds_max[2] - cfg.deadlock_climb_m
    assert z == [1.2, 1.2, 1.2, top, top, 1.2]
    low = _stall_targets(Planner(cfg), pos * [1, 1, 0] + [0, 0, 0.5],
                         goal * [1, 1, 0] + [0, 0, 0.5], 116)
    assert round(float(low[3][2]), 6) == cfg.bounds_min[2] + cfg.deadlock_climb_m  # under
    # without escalation every detection is the right-hand rule
    plain = _stall_targets(Planner(replace(cfg, deadlock_escalate=False)), pos, goal, 116)
    assert len(plain) == 6 and all(t[1] < goal[1] and t[2] == 1.2 for t in plain)
    with pytest.raises(PlannerError, match="deadlock_climb_m"):
        Planner(replace(cfg, deadlock_climb_m=1.5))  # more than half the box's height


def test_deadlock_detected_at_unaligned_planning_instants():
    """A live agent plans at its measured state's stamp, never at exact multiples of h:
    here 0-30 ms after each period's start, with one period missed. Held in place, it is
    still found stalled once a whole window has passed, and again and again (a window
    that dropped every entry older than its length would never count as whole here)."""
    cfg = PlannerConfig()
    pl = Planner(cfg)
    pos, goal = np.array([0.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    rng = np.random.default_rng(3)
    times = [k * cfg.h + float(rng.uniform(0.0, 0.03)) for k in range(130) if k != 17]
    detected = []
    for t in times:
        level = pl.deadlock_resolver.level
        pl.plan(pos, np.zeros(3), goal, _in_the_way(pos), t)
        if pl.deadlock_resolver.level != level:
            detected.append(t)
    # a whole window after the start, then the 2 s escape and a whole window after the
    # first instant past it (4 s apart at exact multiples of h, as in the test above)
    assert len(detected) == 6, detected
    assert 2.0 <= detected[0] <= 2.0 + cfg.h + 0.03
    gaps = np.diff(detected)
    assert np.all((gaps >= 4.0 - 0.03) & (gaps <= 4.0 + 2 * cfg.h + 0.03)), gaps


def test_a_new_goal_restarts_the_progress_window():
    """Holding its start (the goal is where it is) and then given a goal 3 m away, an agent
    has made no progress toward that goal yet, and is not stalled: the window restarts at
    the new goal. Held there for a whole window, it is."""
    cfg = PlannerConfig()
    pl = Planner(cfg)
    pos = np.array([0.0, 0.0, 1.0])
    for k in range(20):  # 4 s of holding
        assert not pl.plan(pos, np.zeros(3), pos, [], k * cfg.h).deadlock
    goal = np.array([3.0, 0.0, 1.0])
    flags = [pl.plan(pos, np.zeros(3), goal, _in_the_way(pos), (20 + k) * cfg.h).deadlock
             for k in range(12)]
    assert flags.index(True) == 10  # after a whole window (2 s) toward the new goal


def test_a_stall_with_no_neighbour_in_the_way_is_not_a_deadlock():
    """Held in place far from its goal with no neighbour constrained, an agent is not
    deadlocked: an escape cannot help it (the plant did not follow, or nothing is there to
    get around), and one would only send it circling its goal. With a neighbour in the way
    the same stall is one."""
    cfg = PlannerConfig()
    pos, goal = np.array([0.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    pl = Planner(cfg)
    assert not any(pl.plan(pos, np.zeros(3), goal, [], k * cfg.h).deadlock for k in range(30))
    assert pl.deadlocks == 0
    pl = Planner(cfg)
    assert any(pl.plan(pos, np.zeros(3), goal, _in_the_way(pos), k * cfg.h).deadlock
               for k in range(30))


def test_a_gap_in_planning_restarts_the_progress_window():
    """No plan for longer than half the window (the agent braked for radio loss, or its
    process stalled): the drone did not try to make progress, so the stall window starts
    again after the gap; so does restart_progress (the runtime calls it on a stale state).
    Held in place behind a neighbour throughout, the agent is found stalled a whole window
    after the gap, not at the first plan after it."""
    cfg = PlannerConfig()
    pos, goal = np.array([0.0, 0.0, 1.0]), np.array([1.5, 0.0, 1.0])
    way = _in_the_way(pos)

    def first_detection(pl, times):
        return next((t for t in times if pl.plan(pos, np.zeros(3), goal, way, t).deadlock),
                    None)

    before = [k * cfg.h for k in range(6)]  # 0 .. 1.0 s
    after = [3.0 + k * cfg.h for k in range(15)]  # 3.0 .. 5.8 s: 2 s of no plan
    pl = Planner(cfg)
    assert first_detection(pl, before) is None
    assert first_detection(pl, after) == pytest.approx(5.0)
    pl = Planner(cfg)  # no gap, but the window restarted at 1.0 s
    assert first_detection(pl, before) is None
    pl.restart_progress()
    assert first_detection(pl, [1.2 + k * cfg.h for k in range(15)]) == pytest.approx(3.2)


def test_at_its_goal_an_agent_makes_room_for_an_escaping_neighbour():
    """An agent holding its goal with a neighbour 0.5 m away that is escaping a deadlock
    aims yield_m from its goal, away from it (its first plan moves that way); with the same
    neighbour not escaping, or farther than yield_radius_m, or itself far from its goal, it
    aims at its goal. yield_m = 0 turns it off."""
    from agent.planner import NeighbourPrediction

    cfg = PlannerConfig()
    goal = np.array([0.0, 0.0, 1.0])
    n_s = cfg.n_samples + 1

    def nb(at, escaping):
        return NeighbourPrediction("j", np.repeat(np.asarray(at, float)[None, :], n_s, 0),
                                   escaping=escaping)

    def target(pos, neighbour, c=cfg):
        pl = Planner(c)
        return pl.yielding.target(np.asarray(pos, float), goal, [neighbour]), pl

    t, pl = target(goal, nb([0.5, 0.0, 1.0], True))
    assert np.allclose(t, goal + [-cfg.yield_m, 0.0, 0.0]) and pl.yields == 1
    assert np.allclose(target(goal, nb([0.5, 0.0, 1.0], False))[0], goal)
    assert np.allclose(target(goal, nb([cfg.yield_radius_m + 0.05, 0, 1.0], True))[0], goal)
    far = goal + [0.0, cfg.yield_m + 0.15, 0.0]
    assert np.allclose(target(far, nb(far + [0.5, 0, 0], True))[0], goal)
    # through plan(): the switch, and the plan's direction
    pl = Planner(cfg)
    res = pl.plan(goal, np.zeros(3), goal, [nb([0.5, 0.0, 1.0], True)], 0.0)
    assert res.plan.ctrl[-1][0] < goal[0] - 0.05  # moving away from the neighbour (-x)
    off = Planner(replace(cfg, yield_m=0.0))
    res = off.plan(goal, np.zeros(3), goal, [nb([0.5, 0.0, 1.0], True)], 0.0)
    assert abs(res.plan.ctrl[-1][0] - goal[0]) < 0.02 and off.yields == 0
    with pytest.raises(PlannerError, match="yield_radius_m"):
        Planner(replace(cfg, yield_radius_m=0.0))


def test_progress_resets_the_escalation():
    """Two stalls, then a window of progress toward the goal: the next stall starts again
    with the right-hand rule."""
    cfg = PlannerConfig()
    pl = Planner(cfg)
    pos, goal = np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    assert len(_stall_targets(pl, pos, goal, 31)) == 2 and pl.deadlock_resolver.level == 2
    t = 31 * cfg.h
    for _ in range(26):  # 5.2 s (the escape, then a window), 0.05 m closer per period
        pos = pos + [0.05, 0.0, 0.0]
        pl.plan(pos, np.zeros(3), goal, [], t)
        t += cfg.h
    assert pl.deadlock_resolver.level == 0
    again = _stall_targets(pl, pos, goal, 16, t0=t)
    assert len(again) == 1 and again[0][1] < goal[1]


def test_structure_reused_per_conflict_count():
    pl = Planner()
    nb = _head_on(pl, pl.config)
    for k in range(5):
        pl.plan(np.array([-1.0, 0.0, 1.0]), np.zeros(3), np.array([1.5, 0, 1.0]), [nb], k * 0.2)
    assert set(pl._structs) <= {0, 1}


@pytest.mark.parametrize(("k", "layout"), [
    *((k, {}) for k in (0, 1, 5, 7, 9, 15, 17, 31, 33, 55)),
    (9, {"commit_accel": 0.0}), (20, {"n_ctrl": 8}), (3, {"n_ctrl": 5, "commit_accel": 0.0})])
def test_a_template_cut_from_a_larger_one_equals_one_built_for_its_k(
        k: int, layout: dict[str, float]) -> None:
    templates = QpTemplates()
    pl = Planner(replace(PlannerConfig(), max_conflicts=k + 3, **layout), templates)
    built = build_template(pl.qp, k)
    cut = templates.get(pl.qp, k)
    big = max(8, 1 << max(k - 1, 0).bit_length())
    assert (pl.config, big) in templates and big > k  # k is not a power of two here
    a_data, a, p, cones, nb, b = built
    c_data, c, cp, c_cones, c_nb, c_b = cut
    assert a.shape == c.shape and p.shape == cp.shape == (3 * pl.n_free + k,) * 2
    for x, y in ((a.indptr, c.indptr), (a.indices, c.indices), (a_data, c_data),
                 (a.data, c.data), (p.indptr, cp.indptr), (p.indices, cp.indices),
                 (p.data, cp.data), (nb, c_nb), (b, c_b)):
        assert np.array_equal(x, y)
    assert [str(x) for x in cones] == [str(x) for x in c_cones]
    # and a planner flies the cut one: the QP with a neighbour in conflict still solves
    assert pl._structure(k).a_matrix.shape == a.shape


def test_braking_plan_stops_short_within_the_acceleration_limit() -> None:
    """From the speed limit on every axis the braking plan keeps its acceleration control
    points within a_max and stops within 0.4 m per axis, at rest."""
    cfg = PlannerConfig()
    pl = Planner(cfg)
    v = np.array(cfg.v_max)
    ctrl = pl.braking_ctrl(pl.fixed_points(np.zeros(3), v))
    acc = pl.basis.acc_map @ ctrl
    assert np.all(np.abs(acc) <= np.array(cfg.a_max) + 1e-6)
    end, _, _ = pl.basis.evaluate(ctrl, cfg.horizon_s)
    assert np.all(end <= 0.4) and np.all(end > 0.0)
    _, v_end, _ = pl.basis.evaluate(ctrl, cfg.horizon_s - 1e-9)
    assert np.allclose(v_end, 0.0, atol=1e-6)


def _commit_deviation(cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Plan towards +x, fly 0.2 s on that plan exactly, then replan towards -x: the second
    plan's per-axis deviation from the first at the committed samples, and the bound."""
    pl = Planner(cfg)
    start = np.array([0.0, 0.0, 1.0])
    first = pl.plan(start, np.array([0.8, 0.0, 0.0]), np.array([1.5, 0.0, 1.0]), [], 0.0)
    p, v, _ = first.plan.sample(cfg.h)
    second = pl.plan(p, v, np.array([-1.5, 0.0, 1.0]), [], cfg.h)
    times = cfg.h + np.arange(1, cfg.commit_samples + 1) * cfg.h
    dev = np.abs(second.plan.positions_at(times) - first.plan.positions_at(times)).max(axis=1)
    tau = times - cfg.h
    return dev, cfg.commit_offset_m + 0.5 * cfg.commit_accel * tau * tau


def test_a_replan_stays_within_its_commitment_of_the_previous_plan() -> None:
    """A reversed goal may bend the next plan only by offset + accel tau^2 / 2 at the first
    committed samples (the drone was on its plan: no tracking error to add); without the
    commitment the same replan leaves the previous plan by far more."""
    cfg = PlannerConfig()
    assert cfg.commit_accel > 0
    dev, bound = _commit_deviation(cfg)
    assert np.all(dev <= bound + 1e-6), (dev, bound)
    assert dev[-1] > 0.5 * bound[-1]  # the bound is what holds it back
    free_dev, _ = _commit_deviation(replace(cfg, commit_accel=0.0))
    assert free_dev[-1] > 3 * bound[-1]


def test_commitment_settings_are_validated() -> None:
    for bad in ({"commit_accel": -1.0}, {"commit_offset_m": -0.1}, {"commit_samples": 0},
                {"commit_samples": 99}):
        with pytest.raises(PlannerError, match=next(iter(bad))):
            Planner(replace(PlannerConfig(), **bad))


@pytest.mark.parametrize(("bad", "named"), [
    ({"n_ctrl": 40}, "n_ctrl"), ({"degree": 7, "n_ctrl": 8}, "degree"),
    ({"n_samples": 400}, "n_samples * h"), ({"h": 1e-300}, "n_samples * h"),
    ({"h": 0.01, "n_samples": 4, "commit_samples": 4}, "n_samples * h"),
])
def test_settings_whose_plans_the_wire_refuses_are_refused(bad: dict, named: str) -> None:
    """n_ctrl 40, degree 7, an 80 s or a 0.04 s horizon: every Plan the agent made would be
    refused by the codec (on main: 0 plans, 0 telemetry, an exception in every period)."""
    with pytest.raises(PlannerError, match=rf"invalid planner settings: {re.escape(named)}$"):
        PlannerConfig(**bad).validate()
    PlannerConfig(n_ctrl=32).validate()  # the wire's own limits are settings
    PlannerConfig(degree=5, n_ctrl=6).validate()
    PlannerConfig(h=0.2, n_samples=250).validate()  # 50 s
    PlannerConfig(h=0.01, n_samples=6, commit_samples=6).validate()  # 0.06 s


def test_the_separation_wins_over_the_commitment(monkeypatch: pytest.MonkeyPatch) -> None:
    """An obstacle that appears just ahead needs a sharper turn than the commitment allows:
    the planner solves again without the commitment and keeps the plan that needs no slack,
    which stays further from the obstacle than the committed one."""
    import agent.commitment as commitment_mod

    def replan(yield_m: float) -> tuple[Planner, object, np.ndarray]:
        monkeypatch.setattr(commitment_mod, "COMMIT_YIELD_M", yield_m)
        pl = Planner(PlannerConfig())
        goal = np.array([1.5, 0.0, 1.0])
        first = pl.plan(np.array([-1.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), goal, [], 0.0)
        p, v, _ = first.plan.sample(0.2)
        obstacle = np.array([p[0] + 0.6, 0.05, 1.0])
        nb = NeighbourPrediction("x", np.repeat(obstacle[None], 16, 0), 0.0,
                                 cooperative=False)
        res = pl.plan(p, v, goal, [nb], 0.2)
        ts = 0.2 + np.linspace(0.0, 3.0, 61)
        return pl, res, np.linalg.norm(res.plan.positions_at(ts) - obstacle, axis=1)

    default = commitment_mod.COMMIT_YIELD_M
    pl_c, committed, gap_c = replan(math.inf)  # never yields
    assert pl_c.commit_yields == 0 and committed.slack_max > 0.05
    pl, res, gap = replan(default)
    assert res.status == PlanStatus.OK and pl.commit_yields == 1
    assert res.slack_max == pytest.approx(0.0, abs=1e-6)
    assert gap.min() > gap_c.min() + 0.05


def _fly_home_after_a_stall(pl, goal, neighbour_at, start, held_s, seconds):
    """Held at ``start`` for ``held_s`` (a stall: the plant did not follow), then flying its
    plans exactly, beside a neighbour hovering at ``neighbour_at``: the planning instants
    at which it reached its goal tolerance (0.1 m) and the deadlocks detected."""
    cfg = pl.config
    nb = [NeighbourPrediction("b", np.repeat(np.asarray(neighbour_at, float)[None, :],
                                             cfg.n_samples + 1, 0))]
    pos, vel = np.asarray(start, float), np.zeros(3)
    for k in range(round(seconds / cfg.h)):
        t = k * cfg.h
        res = pl.plan(pos, vel, goal, nb, t)
        if t >= held_s:
            p, v, _ = res.plan.sample(t + cfg.h)
            pos, vel = np.asarray(p), np.asarray(v)
        if np.linalg.norm(pos - goal) <= 0.1:
            return t, pl.deadlocks
    return None, pl.deadlocks


def test_after_an_escape_a_drone_nothing_blocks_flies_home():
    """A stall near the goal with a neighbour 0.9 m away (hovering at its own goal), as
    after a sim restart or a burst of loss: one escape, then the drone flies home. The
    window after an escape starts when the escape ends: a window over the escape itself
    (aside, and around the goal as the target turns with the drone) would find no
    progress and chain escape to escape, circling the drone around its goal."""
    cfg = PlannerConfig()
    goal = np.array([1.5, -0.5, 1.5])
    t, deadlocks = _fly_home_after_a_stall(Planner(cfg), goal, goal + [-0.3, 0.85, 0.0],
                                           goal + [-0.5, -0.2, 0.0], 2.2, 30.0)
    assert deadlocks == 1 and t is not None and t < 8.0, (t, deadlocks)
