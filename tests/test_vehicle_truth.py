"""The coordinator's figures without a sim (coordinator.vehicle_truth): a sample whenever a
drone's state is newer, the minimum distance over the latest positions, violations per
sample."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.vehicle_truth import VehicleTruth
from protocol.messages import State


def state(aid: str, t: float, x: float, failsafe: bool = False) -> State:
    return State(sender=aid, seq=int(t * 100), stamp_ns=int(t * 1e9),
                 position_m=np.array([x, 0.0, 1.0]), velocity_m_s=np.zeros(3),
                 failsafe=failsafe)


def test_samples_start_once_every_drone_reported_and_count_violations() -> None:
    vt = VehicleTruth(["a0", "a1"], r_min=0.3)
    vt.take(state("a0", 1.0, 0.0))
    assert vt.truth(1.0) is None  # a1 never reported
    vt.take(state("a1", 1.0, 1.0))
    first = vt.truth(1.01)
    assert first is not None and first.ids == ("a0", "a1") and first.seq == 1
    assert first.min_distance_m == pytest.approx(1.0) and first.violations == 0
    assert vt.truth(1.02) is None  # nothing newer: no new sample
    vt.take(state("a1", 0.9, 0.1))  # older than what it has: ignored
    assert vt.truth(1.03) is None
    vt.take(state("a1", 1.1, 0.2, failsafe=True))
    close = vt.truth(1.1)
    assert close is not None and close.min_distance_m == pytest.approx(0.2)
    assert close.violations == 1 and close.failsafe == (False, True)
    vt.take(state("a1", 1.2, 2.0))
    apart = vt.truth(1.2)
    assert apart is not None and apart.min_distance_m == pytest.approx(0.2)  # the minimum so far
    assert apart.violations == 1 and apart.sim_time_s == pytest.approx(0.19)
    vt.take(state("zz", 2.0, 0.0))  # not one of ours
    assert vt.truth(2.0) is None
