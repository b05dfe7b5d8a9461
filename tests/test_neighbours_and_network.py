"""Neighbour handling (ordering, late plans, staleness, lost peers) and the simulated network."""

import numpy as np
import pytest

from agent.bspline import SplineBasis
from agent.neighbours import NeighbourPlan, NeighbourTable
from protocol.scenario import NetworkSpec
from sim.network import SimNetwork

SAMPLES = np.arange(16) * 0.2


def line_plan(sender, seq, t0, start, vel):
    b = SplineBasis()
    greville = np.array([b.knots[m + 1 : m + 4].mean() for m in range(6)])
    ctrl = np.asarray(start)[None, :] + greville[:, None] * np.asarray(vel)[None, :]
    return NeighbourPlan(sender, seq, t0, ctrl, 3.0, 3, v_max_mps=1.5)


def test_newer_sequence_wins_and_older_is_dropped():
    t = NeighbourTable("me")
    assert t.offer(line_plan("j", 2, 0.0, [0, 0, 1], [1, 0, 0]))
    assert not t.offer(line_plan("j", 1, 0.2, [5, 0, 1], [1, 0, 0]))  # reordered, older
    assert not t.offer(line_plan("j", 2, 0.0, [5, 0, 1], [1, 0, 0]))  # duplicate
    assert not t.offer(line_plan("me", 9, 0.0, [5, 0, 1], [1, 0, 0]))  # our own echo
    assert t.dropped_old == 2
    pred = t.predictions(0.0, SAMPLES)[0]
    assert np.allclose(pred.positions[0], [0, 0, 1])


def test_late_plan_is_evaluated_at_absolute_time():
    t = NeighbourTable("me")
    t.offer(line_plan("j", 1, 10.0, [0, 0, 1], [0.5, 0, 0]))
    pred = t.predictions(11.0, SAMPLES)[0]  # one second late
    assert np.allclose(pred.positions[0], [0.5, 0, 1], atol=1e-9)
    assert np.allclose(pred.positions[5], [1.0, 0, 1], atol=1e-9)


def test_stale_plan_grows_the_safety_radius():
    t = NeighbourTable("me", stale_after_s=0.5)
    t.offer(line_plan("j", 1, 0.0, [0, 0, 1], [0, 0, 0]))
    assert t.predictions(0.4, SAMPLES)[0].extra_m == 0.0
    assert t.predictions(1.5, SAMPLES)[0].extra_m == pytest.approx(1.5 * 1.0)


def test_lost_neighbour_is_held_where_it_was_predicted():
    t = NeighbourTable("me")
    t.offer(line_plan("j", 1, 0.0, [0, 0, 1], [0.5, 0, 0]))
    t.mark_lost("j", 1.0)
    pred = t.predictions(2.0, SAMPLES)[0]
    assert not pred.cooperative
    assert np.allclose(pred.positions, [0.5, 0, 1])  # held, not extrapolated
    t.mark_alive("j")
    assert t.predictions(2.0, SAMPLES)[0].cooperative


def test_plan_sent_before_the_loss_does_not_revive_a_lost_neighbour():
    """The last plan of a dying agent may arrive after its liveliness vanished (it waited in
    the receive buffer): it must not turn the dead drone back into a cooperative neighbour
    whose plan then ages for ever. A plan made after the loss does revive it."""
    t = NeighbourTable("me")
    t.offer(line_plan("j", 1, 0.0, [0, 0, 1], [0.5, 0, 0]))
    t.mark_lost("j", 1.0)
    assert t.offer(line_plan("j", 2, 0.8, [0.4, 0, 1], [0.5, 0, 0]))  # sent at 0.8 s
    pred = t.predictions(5.0, SAMPLES)[0]
    assert not pred.cooperative and np.allclose(pred.positions, [0.5, 0, 1])
    assert t.offer(line_plan("j", 3, 1.5, [2.0, 0, 1], [0, 0, 0]))  # made after the loss
    pred = t.predictions(1.5, SAMPLES)[0]
    assert pred.cooperative and np.allclose(pred.positions[0], [2.0, 0, 1])


def test_neighbour_lost_by_a_silent_link_keeps_growing_up_to_the_cap():
    """Liveliness that vanished with an already stale plan (a lease expiry: the link went
    silent, the drone may still fly until its own radio-loss check stops it) grows like a
    stale plan, capped; one that vanished at once (a dead process) does not grow."""
    t = NeighbourTable("me", stale_after_s=0.5, lost_growth_cap_s=1.5)
    t.offer(line_plan("silent", 1, 0.0, [0, 0, 1], [0, 0, 0]))
    t.offer(line_plan("dead", 1, 0.0, [3, 0, 1], [0, 0, 0]))
    t.mark_lost("silent", 1.0)  # its plan was 1 s old: a lease expiry
    t.mark_lost("dead", 0.1)  # at once
    by_id = {p.id: p for p in t.predictions(1.0, SAMPLES)}
    assert not by_id["silent"].cooperative
    assert by_id["silent"].extra_m == pytest.approx(0.5 * 1.5)  # 0.5 s stale x 1.5 m/s
    assert by_id["dead"].extra_m == 0.0
    by_id = {p.id: p for p in t.predictions(30.0, SAMPLES)}
    assert by_id["silent"].extra_m == pytest.approx(1.5 * 1.5)  # capped: 1.5 s x 1.5 m/s
    t.mark_alive("silent")
    assert {p.id: p for p in t.predictions(30.0, SAMPLES)}["silent"].cooperative


def test_start_obstacle_is_fixed_until_alive_then_grows_capped_until_a_real_plan():
    """Before a neighbour's first plan: its start (from its mission) is a fixed obstacle
    while its agent is not alive (nobody moves that drone), and an uncertain one once it is
    (its plans may be lost on the way), growing like a stale plan up to the cap."""
    t = NeighbourTable("me", stale_after_s=0.5, lost_growth_cap_s=1.5)
    start = [1.0, 0, 1]

    def start_plan(seq, t0, status):
        return NeighbourPlan("j", seq, t0, np.repeat(np.array([start]), 6, 0), 3.0, 3,
                             v_max_mps=1.5, status=status)

    assert t.offer(start_plan(-2, 0.0, "lost"))
    pred = t.predictions(10.0, SAMPLES)[0]
    assert not pred.cooperative and pred.extra_m == 0.0
    assert np.allclose(pred.positions, start)
    assert t.offer(start_plan(-1, 10.0, "hold"))  # its liveliness is seen at 10 s
    assert t.predictions(10.4, SAMPLES)[0].extra_m == 0.0
    assert t.predictions(11.0, SAMPLES)[0].extra_m == pytest.approx(0.5 * 1.5)
    assert t.predictions(60.0, SAMPLES)[0].extra_m == pytest.approx(1.5 * 1.5)  # capped
    assert t.offer(line_plan("j", 0, 60.0, [2, 0, 1], [0, 0, 0]))  # its first real plan
    pred = t.predictions(60.0, SAMPLES)[0]
    assert pred.cooperative and pred.extra_m == 0.0
    assert np.allclose(pred.positions[0], [2, 0, 1])
    assert not t.offer(start_plan(-1, 61.0, "hold"))  # a late mission changes nothing


def test_start_obstacle_is_not_uncertain_by_the_wait_for_the_run_start():
    """Nobody flies before the run starts: a live neighbour seen at 10 s, without a plan,
    whose agent dies just after the run starts at 40 s (or before this agent saw the
    start), is held at its start with no growth (the waiting time is no uncertainty); a
    start obstacle offered before the start grows only from it."""
    def start_plan(sender, t0):
        return NeighbourPlan(sender, -1, t0, np.repeat(np.array([[1.0, 0, 1]]), 6, 0), 3.0,
                             3, v_max_mps=1.5, status="hold")

    for started in (False, True):
        t = NeighbourTable("me", stale_after_s=0.5, lost_growth_cap_s=1.5)
        assert t.offer(start_plan("j", 10.0))
        assert t.offer(start_plan("k", 10.0))
        if started:
            t.run_started(40.0)
            t.run_started(45.0)  # only the first start counts
        t.mark_lost("j", 40.1)
        by = {p.id: p for p in t.predictions(41.0, SAMPLES)}
        if started:
            assert by["j"].extra_m == 0.0 and not by["j"].cooperative
            assert by["k"].extra_m == pytest.approx(0.5 * 1.5)  # 1.0 s into the run
        else:  # no start seen: j died before it could fly; k may be flying unheard
            assert by["j"].extra_m == 0.0
            assert by["k"].extra_m == pytest.approx(1.5 * 1.5)
        assert np.allclose(by["j"].positions, [1.0, 0, 1])
    t = NeighbourTable("me", stale_after_s=0.5, lost_growth_cap_s=1.5)
    assert t.offer(start_plan("j", 10.0))
    t.mark_lost("j", 39.9)  # died before this agent saw the run start: it never flew
    t.run_started(40.0)
    assert t.predictions(45.0, SAMPLES)[0].extra_m == 0.0
    t = NeighbourTable("me", stale_after_s=0.5, lost_growth_cap_s=1.5)
    t.run_started(40.0)
    assert t.offer(start_plan("late", 10.0))  # offered after the start, stamped before it
    assert t.predictions(40.4, SAMPLES)[0].extra_m == 0.0
    t.mark_lost("late", 41.0)  # silent for 1 s of the run: it may have flown, then stopped
    assert t.predictions(50.0, SAMPLES)[0].extra_m == pytest.approx(1.5 * 1.5)


def test_a_plan_that_arrives_after_its_senders_death_is_held_not_flown():
    """The liveliness of j vanishes at 5 s before anything of j arrived; j's last plan
    (made at 4.9 s, before its death) comes after: j is a fixed obstacle where that plan
    put it at 5 s, not a live neighbour (whose stale plan would grow without end). A plan
    made after the loss, or j's liveliness coming back, revives it."""
    t = NeighbourTable("me", stale_after_s=0.5)
    t.mark_lost("j", 5.0)
    assert t.offer(line_plan("j", 0, 4.9, [0, 0, 1], [1, 0, 0]))
    (pred,) = t.predictions(20.0, SAMPLES)
    assert not pred.cooperative and pred.extra_m == 0.0
    assert np.allclose(pred.positions, [0.1, 0, 1], atol=1e-9)
    assert t.offer(line_plan("j", 1, 5.3, [2, 0, 1], [0, 0, 0]))  # made after the loss
    (pred,) = t.predictions(5.4, SAMPLES)
    assert pred.cooperative and np.allclose(pred.positions[0], [2, 0, 1])
    t = NeighbourTable("me", stale_after_s=0.5)
    t.mark_lost("k", 5.0)
    t.mark_alive("k")  # back before its plan came
    assert t.offer(line_plan("k", 0, 4.9, [0, 0, 1], [1, 0, 0]))
    assert t.predictions(5.0, SAMPLES)[0].cooperative


def test_network_delay_loss_and_reordering_are_seeded():
    msgs = [line_plan("j", k, 0.2 * k, [0, 0, 1], [0, 0, 0]) for k in range(1, 2001)]
    net = SimNetwork(NetworkSpec(delay_s=0.1, jitter_s=0.3, loss=0.2, seed=4))
    for m in msgs:
        net.send(m.t0, [0], m)
    got = net.deliver(1e9)
    assert 0.17 < 1 - len(got) / len(msgs) < 0.23
    seqs = [m.seq for _, m in got]
    assert seqs != sorted(seqs)  # jitter reorders
    net2 = SimNetwork(NetworkSpec(delay_s=0.1, jitter_s=0.3, loss=0.2, seed=4))
    for m in msgs:
        net2.send(m.t0, [0], m)
    assert [m.seq for _, m in net2.deliver(1e9)] == seqs
    # nothing arrives before the delay
    net3 = SimNetwork(NetworkSpec(delay_s=0.1))
    net3.send(0.0, [0], msgs[0])
    assert net3.deliver(0.099) == [] and len(net3.deliver(0.1)) == 1


def test_committed_planners_make_a_late_plan_uncertain_by_the_sum_of_their_commitments():
    """With committing planners (h, offset, accel), a plan ``age`` old is wrong by at most
    the sum over the replans since of offset + accel tau^2 / 2: far less than the speed
    bound times its age, and nothing while no replan can have happened."""
    t = NeighbourTable("me", stale_after_s=0.5, commitment=(0.2, 0.01, 0.3))
    t.offer(line_plan("j", 1, 0.0, [0, 0, 1], [0.5, 0, 0]))
    assert t.predictions(0.15, SAMPLES)[0].extra_m == 0.0
    # 0.8 s: replans at 0.2, 0.4, 0.6, 0.8 s, now 0.6, 0.4, 0.2, 0 s into them
    expect = 4 * 0.01 + 0.5 * 0.3 * (0.36 + 0.16 + 0.04 + 0.0)
    assert t.predictions(0.8, SAMPLES)[0].extra_m == pytest.approx(expect)
    assert expect < 0.3 * 1.5  # the speed rule: (0.8 - 0.5) s x 1.5 m/s


def test_the_committed_error_is_the_sum_over_the_replans_since_the_plan() -> None:
    h, offset, accel = 0.2, 0.03, 2.0
    table = NeighbourTable("me", commitment=(h, offset, accel))
    ages = np.array([-0.1, 0.0, 0.1, 0.2, 0.25, 0.6, 1.37])
    want = [sum(offset + 0.5 * accel * (a - i * h) ** 2 for i in range(1, int(a / h + 1e-9) + 1))
            for a in ages]
    assert np.allclose(table._committed_errors(ages), want, rtol=1e-12, atol=1e-15)
    assert table._committed_errors(ages)[:3].tolist() == [0.0, 0.0, 0.0]  # no replan yet


def test_offering_plans_together_keeps_what_offering_them_one_by_one_keeps() -> None:
    """offer_many (a batch's plans under one lock, the usual newer plan stored in place) ends
    in the same table as offer in turn: old and duplicate plans dropped, our own echo
    ignored, a lost neighbour held until a plan made after its loss revives it."""
    rng = np.random.default_rng(3)
    one, many = NeighbourTable("me"), NeighbourTable("me")
    seqs = {"j": 0, "k": 0}
    for step in range(40):
        t = 0.2 * step
        batch = []
        for sender in ("j", "k", "me", "j"):  # "j" twice: the second is a duplicate
            seq = seqs.get(sender, 0) + int(rng.integers(-1, 3))
            seqs[sender] = max(seqs.get(sender, 0), seq)
            batch.append(line_plan(sender, seq, t - 0.1 * rng.random(), rng.normal(size=3),
                                   rng.normal(size=3)))
        kept = [p for p in batch if one.offer(p)]
        assert many.offer_many(batch) == kept
        if step in (10, 25):
            one.mark_lost("k", t)
            many.mark_lost("k", t)
        if step == 30:
            one.mark_alive("j")
            many.mark_alive("j")
        assert (one.accepted, one.dropped_old) == (many.accepted, many.dropped_old)
        for a, b in zip(one.predictions(t, SAMPLES), many.predictions(t, SAMPLES), strict=True):
            assert (a.id, a.extra_m, a.cooperative) == (b.id, b.extra_m, b.cooperative)
            assert np.array_equal(a.positions, b.positions)
    assert one.dropped_old > 5 and one.accepted > 40


def test_an_escaping_plan_is_a_live_plan_marked_escaping() -> None:
    """A plan made resolving a deadlock (status ``escape``) is as live as an ``ok`` one (it
    revives a neighbour lost before it was made) and its prediction says so."""
    t = NeighbourTable("me")
    t.offer(line_plan("j", 1, 0.0, [0, 0, 1], [0.5, 0, 0]))
    t.offer(line_plan("k", 1, 0.0, [2, 0, 1], [0, 0, 0]))
    assert [p.escaping for p in t.predictions(0.5, SAMPLES)] == [False, False]
    t.mark_lost("j", 1.0)
    assert t.offer(line_plan("j", 2, 1.5, [1.0, 0, 1], [0, 0, 0])._replace(status="escape"))
    by_id = {p.id: p for p in t.predictions(1.5, SAMPLES)}
    assert by_id["j"].cooperative and by_id["j"].escaping
    assert not by_id["k"].escaping


def test_offering_a_batch_in_columns_keeps_what_offering_its_plans_one_by_one_keeps() -> None:
    """offer_columns (a batch's plans in columns, the usual newer plan of a known live
    neighbour written with one array write per column) ends in the same table as offer in
    turn: old plans and our own echo dropped, new senders added, a lost neighbour held
    until a plan made after its loss revives it, a batch with a sender twice taken in order."""
    rng = np.random.default_rng(5)
    one, cols = NeighbourTable("me"), NeighbourTable("me")
    slow = [0]
    scalar = cols._offer

    def counted(plan: NeighbourPlan) -> bool:
        slow[0] += 1
        return scalar(plan)

    cols._offer = counted  # type: ignore[method-assign]
    seqs: dict[str, int] = {}
    statuses = ["ok", "ok", "ok", "escape", "lost", "hold"]
    for step in range(60):
        t = 0.2 * step
        senders = (["j", "k", "me"] + (["m"] if step >= 12 else [])
                   + (["j"] if step % 9 == 4 else []))
        batch = []
        for sender in senders:
            seq = seqs.get(sender, 0) + int(rng.integers(-1, 3))
            seqs[sender] = max(seqs.get(sender, 0), seq)
            plan = line_plan(sender, seq, t - 0.1 * rng.random(), rng.normal(size=3),
                             rng.normal(size=3))
            batch.append(plan._replace(status=statuses[int(rng.integers(len(statuses)))]))
        kept = sum(one.offer(p) for p in batch)
        got = cols.offer_columns([p.sender for p in batch], np.array([p.seq for p in batch]),
                                 np.array([p.t0 for p in batch]),
                                 np.stack([p.ctrl for p in batch]),
                                 np.array([p.v_max_mps for p in batch]),
                                 [p.status for p in batch], 3, 3.0)
        assert got == kept
        if step in (10, 25, 40):
            one.mark_lost("k", t)
            cols.mark_lost("k", t)
        if step in (30, 45):
            one.mark_alive("j")
            cols.mark_alive("j")
        assert (one.accepted, one.dropped_old) == (cols.accepted, cols.dropped_old)
        a_set = {p.id: p for p in one.predictions(t, SAMPLES)}
        b_set = {p.id: p for p in cols.predictions(t, SAMPLES)}
        assert a_set.keys() == b_set.keys()
        for key, a in a_set.items():
            b = b_set[key]
            assert (a.extra_m, a.cooperative, a.escaping) == (b.extra_m, b.cooperative, b.escaping)
            assert np.array_equal(a.positions, b.positions)
        assert one.ages(t) == cols.ages(t)
    assert one.dropped_old > 40 and one.accepted > 60
    assert cols.plan("m") is not None and cols.plan("me") is None
    assert 0 < slow[0] < cols.accepted + cols.dropped_old  # both paths were taken


def test_a_neighbour_is_left_out_of_the_predictions_only_if_it_cannot_shape_the_plan() -> None:
    """prediction_set with the planner's reach leaves out the neighbours whose plans stay
    farther than the conflict, guard and yield radii from the agent's own prediction (a
    spline stays in the box of its control points): the plan is the same as with every
    neighbour, the far ones are left out, and the count and oldest plan age still cover all."""
    from agent.planner import Planner, PlannerConfig

    rng = np.random.default_rng(11)
    cfg = PlannerConfig(bounds_min=(-30.0, -30.0, 0.0), bounds_max=(30.0, 30.0, 4.0))
    full, pruned = Planner(cfg), Planner(cfg)
    pos, vel, goal = np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([6.0, 0.0, 1.0])
    left_out = 0
    for step in range(25):
        t = 0.2 * step
        table = NeighbourTable("me", commitment=cfg.commitment)
        for j in range(40):
            start = pos + rng.uniform(-12, 12, size=3) * np.array([1, 1, 0.1])
            table.offer(line_plan(f"n{j}", step, t - 0.3 * rng.random(), start,
                                  rng.normal(scale=0.8, size=3)))
        every = table.prediction_set(t, full.sample_times)
        near = table.prediction_set(t, pruned.sample_times, pruned.reach(t, pos))
        assert every.known == near.known == 40 and every.oldest_t0 == near.oldest_t0
        assert set(near.ids) <= set(every.ids)
        left_out += len(every) - len(near)
        a = full.plan(pos, vel, goal, every, t)
        b = pruned.plan(pos, vel, goal, near, t)
        assert set(a.conflict_ids) == set(b.conflict_ids)
        assert np.allclose(a.plan.ctrl, b.plan.ctrl, atol=1e-6)
        pos, vel = a.plan.sample(t + 0.2)[:2]
    assert left_out > 25 * 10  # most of them are far most of the time


def test_the_columns_grow_without_losing_what_they_hold() -> None:
    """The table's columns start small and double as neighbours arrive: the neighbours
    already held (lost ones at their held point, live ones on their plans) stay as they were."""
    t = NeighbourTable("me")
    for j in range(12):
        t.offer(line_plan(f"n{j}", 1, 0.0, [float(j), 0.0, 1.0], [0.0, 1.0, 0.0]))
    t.mark_lost("n3", 0.5)
    t.mark_lost("n7", 1.0)
    before = {p.id: p for p in t.predictions(1.5, SAMPLES)}
    for j in range(12, 70):  # from 16 slots to 128
        t.offer(line_plan(f"n{j}", 1, 0.0, [float(j), 5.0, 1.0], [0.0, 1.0, 0.0]))
    after = {p.id: p for p in t.predictions(1.5, SAMPLES)}
    assert len(after) == 70 and t.accepted == 70
    for key, p in before.items():
        q = after[key]
        assert (q.cooperative, q.extra_m) == (p.cooperative, p.extra_m)
        assert np.array_equal(q.positions, p.positions)
    assert not after["n3"].cooperative and np.allclose(after["n3"].positions, [3.0, 0.5, 1.0])
    assert after["n69"].cooperative and np.allclose(after["n69"].positions[0], [69.0, 6.5, 1.0])


def test_the_committed_error_of_plans_newer_than_one_replan_is_zero_as_computed() -> None:
    """Ages short of one period (also negative: a plan from a clock slightly ahead) give
    exactly +0.0; a mixed set gives each age what it gives alone, to the bit."""
    h = 0.2
    table = NeighbourTable("me", commitment=(h, 0.03, 2.0))
    fresh = np.array([-0.3, -0.0, 0.0, 0.05, 0.19, h * (1 - 2e-9)])
    got = table._committed_errors(fresh)
    assert got.tolist() == [0.0] * len(fresh) and not np.signbit(got).any()
    mixed = np.concatenate([fresh, [h, 0.25, 0.6, 1.37]])
    whole = table._committed_errors(mixed)
    alone = np.concatenate([table._committed_errors(mixed[k:k + 1]) for k in range(len(mixed))])
    assert whole.tobytes() == alone.tobytes()
    assert (whole[len(fresh):] > 0.0).all()
