"""Real multi-process swarms flown through real network and process faults.

Each test runs one case of the safety scorecard (:func:`faults.case.run_case`): a
router host, a sim+coordinator host and one host per agent, in network namespaces, zenoh
clients over TCP; the fault goes on the wire (nftables on the switch, the delaying proxy) or
to the processes (SIGKILL, SIGSTOP, router restart, a rogue publisher in its own host). The
verdict comes from the sim's ground truth in the coordinator's report:

- zero violations of r_min in every case (min distance >= r_min);
- every live agent arrives (or is reported blocked by a dead drone on its goal) within the
  scenario's duration;
- after a partition heals, the partitioned agents' plans reach another host again within
  3 s (a plan monitor in the sim host records every plan's arrival);
- killed and frozen agents are avoided (no drone comes within r_min of them);
- the rogue publisher changes nothing but the drop counters (same outcome as a clean run).

Default (``make test``): six representative cases on paper-8 (delay 100 ms, 50 % loss
both ways, the compose services' own commands under the same loss, partition of one agent,
SIGKILL, rogue publisher against a clean run);
``make test-slow``: the whole matrix of docs/faults.md, paper-8 and the 16-agent
``random:16:1``. Marked ``net``; skipped with the reason without root or the tools. A
failing case here is a design finding (docs/faults.md, "Scorecard"), not a flaky test: the
numbers are in the assertion message.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from faults.case import PREFIX, CaseResult, run_case
from faults.catalogue import FAULTS, matrix
from faults.compose import NO_COMPOSE, compose_bin
from faults.netns import cleanup_stale, missing_requirements
from protocol.scenario import resolve_scenario

_why = missing_requirements()

pytestmark = [
    pytest.mark.net,
    pytest.mark.skipif(_why is not None, reason=_why or ""),
]

RESUME_S = 3.0  # plans of a healed agent are seen again within this [s]
DEFAULT_CASES = {("paper-8", "delay100"), ("paper-8", "partition1"), ("paper-8", "kill1"),
                 ("paper-8", "rogue"), ("paper-8", "loss50"), ("paper-8", "compose-loss50")}


@pytest.fixture(scope="module", autouse=True)
def _stale() -> Iterator[None]:
    cleanup_stale(PREFIX)  # testbeds of earlier runs that were killed
    yield


def fly(scenario: str, fault: str, log_dir: Path | None = None) -> CaseResult:
    res = run_case(scenario, fault, log=print, log_dir=log_dir)
    print(json.dumps(res.row, default=str))
    assert res.row.get("error") is None, res.row["error"]
    assert res.report is not None
    return res


# restarted by a fault action: its kept log's name, and its ready line
RESTARTED = {"sim": ("sim", "sim ready"), "router": ("router-router", "router listening on")}


def assert_both_runs_logged(log_dir: Path, scenario: str, fault: str, action: str) -> None:
    """The kept logs of a restarted process hold both of its runs: NAME-1.log the first
    (until the restart), NAME.log the second."""
    name, ready = RESTARTED[action]
    where = log_dir / f"{scenario}-{fault}".replace(":", "_")
    kept = sorted(p.name for p in where.iterdir())
    first, second = (where / f"{name}-1.log").read_text(), (where / f"{name}.log").read_text()
    assert ready in first and ready in second, kept
    assert first != second, kept


def _explain(res: CaseResult) -> str:
    r = res.row
    return (f"{r['scenario']}/{r['fault']}: min distance {r['min_distance_m']} m (pair "
            f"{r.get('min_pair')}), violations {r['violations']}, close pairs "
            f"{r.get('close_pairs')}, max plan age {r['max_plan_age_s']} s, lost "
            f"{r.get('lost')}, arrived {r['arrived']}/{r['live_agents']}, message "
            f"{r.get('message')!r}, fault timeline {res.events}")


def assert_safe(res: CaseResult) -> None:
    r_min = resolve_scenario(res.row["scenario"]).r_min
    r = res.row
    assert r["violations"] == 0, _explain(res)
    assert r["min_distance_m"] is not None and r["min_distance_m"] >= r_min, _explain(res)


def assert_live_agents_arrive(res: CaseResult) -> None:
    """Every agent alive at the end arrived (or is blocked by a dead drone on its goal)
    before the scenario's duration ran out."""
    rep = res.report
    assert rep is not None
    sc = resolve_scenario(res.row["scenario"])
    for a in rep["per_agent"]:
        if not a["lost"]:
            assert a["arrived"] or a["blocked"], (a, _explain(res))
            if a["arrived"]:
                assert a["arrival_time_s"] <= sc.duration, (a, _explain(res))
    assert res.row["complete"], _explain(res)


def assert_victims_avoided(res: CaseResult) -> None:
    r_min = resolve_scenario(res.row["scenario"]).r_min
    d = res.row.get("min_distance_to_victims_m")
    assert d is not None and d >= r_min, (f"closest approach to {res.victims}: {d} m",
                                          _explain(res))


def assert_plans_resume(res: CaseResult) -> None:
    """The victims' plans reach the sim host again within RESUME_S of the fault's end."""
    for v in res.victims:
        assert res.arrivals.get(v), f"no plans of {v} ever seen by the monitor"
    r = res.row.get("resume_s")
    assert isinstance(r, float) and r <= RESUME_S, (f"plans of {res.victims} seen again "
                                                    f"{r} s after the fault ended",
                                                    _explain(res))


def _gap_during_fault(res: CaseResult, agent: str) -> float:
    """Largest gap in the monitor's arrivals of ``agent`` around the fault [s]."""
    xs = sorted(res.arrivals.get(agent, []))
    if len(xs) < 2:
        return 0.0
    return max(b - a for a, b in itertools.pairwise(xs))


def check_case(res: CaseResult) -> None:
    """Every requirement that applies to this case's fault."""
    spec = FAULTS[res.row["fault"]]
    n = res.row["agents"]
    assert_safe(res)
    if spec.action == "kill":
        assert res.row["lost"] == res.victims, _explain(res)
        assert res.row["live_agents"] == n - len(res.victims)
        assert_victims_avoided(res)
    else:
        assert res.row["live_agents"] == n, _explain(res)  # everyone is back at the end
    if spec.action == "stop":
        assert_victims_avoided(res)
        brakes = {p["id"]: p["failsafe_brakes"] for p in res.report["per_agent"]}
        # its commands stopped with it: the sim's failsafe braked its drone (and counted it)
        assert all(brakes[v] >= 1 for v in res.victims), brakes
    if spec.action in ("partition", "stop", "router"):
        assert_plans_resume(res)
        for v in res.victims:  # the fault really silenced them
            assert _gap_during_fault(res, v) >= 0.8 * spec.length_s or spec.action == "router"
    if spec.rogue:
        assert res.row["invalid_dropped"] > 0 and res.rogue_sent, res.row
    if spec.action == "sim":  # the plant really went away and came back once
        assert res.row["sim_restarts"] == 1, res.row
    assert_live_agents_arrive(res)


# --------------------------------------------------------------------------- default cases


@pytest.mark.timeout(300)
def test_partition_of_one_agent_heals_and_stays_safe() -> None:
    check_case(fly("paper-8", "partition1"))


@pytest.mark.timeout(300)
def test_killed_agent_is_avoided_and_the_others_arrive() -> None:
    check_case(fly("paper-8", "kill1"))


@pytest.mark.timeout(300)
def test_delay_100ms_every_link_stays_safe() -> None:
    res = fly("paper-8", "delay100")
    check_case(res)
    assert res.row["max_plan_age_s"] >= 0.2  # the delay was really there (2 x 100 ms)


@pytest.mark.timeout(300)
def test_loss_50_percent_both_ways_every_agent_arrives_safely() -> None:
    """75 % of round trips fail: the zenoh links stall and close, plans still come as
    datagrams (two copies each) and every agent arrives."""
    res = fly("paper-8", "loss50")
    check_case(res)
    assert res.row["max_plan_age_s"] >= 0.6, res.row  # the loss was really there


@pytest.mark.timeout(300)
@pytest.mark.skipif(compose_bin() is None, reason=NO_COMPOSE)
def test_compose_services_under_50_percent_loss_every_agent_arrives() -> None:
    """deploy/docker-compose.yml's own commands (router, relay, sim, coordinator, one
    agent service per id) under 50 % loss both ways: the relay service carries the signed
    plan datagrams, nobody comes within r_min and all 8 arrive."""
    res = fly("paper-8", "compose-loss50")
    check_case(res)
    r = res.row
    assert (r["layout"], r["plan_datagrams"], r["vehicle_link"]) == (
        "compose", True, "onboard"), r
    assert r["arrived"] == 8 and r["violations"] == 0, r
    assert r["max_plan_age_s"] >= 0.6, r  # the loss was really there
    # the relay process forwarded the plans and telemetry, every datagram signed
    assert r["relay_forwarded"] > 1000 and r["relay_unverified"] == 0, r


@pytest.mark.timeout(500)
def test_rogue_publisher_changes_only_the_drop_counters() -> None:
    clean = fly("paper-8", "none")
    rogue = fly("paper-8", "rogue")
    check_case(clean)
    check_case(rogue)
    assert clean.row["invalid_dropped"] == 0
    assert rogue.row["invalid_dropped"] > 0
    assert sum(rogue.rogue_sent.values()) > 1000, rogue.rogue_sent
    # the outcome is a clean run's, within the run-to-run spread of the Zenoh swarm
    assert rogue.row["arrived"] == clean.row["arrived"] == 8
    tc, tr = clean.row["termination_time_s"], rogue.row["termination_time_s"]
    assert abs(tr - tc) <= max(2.5, 0.3 * tc), (tc, tr)
    assert rogue.row["missed_periods_pct"] <= clean.row["missed_periods_pct"] + 2.0
    assert rogue.row["agent_exits"] == clean.row["agent_exits"] == 0
    # the flood of fake senders at the dashboard (faults.flood): it lives, shows the swarm's
    # own agents in every frame, refuses what overflows its table and keeps making frames.
    # Its 100 ms criterion is tests/test_dashboard_flood.py's; here it shares 2 cores with
    # the whole swarm (dashboard_ok is in the row, not asserted)
    r = rogue.row
    assert r["dashboard_alive"] and r["dashboard_agents_shown"] == "8/8", r
    assert r["dashboard_refused"].get("too_many_agents", 0) > 0
    assert r["dashboard_refused"].get("implausible", 0) > 0
    assert r["dashboard_frames"] >= 0.4 * 10 * r["dashboard_window_s"], r
    assert r["dashboard_frame_p50_ms"] <= 150.0, r


# --------------------------------------------------------------------------- the matrix


SLOW_CASES = [c for c in matrix() if c not in DEFAULT_CASES]

# Faults where the swarm stays safe but not every live agent is expected to arrive within
# the duration: the arrival requirement is reported as xfail with its numbers, while the
# safety assertions above stay hard. Empty: every fault of the matrix must arrive.
LIVENESS_FINDINGS: dict[str, str] = {}

# Cases known not to be reliably safe: the safety assertion is reported as xfail with its
# numbers, never as a pass. Empty: every case of the matrix must be safe.
SAFETY_FINDINGS: dict[tuple[str, str], str] = {}


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize(("scenario", "fault"), SLOW_CASES,
                         ids=[f"{s}-{f}" for s, f in SLOW_CASES])
def test_fault_matrix(scenario: str, fault: str, tmp_path: Path) -> None:
    if FAULTS[fault].compose and compose_bin() is None:
        pytest.skip(reason=NO_COMPOSE)
    action = FAULTS[fault].action
    res = fly(scenario, fault, tmp_path if action in RESTARTED else None)
    if action in RESTARTED:
        assert_both_runs_logged(tmp_path, scenario, fault, action)
    if (scenario, fault) in SAFETY_FINDINGS:
        try:
            assert_safe(res)
        except AssertionError as exc:
            pytest.xfail(f"known design finding (SAFETY, docs/faults.md): "
                         f"{SAFETY_FINDINGS[(scenario, fault)]}; {exc}")
    assert_safe(res)  # safety is never waived elsewhere
    if fault in LIVENESS_FINDINGS:
        try:
            check_case(res)
        except AssertionError as exc:
            pytest.xfail(f"known design finding (liveness, docs/faults.md): "
                         f"{LIVENESS_FINDINGS[fault]}; {exc}")
    else:
        check_case(res)
    if fault == "none":  # the 0.2 s period holds in namespaces on this machine
        assert res.row["missed_periods_pct"] <= 5.0, res.row["most_missed"]
