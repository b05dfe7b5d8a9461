"""The run summary in the paper's shape (Table 2), shared by `swarm simulate` and `swarm up`."""

from __future__ import annotations

from typing import Any

from protocol.progress import STUCK_AFTER_S

# The paper's Table 2 (Matlab + CasADi), for comparison in the summary.
PAPER_TABLE2 = {
    "paper-4": {"termination_time_s": 7.0, "min_distance_m": 0.459, "qp_ms_mean": 13.9},
    "paper-8": {"termination_time_s": 10.8, "min_distance_m": 0.287, "qp_ms_mean": 18.4},
}


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def summary_table(report: dict[str, Any]) -> str:
    """A small fixed-width table of one run report (keys of `swarm simulate --json`)."""
    paper = PAPER_TABLE2.get(report["scenario"])
    rows: list[tuple[str, ...]] = [("", "this run", "paper (Table 2)") if paper else ("", "this run")]
    r_min = report.get("r_min_m", 0.3)

    def add(label: str, ours: str, theirs: str = "") -> None:
        rows.append((label, ours, theirs) if paper else (label, ours))

    add("scenario", str(report["scenario"]), str(report["scenario"]))
    add("agents arrived", f"{report['arrived']}/{report['agents']}", "")
    add("termination time [s]", _f(report.get("termination_time_s"), ".2f"),
        _f(paper and paper["termination_time_s"], ".1f"))
    add(f"min distance [m] (r_min {r_min})", _f(report.get("min_distance_m"), ".3f"),
        _f(paper and paper["min_distance_m"], ".3f"))
    add("violations of r_min", str(report["violations"]), "")
    if report.get("path_ratio") is not None:  # from the ground-truth trajectories
        add("path / straight line (total, worst)", f"{report['path_ratio']:.3f} "
            f"({report['path_ratio_worst']} {_f(report.get('path_ratio_max'), '.3f')})", "")
        add("altitude excursion max [m]", _f(report.get("altitude_excursion_m"), ".3f"), "")
        add("squared jerk integral [m^2/s^5]", _f(report.get("jerk_sq_integral"), ".1f"), "")
    add("QP solve mean [ms]", _f(report.get("qp_ms_mean"), ".3f"),
        _f(paper and paper["qp_ms_mean"], ".1f"))
    add("QP solve p99 [ms]", _f(report.get("qp_ms_p99"), ".3f"), "")
    add("max slack [m]", _f(report.get("max_slack"), ".3f"), "")
    for key, label in (("tracking_error_m", "tracking error p99 / max [m]"),
                       ("estimate_error_m", "estimate error p99 / max [m]")):
        e = report.get(key)  # the worst drone's (the plant's figures)
        if e is not None:
            add(label, f"{e['p99']:.3f} / {e['max']:.3f}", "")
    if "stuck" in report:  # drones that made no progress toward their goals for a while
        add(f"stuck (no progress {STUCK_AFTER_S:g} s)", stuck_summary(report["stuck"]), "")
    if "deadlocks_resolved" in report:  # stalls detected, each starting an escape
        add("deadlock escapes", str(report["deadlocks_resolved"]), "")
    if "failsafe_brakes" in report:  # swarm up: the sim braked a live agent's drone
        add("failsafe brakes", str(report["failsafe_brakes"]), "")
    cpu = report.get("launcher", {}).get("cpu_in_flight", {})
    if cpu.get("agent_ms_per_period") is not None:  # swarm up: what the flight cost
        add("agent CPU per period [ms]", f"{cpu['agent_ms_per_period']:.2f}", "")
        add("CPU in flight [cores]", f"{cpu['total_cores']:.2f} (agents "
            f"{cpu['agents_cores']:.2f})", "")
    add("result", "SUCCESS" if report["success"] else "FAILED", "")
    widths = [max(len(str(r[c])) for r in rows) for c in range(len(rows[0]))]
    lines = []
    for k, r in enumerate(rows):
        lines.append("  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def failsafe_times(report: dict[str, Any], most: int = 5) -> str:
    """``"; a12 at 3.2 s, a7 at 11.0 s, ..."``: the first ``most`` failsafe brakes of the
    report's flight, by time (from each agent's ``failsafe_at_s``), or ``""``."""
    times = sorted((t, a["id"]) for a in report.get("per_agent", [])
                   for t in a.get("failsafe_at_s", []))
    if not times:
        return ""
    shown = ", ".join(f"{aid} at {t:.1f} s" for t, aid in times[:most])
    return f"; {shown}{', ...' if len(times) > most else ''}"


def stuck_summary(episodes: list[dict[str, Any]], most: int = 3) -> str:
    """``"2: a3 4.2 s 0.16 m from goal, a7 9.0 s ..."``: how many stuck episodes, and the
    first ``most`` (who, since when, how far from its goal), or ``"0"``."""
    if not episodes:
        return "0"
    shown = ", ".join(f"{e['id']} {e['since_s']:.1f} s {e['goal_distance_m']:.2f} m from goal"
                      for e in episodes[:most])
    return f"{len(episodes)}: {shown}{' ...' if len(episodes) > most else ''}"
