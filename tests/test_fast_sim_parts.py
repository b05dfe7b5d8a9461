"""The fast simulator's shortcuts say exactly what the plain computations say: the closest
pair at every step (protocol.separation.CloseApproaches against min_pair_distance) and the
plans every agent hears at once (sim.network.PlanBoard against one message per receiver)."""

import numpy as np
import pytest

from agent.neighbours import NeighbourPlan, NeighbourTable
from protocol.scenario import NetworkSpec
from protocol.separation import CloseApproaches, min_pair_distance
from sim.network import PlanBoard, SimNetwork


@pytest.mark.parametrize("n", [2, 9, 60])  # all pairs kept, and the kept-pairs path
def test_close_approaches_find_every_violation_and_the_closest_pair(n):
    """Points on a random walk (steps up to 3 cm, some pairs crossing): at every step the
    watch reports the closest pair exactly when min_pair_distance says it is below the
    bound (the closest so far, or r_min), with the same distance and pair."""
    rng = np.random.default_rng(n)
    pos = rng.uniform(-2.0, 2.0, (n, 3))
    goal = -pos  # every point heads through the middle: they cross
    watch = CloseApproaches(skin_m=0.3)
    r_min, closest, violations, steps = 0.3, np.inf, 0, 400
    walk = []
    for _ in range(steps):
        pos = pos + np.clip(0.01 * (goal - pos), -0.02, 0.02) + rng.normal(0, 0.003, pos.shape)
        walk.append(pos)
        want = min_pair_distance(pos)
        bound = max(closest, r_min)
        got = watch.below(pos, bound)
        if want[0] < bound:
            assert got == want
        else:
            assert got is None
        closest = min(closest, want[0])
        violations += want[0] < r_min
    assert violations > 0  # the walk really came closer than r_min
    if n == 60:  # the kept pairs were re-chosen now and then, not at every step
        assert 1 < watch.rebuilds < steps / 4
    # every step at once: the same closest pairs, for few points; none for many
    each = CloseApproaches(skin_m=0.3).closest_each(np.stack(walk))
    if n == 60:
        assert each is None
    else:
        assert each is not None
        assert list(zip(*each, strict=True)) == [min_pair_distance(p) for p in walk]


def _plan(sender: str, seq: int, rng: np.random.Generator, horizon: float = 3.0) -> NeighbourPlan:
    status = str(rng.choice(["ok", "ok", "ok", "escape", "hold"]))
    return NeighbourPlan(sender, seq, 0.2 * seq, rng.normal(size=(6, 3)), horizon, 3, 1.5,
                         status)


def _state(table: NeighbourTable) -> tuple:
    plans = [table.plan(s) for s in table.ids()]
    return (table.ids(), [(p.seq, p.t0, p.status, p.horizon_s, p.ctrl.tobytes())
                          for p in plans if p is not None],
            table.accepted, table.dropped_old, table.offered)


def test_the_board_gives_each_table_what_one_message_per_receiver_gives():
    """24 agents broadcast, mostly in turn as the simulator's periods go (so a receiver's
    batches repeat their senders' order), now and then out of turn, a stale repeat, a
    receiver that skips its poll, a while in another spline layout; one set of tables reads
    the board, the other gets every message through the per-link queue: the tables end up
    the same, and the board drops the rows every agent has read."""
    n, rng = 24, np.random.default_rng(3)
    ids = [f"a{i}" for i in range(n)]
    board = PlanBoard(n, drop_from=64)
    queue: SimNetwork[NeighbourPlan] = SimNetwork(NetworkSpec(), n)
    by_board = [NeighbourTable(a) for a in ids]
    by_message = [NeighbourTable(a) for a in ids]
    inbox: list[list[NeighbourPlan]] = [[] for _ in ids]
    seq = [0] * n
    batches = 0
    for step in range(40 * n):
        sender = step % n if rng.random() < 0.9 else int(rng.integers(n))
        seq[sender] += 1
        plan = _plan(ids[sender], seq[sender] - (rng.random() < 0.05), rng,
                     horizon=4.0 if 10 * n <= step < 12 * n else 3.0)
        board.post(sender, plan)
        queue.send(0.0, [r for r in range(n) if r != sender], plan)
        for r, msg in queue.deliver(0.0):
            inbox[r].append(msg)
        r = step % n  # this receiver's period (it skips one now and then)
        if rng.random() < 0.9:
            got = board.offer(by_board[r], r)
            assert got == len(inbox[r])
            batches += got >= 16
            by_message[r].offer_many(inbox[r])
            inbox[r] = []
    for r in range(n):
        board.offer(by_board[r], r)
        by_message[r].offer_many(inbox[r])
        assert _state(by_board[r]) == _state(by_message[r])
    assert batches > 20 * n  # most went as batches in columns
    assert len(board) < 4 * n  # the rows every agent read were dropped


def test_a_simultaneous_network_broadcasts_one_entry_onto_the_board():
    """Without loss or jitter a broadcast is one queue entry that lands on the board at its
    delay; with jitter it is one message per receiver."""
    rng = np.random.default_rng(0)
    net: SimNetwork[NeighbourPlan] = SimNetwork(NetworkSpec(delay_s=0.1), 4)
    net.broadcast(0.0, 2, _plan("a2", 1, rng))
    assert net.sent == 3 and net.deliver(0.099) == [] and len(net.board) == 0
    assert net.deliver(0.1) == [] and len(net.board) == 1
    jittery: SimNetwork[NeighbourPlan] = SimNetwork(NetworkSpec(jitter_s=0.05), 4)
    jittery.broadcast(0.0, 2, _plan("a2", 1, rng))
    assert sorted(r for r, _ in jittery.deliver(1.0)) == [0, 1, 3] and len(jittery.board) == 0


@pytest.mark.parametrize("n", [8, 30])  # every pair vectorised, and CloseApproaches per step
def test_the_ground_truth_in_batches_says_what_each_step_says(n):
    """A plant of ``n`` drones crossing through the middle, with a failsafe now and then
    (setpoints withheld), measured by the fast simulator's ground truth (batches, flushed
    every FLUSH_STEPS and at arbitrary points) and step by step with the plain computations:
    the same closest distance and pair, violations, failsafe brakes and tracking-error
    figures, to the bit."""
    from protocol.error_figures import ErrorStats
    from protocol.progress import StuckWatch
    from protocol.scenario import resolve_scenario
    from sim.fast import FLUSH_STEPS, _GroundTruth
    from sim.plant import Plant, PlantConfig

    sc = resolve_scenario(f"antipodal:{n}")
    rng = np.random.default_rng(n)
    plant = Plant(sc.starts(), PlantConfig(failsafe_s=0.3, seed=n))
    goals = sc.goals()
    truth = _GroundTruth(sc, 0.01, 0.0, StuckWatch([a.id for a in sc.agents], 0.1, 0.9),
                         lambda i: {})
    closest, pair, violations = np.inf, (-1, -1), 0
    brakes, was = np.zeros(n, dtype=int), np.zeros(n, dtype=bool)
    tracking = ErrorStats(n)
    steps = 3 * FLUSH_STEPS + 17
    for m in range(steps):
        now = m * 0.01
        if m % 80 < 40:  # then 40 steps without setpoints: the failsafe brakes
            p = plant.positions + np.clip(0.3 * (goals - plant.positions), -0.05, 0.05)
            plant.set_setpoints(p, rng.normal(0, 0.2, (n, 3)), np.zeros((n, 3)), now)
        plant.step(0.01, now)
        truth.measure(m, now, plant)
        if m % 37 == 0:
            truth.flush()
        d, a, b = min_pair_distance(plant.positions)
        if d < closest:
            closest, pair = d, (a, b)
        violations += d < sc.r_min
        brakes += plant.braking > was
        was = plant.braking
        tracking.add(plant.tracking_errors())
    truth.flush()
    assert (truth.min_d, truth.min_pair, truth.violations) == (closest, pair, violations)
    assert brakes.sum() > 0 and np.array_equal(truth.failsafe, brakes)
    assert np.array_equal(truth.tracking.figures(), tracking.figures())
    assert tracking.count().tolist() == [steps] * n
