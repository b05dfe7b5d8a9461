"""Personal plan batches: the relevance filter (protocol.nearby), the batcher's choice of
plans and far senders, the neighbour table setting far senders aside and taking them back,
the batch frame's far list, and a real router delivering each agent its own batch only."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.bspline import SplineBasis
from agent.neighbours import NeighbourPlan, NeighbourTable
from agent.zenoh_transport import ZenohTransport
from protocol import keys
from protocol.batch import _Near, pack_batch, unpack_batch
from protocol.clock import to_ns
from protocol.codec import encode
from protocol.errors import ProtocolError
from protocol.messages import Plan
from protocol.nearby import box_of, grown_boxes, near_matrix
from protocol.scenario import random_scenario
from protocol.session import declare_stream_publisher, open_session

V = 1.7320508075688772  # the planner's default speed bound (norm) [m/s]
WINDOW = 0.7  # the batcher's default window with batches every 0.1 s [s]
NOTICE = 0.35  # and its notice [s]
REACH = 1.5
BASIS = SplineBasis(3, 6, 3.0)


def _near(ctrl_a: np.ndarray, ctrl_b: np.ndarray, t0: tuple[float, float] = (0.0, 0.0),
          now: float = 0.0) -> bool:
    boxes = [box_of(c) for c in (ctrl_a, ctrl_b)]
    lo, hi = grown_boxes(np.array([b[0] for b in boxes]), np.array([b[1] for b in boxes]),
                         np.array([V, V]), np.array(t0), now, WINDOW)
    near = near_matrix(lo, hi, REACH)
    assert near[0, 1] == near[1, 0]
    return bool(near[0, 1])


def _line(a: list[float], b: list[float]) -> np.ndarray:
    return np.linspace(a, b, 6)


splines = st.lists(st.floats(-6.0, 6.0), min_size=18, max_size=18).map(
    lambda v: np.array(v).reshape(6, 3))


@settings(max_examples=300, deadline=None)
@given(splines, splines)
def test_a_pair_whose_plans_meet_within_the_horizon_is_always_in_view(
        a: np.ndarray, b: np.ndarray) -> None:
    """The splines evaluated over the whole horizon: if they ever come within the reach,
    the filter keeps the pair (the curve stays in its control points' box)."""
    times = np.linspace(0.0, 3.0, 61)
    pa, pb = BASIS.basis(times) @ a, BASIS.basis(times) @ b
    if float(np.linalg.norm(pa - pb, axis=1).min()) < REACH:
        assert _near(a, b)


@settings(max_examples=300, deadline=None)
@given(splines, splines, st.floats(0.0, 3.0), st.integers(0, 2**32 - 1))
def test_a_pair_left_out_cannot_come_within_the_reach_during_the_window(
        a: np.ndarray, b: np.ndarray, age: float, seed: int) -> None:
    """Excluded pairs: wherever the drones are in their plans' boxes and however they fly
    (at most the speed bound) from their plans' start to the window's end, they stay at
    least the reach apart."""
    if _near(a, b, t0=(-age, 0.0)):
        return
    rng = np.random.default_rng(seed)
    for _ in range(50):
        pts = []
        for ctrl, flown in ((a, age + WINDOW), (b, WINDOW)):
            lo, hi = box_of(ctrl)
            step = rng.normal(size=3)
            step *= rng.uniform(0.0, V * flown) / np.linalg.norm(step)
            pts.append(rng.uniform(lo, hi) + step)
        assert np.linalg.norm(pts[0] - pts[1]) >= REACH


def test_the_boundary_is_the_growth_of_both_boxes_plus_the_reach() -> None:
    gap = 2 * V * WINDOW + REACH
    a = _line([0.0, 0.0, 1.0], [1.0, 0.0, 1.0])
    assert _near(a, a + [1.0 + gap - 0.01, 0.0, 0.0])
    assert not _near(a, a + [1.0 + gap + 0.01, 0.0, 0.0])


def test_a_stale_plans_box_grows_with_its_age() -> None:
    a = _line([0.0, 0.0, 1.0], [1.0, 0.0, 1.0])
    b = a + [1.0 + 2 * V * WINDOW + REACH + 1.0, 0.0, 0.0]  # 1 m beyond the boundary
    assert not _near(a, b, t0=(0.0, 0.0))
    assert not _near(a, b, t0=(-0.5, 0.0))  # 0.87 m more: still out
    assert _near(a, b, t0=(-0.6, 0.0))  # 1.04 m more: in view
    assert _near(a, b, t0=(-30.0, 0.0), now=0.0)  # a frozen agent stays visible


def test_far_pairs_are_left_out_at_constant_density() -> None:
    """random:64:1's drones at their starts (hovering plans): each has far fewer than
    N - 1 senders in view, and the pairs in view are the close ones."""
    sc = random_scenario(64, 1)
    starts = np.array([a.start for a in sc.agents])
    lo, hi = grown_boxes(starts, starts, np.full(64, V), np.zeros(64), 0.0, WINDOW)
    near = near_matrix(lo, hi, REACH)
    np.fill_diagonal(near, False)
    in_view = near.sum(axis=1)
    assert in_view.mean() < 0.45 * 63, in_view.mean()
    dist = np.linalg.norm(starts[:, None] - starts[None], axis=2)
    assert dist[near].max() < REACH + 2 * V * WINDOW * np.sqrt(3)
    assert (dist[~near & ~np.eye(64, dtype=bool)] >= REACH).all()


def _plan(sender: str, seq: int, x: float, t0: float) -> Plan:
    ctrl = np.repeat([[x, 0.0, 1.0]], 6, axis=0)
    return Plan(sender=sender, seq=seq, stamp_ns=to_ns(t0), ctrl_pts_m=ctrl, t0_ns=to_ns(t0),
                horizon_s=3.0, degree=3, r_safe_m=0.45, v_max_mps=V, status="ok")


def test_the_batcher_sends_new_plans_in_view_the_latest_on_entry_and_names_the_far() -> None:
    state, now = _Near(), 100.0
    for sender, x in (("a", 0.0), ("b", 1.0), ("c", 20.0)):
        state.take(_plan(sender, 1, x, now))
    out = {r: (sorted(p.sender for p in send), far)
           for r, send, far in state.batches({"a", "b", "c"}, now, WINDOW, REACH)}
    assert out == {"a": (["b"], ["c"]), "b": (["a"], ["c"]), "c": ([], ["a", "b"])}
    # nothing new: nothing sent, the far lists stay
    out = {r: (len(send), far) for r, send, far in state.batches(set(), now, WINDOW, REACH)}
    assert out == {"a": (0, ["c"]), "b": (0, ["c"]), "c": (0, ["a", "b"])}
    # c comes into view of b: b gets c's latest plan although c sent nothing new
    state.take(_plan("b", 2, 17.5, now))
    out = {r: (sorted(p.sender for p in send), far)
           for r, send, far in state.batches({"b"}, now, WINDOW, REACH)}
    assert out["b"] == (["c"], ["a"]) and out["c"] == (["b"], ["a"])
    assert out["a"] == ([], ["b", "c"])
    # agents that stopped planning get no batch, but stay visible to the others: their
    # boxes grow with their plans' age
    late = now + 12.0
    state.take(_plan("a", 2, 0.0, late))
    out = {r: (sorted(p.sender for p in send), far)
           for r, send, far in state.batches({"a"}, late, WINDOW, REACH)}
    assert out == {"a": (["b", "c"], [])}


def test_a_personal_batch_carries_its_far_list_through_the_checks() -> None:
    plan = _plan("a", 3, 0.0, time.time())
    batch = unpack_batch(pack_batch([plan], (), ["b", "c-1"]))
    assert batch.far == ["b", "c-1"] and batch.plans()[0].sender == "a"
    assert unpack_batch(pack_batch([plan])).far == []
    assert unpack_batch(pack_batch([], (), ["b"], 2**63 - 1)).far_until_ns == 2**63 - 1
    for bad in (["b/*"], [""], [3], "b"):
        frame = pack_batch([plan], (), ["b"]).replace(b"\xa3far\x91\xa1b",
                                                        b"\xa3far" + _packed(bad))
        with pytest.raises(ProtocolError, match="far"):
            unpack_batch(frame)


def _packed(value: object) -> bytes:
    import msgpack

    return msgpack.packb(value)


def _np(sender: str, seq: int, x: float, t0: float) -> NeighbourPlan:
    return NeighbourPlan(sender, seq, t0, np.repeat([[x, 0.0, 1.0]], 6, axis=0))


def test_the_table_sets_far_senders_aside_and_takes_them_back() -> None:
    table, t = NeighbourTable("me"), 50.0
    for sender, x in (("a", 1.0), ("b", 9.0)):
        assert table.offer(_np(sender, 1, x, t))
    later = t + 5.0  # both plans 5 s old: a plan this old is very uncertain
    grown = table.prediction_set(later, np.zeros(1))
    assert grown.ids == ["a", "b"] and (grown.extra > 1.0).all()
    table.set_far(["b"], later + NOTICE)
    aside = table.prediction_set(later, np.zeros(1))
    assert aside.ids == ["a"] and aside.known == 2  # b is known, neither predicted nor aged
    assert aside.oldest_t0 == t
    # the notice expires: b ages again, as without personal batches
    back = table.prediction_set(later + NOTICE + 0.01, np.zeros(1))
    assert back.ids == ["a", "b"]
    # a notice without b takes it back at once
    table.set_far(["b"], later + 1.0)
    table.set_far([], later + 1.0)
    assert table.prediction_set(later, np.zeros(1)).ids == ["a", "b"]
    # a plan of a far sender takes it back (one by one, and in columns)
    table.set_far(["a", "b"], later + 1.0)
    assert table.prediction_set(later, np.zeros(1)).ids == []
    assert table.prediction_set(later, np.zeros(1)).known == 2
    assert table.offer(_np("b", 2, 8.0, later))
    assert table.prediction_set(later, np.zeros(1)).ids == ["b"]
    kept = table.offer_columns(["a"], np.array([2]), np.array([later]),
                               np.repeat([[[1.0, 0.0, 1.0]]], 6, axis=1), np.array([V]),
                               ["ok"], 3, 3.0)
    assert kept == 1 and table.prediction_set(later, np.zeros(1)).ids == ["a", "b"]


def test_a_far_start_obstacle_stays_aside_until_its_plan_comes() -> None:
    from agent.neighbours import start_obstacle

    table, t = NeighbourTable("me"), 10.0
    table.set_far(["c"], t + 1.0)
    table.offer(start_obstacle("c", np.array([9.0, 0.0, 1.0]), t, alive=True))
    nbs = table.prediction_set(t + 0.5, np.zeros(1))
    assert nbs.ids == [] and nbs.known == 1
    table.offer(_np("c", 1, 9.0, t + 0.5))
    assert table.prediction_set(t + 0.5, np.zeros(1)).ids == ["c"]


def test_agents_take_their_own_personal_batch_only_through_the_router() -> None:
    """A real router (its own process, with the run's access control) batching with
    --plan-batches near: agent a1 gets a0's plans (near) and names a2 far; a2 cannot read a1's
    personal batch, and no agent can publish one."""
    from coordinator.swarm import Swarm, free_port

    sw = "near-acl"
    metrics_port = free_port()
    with Swarm(sw) as swarm, contextlib.ExitStack() as stack:
        swarm.start_router(batch_plans_s=0.1, agent_ids=["a0", "a1", "a2"], near_plans=True,
                           extra_args=["--metrics-port", str(metrics_port)])
        sessions = {a: stack.enter_context(open_session(swarm.client_config(f"agent-{a}")))
                    for a in ("a0", "a1", "a2")}
        t1 = ZenohTransport(sessions["a1"], sw, "a1", near_plans=True)
        table = NeighbourTable("a1")
        t1.start(table)
        stack.callback(t1.close)
        spy = sessions["a2"].declare_subscriber(keys.near_batch_key(sw, "a1"))
        stack.callback(spy.undeclare)
        got_a2: list[bytes] = []
        own = sessions["a2"].declare_subscriber(keys.near_batch_key(sw, "a2"),
                                                lambda s: got_a2.append(s.payload.to_bytes()))
        stack.callback(own.undeclare)
        forged = declare_stream_publisher(sessions["a0"], keys.near_batch_key(sw, "a1"))
        pubs = {a: declare_stream_publisher(sessions[a], keys.plan_key(sw, a))
                for a in ("a0", "a1", "a2")}
        xs = {"a0": 0.0, "a1": 1.0, "a2": 30.0}
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and (t1.received_plans < 5 or not got_a2):
            now = time.time()
            for a, pub in pubs.items():
                pub.put(encode(_plan(a, int(now * 1e6), xs[a], now)))
            forged.put(pack_batch([_plan("a2", int(now * 1e6), 1.0, now)]))
            time.sleep(0.1)
            t1.poll()
        nbs = table.prediction_set(time.time(), np.zeros(1))
        assert t1.received_plans >= 5 and table.plan("a2") is None  # a2's plans never came
        assert nbs.ids == ["a0"] and t1.drops.as_dict() == {}
        assert table._far == frozenset({"a2"})
        assert got_a2, "a2 got no personal batch of its own"
        assert sorted(unpack_batch(got_a2[-1]).far) == ["a0", "a1"]
        assert spy.try_recv() is None  # a1's batches never reached a2
        scraped = _router_metrics(metrics_port)  # its /metrics counts what it batched
        assert scraped["swarm_router_plans_received_total"] >= 3 * 5, scraped
        assert scraped["personal"] >= 5 and scraped["swarm"] >= 5, scraped


def _router_metrics(port: int) -> dict[str, float]:
    """The router's batcher counters from its /metrics (prometheus_client's parser): plans
    received, and the batches sent by kind."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for smp in fam.samples:
            out[smp.labels.get("kind", smp.name)] = smp.value
    return out


def test_launcher_flies_personal_batches_only_with_its_own_router() -> None:
    from coordinator.launcher import batches_wanted
    from protocol.errors import SwarmError

    assert batches_wanted("near", 8, external_router=False)
    with pytest.raises(SwarmError, match="--plan-batches near"):
        batches_wanted("near", 64, external_router=True)


def test_the_density_table_judges_flatness_by_the_smallest_and_largest_swarm() -> None:
    from bench.swarm import density_table

    rows = [{"agents": n, "density": True, "plan_mode": "near", "scenario": f"random:{n}:1",
             "messages_per_s": m, "agent_ms_per_period": c, "plans_received_per_s": p}
            for n, m, c, p in ((8, 10.0, 3.0, 35.0), (16, 10.5, 3.1, 60.0),
                               (64, 12.4, 3.8, 150.0))]
    notes = "\n".join(density_table(rows).notes)
    assert "messages_per_s: 10.00 at 8 agents, 12.40 at 64 (1.24x; within 25 %: yes)" in notes
    assert "agent_ms_per_period: 3.00 at 8 agents, 3.80 at 64 (1.27x; within 25 %: no)" in notes
    assert "plans_received_per_s" in notes and density_table(rows).rows[2][10] == "315"


def test_a_personal_batch_read_late_sets_nothing_aside_for_longer_than_its_decision() -> None:
    """The far list holds until the batch's own far_until_ns (the decision's instant plus
    the notice), however late the agent reads it."""
    from types import SimpleNamespace

    now = [1000.0]
    tr = ZenohTransport(None, "s", "me", clock=lambda: now[0], near_plans=True)  # type: ignore[arg-type]
    table = NeighbourTable("me")
    tr._sink = table
    for sender in ("a", "b"):
        table.offer(_np(sender, 1, 5.0, now[0]))
    fresh = pack_batch([], (), ["a", "b"], to_ns(now[0] + NOTICE))
    tr._on_batch(SimpleNamespace(payload=fresh))
    assert table.prediction_set(now[0] + 0.3, np.zeros(1)).ids == []
    assert table.prediction_set(now[0] + 0.36, np.zeros(1)).ids == ["a", "b"]
    now[0] += 1.0  # read a second late: already expired
    tr._on_batch(SimpleNamespace(payload=fresh))
    assert table.prediction_set(now[0], np.zeros(1)).ids == ["a", "b"]
    # a notice far in the future is relied on for MAX_FAR_NOTICE_S at most
    tr._on_batch(SimpleNamespace(payload=pack_batch([], (), ["a"], to_ns(now[0] + 60.0))))
    assert table.prediction_set(now[0] + 0.9, np.zeros(1)).ids == ["b"]
    assert table.prediction_set(now[0] + 1.01, np.zeros(1)).ids == ["a", "b"]
