"""faults.rows: a scorecard row's verdict from a run report (pure: no network)."""

from __future__ import annotations

from typing import Any

from faults.rows import build_row, verdict


def _agent(aid: str, **kw: Any) -> dict[str, Any]:
    entry = {"id": aid, "arrived": True, "lost": False, "blocked": False, "blocked_by": "",
             "blocker_state": "", "reported_blocked_by": "", "missed_periods": 0,
             "max_neighbour_plan_age_s": 0.3}
    entry.update(kw)
    return entry


def _report(per_agent: list[dict[str, Any]], success: bool) -> dict[str, Any]:
    return {"arrived": sum(a["arrived"] for a in per_agent), "min_distance_m": 0.41,
            "violations": 0, "periods": 900, "success": success,
            "lost": [a["id"] for a in per_agent if a["lost"]],
            "blocked": [a["id"] for a in per_agent if a["blocked"]],
            "termination_time_s": 12.5 if success else None, "per_agent": per_agent}


def _row(fault: str, per_agent: list[dict[str, Any]], success: bool,
         victims: list[str] | None = None) -> dict[str, Any]:
    return build_row("rot-16", fault, len(per_agent), 0.3, _report(per_agent, success), {},
                     {}, victims or [], None, 40.0)


def test_a_drone_stuck_behind_a_live_neighbour_is_not_complete() -> None:
    """Every drone live, one never arrived and claimed a live neighbour blocks it (a stale
    belief): the report did not succeed, and the row is neither complete nor ok."""
    per = [_agent(f"a{k}") for k in range(15)]
    per.append(_agent("a15", arrived=False, reported_blocked_by="a3"))
    row = _row("loss50", per, success=False)
    assert (row["live_agents"], row["arrived"]) == (16, 15)
    assert row["complete"] is False and verdict(row) == "safe, incomplete"
    # a report of the old rule (blocked from the agent's claim, success) is not trusted
    # either: the coordinator named no lost or landed blocker
    per[15].update(blocked=True, blocked_by="a3")
    row = _row("loss50", per, success=True)
    assert row["complete"] is False and verdict(row) == "safe, incomplete"


def test_a_drone_blocked_by_the_killed_drone_on_its_goal_is_complete() -> None:
    """a0 killed (lost by the coordinator's view), a2 blocked by it: complete and ok."""
    per = [_agent("a0", arrived=False, lost=True), _agent("a1"),
           _agent("a2", arrived=False, blocked=True, blocked_by="a0", blocker_state="lost",
                  reported_blocked_by="a0")]
    row = _row("kill1", per, success=True, victims=["a0"])
    assert row["live_agents"] == 2 and row["blocked"] == ["a2"]
    assert row["complete"] is True and verdict(row) == "ok"
    row = _row("kill1", per, success=False, victims=["a0"])  # the report says FAILED
    assert verdict(row) == "safe, incomplete"
