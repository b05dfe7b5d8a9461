"""The scorecard's case list: the default matrix, --quick, and the --envelope loss sweep."""

import pytest

from faults import FaultsError
from faults.catalogue import ALL_FAULTS, ENVELOPE_FAULTS, FAULTS, QUICK_CASES, matrix


def test_default_matrix_is_every_fault_on_both_scenarios_and_leaves_the_sweep_out():
    cases = matrix()
    assert len(cases) == 2 * len(FAULTS) == 38  # restart1 and compose-loss50 among them
    assert {s for s, _ in cases} == {"paper-8", "random:16:1"}
    assert not {f for _, f in cases} & set(ENVELOPE_FAULTS)
    assert matrix(quick=True) == list(QUICK_CASES)


def test_envelope_is_the_loss_sweep_and_its_faults_are_well_formed():
    cases = matrix(["paper-8"], envelope=True)
    assert [f for _, f in cases] == ["loss10", "loss20", "loss30", "loss40", "loss50-to",
                                     "loss50", "loss60", "loss70"]
    pcts = [ALL_FAULTS[f].loss_pct for _, f in cases]
    assert pcts == [10, 20, 30, 40, 50, 50, 60, 70]
    assert ALL_FAULTS["loss50-to"].loss_direction == "to"
    assert all(ALL_FAULTS[f].loss_direction == "both" for _, f in cases if f != "loss50-to")
    # --fault picks envelope faults one by one too
    assert matrix(["paper-8"], ["loss30"]) == [("paper-8", "loss30")]


def test_unknown_fault_names_every_choice():
    with pytest.raises(FaultsError, match=r"unknown fault 'loss99'.*loss50-to"):
        matrix(faults=["loss99"])


def test_restart1_reports_when_the_restarted_agents_plans_are_taken_again():
    from faults.rows import _recovery

    assert ALL_FAULTS["restart1"].action == "restart" and ALL_FAULTS["restart1"].who == "one"
    # the monitor takes plans in seq order: its first one after the restart counts
    assert _recovery("restart1", {"a0": [1.0, 5.0, 5.3]}, {"restarted": 5.2}, ["a0"]) == {
        "restart_used_s": 0.1}
    assert _recovery("restart1", {"a0": [1.0]}, {"restarted": 4.0}, ["a0"]) == {
        "restart_used_s": "never"}  # what a seq count from 0 gave: dropped as old
    assert _recovery("partition1", {"a0": [1.0, 5.0]}, {"fault_end": 4.0}, ["a0"]) == {
        "resume_s": 1.0}
    assert _recovery("kill1", {"a0": [1.0]}, {"fault_end": 4.0}, ["a0"]) == {}
