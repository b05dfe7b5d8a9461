"""The recording's plan scenes (coordinator.foxglove_scene.PlanSampler) take any plan: one
whose layout has no spline basis is skipped and counted, and many distinct layouts keep a
bounded cache in which the swarm's own layout stays. A real Recorder writes a real MCAP."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.reader import make_reader

from coordinator import foxglove_scene as fox
from coordinator.recorder import Recorder
from protocol import keys
from protocol.codec import encode
from protocol.messages import Plan, PlanStatus
from protocol.scenario import resolve_scenario

SC = resolve_scenario("paper-4")
SW = "layouts"


def plan(seq: int, horizon_s: float = 3.0, degree: int = 3, n_ctrl: int = 6) -> Plan:
    now = time.time_ns()
    return Plan(sender="a0", seq=seq, stamp_ns=now, t0_ns=now,
                ctrl_pts_m=np.linspace((0.0, 0.0, 1.0), (1.0, 1.0, 1.0), n_ctrl),
                horizon_s=horizon_s, degree=degree, r_safe_m=0.2, v_max_mps=1.0,
                status=PlanStatus.OK)


def unchecked(seq: int, **fields: Any) -> Plan:
    """A Plan object with ``fields`` its constructor would refuse (as a crafted in-process
    object, or a future decoder that checks less, could hand the sampler)."""
    p = object.__new__(Plan)
    for name, value in {**plan(seq).__dict__, **fields}.items():
        object.__setattr__(p, name, value)
    return p


def test_a_plan_whose_layout_has_no_basis_is_skipped_and_counted() -> None:
    sampler = fox.PlanSampler()
    bad = unchecked(1, horizon_s=1e-300, degree=5)  # degree 5 over 6 points, 1e-300 s
    assert bad.n_ctrl == 6
    assert sampler.points(bad) is None and sampler.skipped == 1
    assert sampler.points(unchecked(2, horizon_s=float("nan"))) is None
    pts = sampler.points(plan(3))
    assert pts is not None and pts.shape == (fox.PLAN_SAMPLES, 3)
    assert np.allclose(pts[0], (0.0, 0.0, 1.0)) and np.allclose(pts[-1], (1.0, 1.0, 1.0))
    assert sampler.skipped == 2


def test_the_recorder_writes_through_crafted_plans_and_a_flood_of_layouts(
        tmp_path: Path) -> None:
    """A plan of horizon 1e-300 s on the wire is refused by the decoder (counted invalid);
    one that reaches the scene is skipped (counted failed); 2,000 plans of distinct layouts
    between the swarm's own keep at most MAX_LAYOUTS bases, the swarm's layout built
    once; the file reads back with a plan scene for every plan that has a basis."""
    rec = Recorder(tmp_path / "run.mcap", SW, SC, SC.to_toml())
    builds: Counter[tuple[int, int, float]] = Counter()
    build = rec.plans._basis

    def counted(key: tuple[int, int, float]) -> np.ndarray | None:
        builds[key] += 1
        return build(key)

    rec.plans._basis = counted  # type: ignore[method-assign]
    key = keys.plan_key(SW, "a0")
    wire = msgpack.unpackb(encode(plan(1)), raw=False)
    crafted = msgpack.packb({**wire, "seq": 2, "horizon_s": 1e-300, "degree": 5},
                            use_bin_type=True)
    rec.record(key, crafted, time.time_ns())
    assert rec.invalid == 1
    rec._derived(unchecked(3, horizon_s=1e-300, degree=5), "plan", time.time_ns(), "a0")
    assert rec.failed == 1 and rec.plans.skipped == 1
    n, seq = 2000, 10
    for k in range(n):
        rec.record(key, encode(plan(seq, horizon_s=0.05 + k * 1e-6, degree=1 + k % 5)),
                   time.time_ns())
        rec.record(key, encode(plan(seq + 1)), time.time_ns())
        seq += 2
    assert len(rec.plans._bases) <= fox.MAX_LAYOUTS
    assert builds[(3, 6, 3.0)] == 1, builds[(3, 6, 3.0)]
    assert rec.failed == 1 and rec.invalid == 1
    path = rec.finish()
    with path.open("rb") as f:
        scenes = sum(1 for _, ch, _ in make_reader(f).iter_messages()
                     if ch.topic == "/foxglove/plans")
    assert scenes == 2 * n
