"""`swarm faults`: the safety scorecard, a matrix of scenarios x faults on real processes.

Each case (:func:`faults.case.run_case`) flies one scenario as a real multi-process swarm in
a fresh network-namespace testbed with one fault of :mod:`faults.catalogue` applied on the
wire or to the processes; its row (:mod:`faults.rows`) comes from the sim's ground truth
through the coordinator's report: violations of r_min, minimum distance, who arrived.

``swarm faults [--quick | --envelope] [--json FILE] [--markdown FILE] [--scenario SC ...]
[--fault NAME ...] [--logs DIR]``; :func:`run_for_bench` and :func:`format_markdown` serve
``swarm bench``. See docs/faults.md ("Scorecard").
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from faults.case import KERNEL_TCP, PREFIX, VEHICLE_LINKS, run_case
from faults.catalogue import ALL_FAULTS, DEFAULT_SCENARIOS, matrix
from faults.errors import FaultsError
from faults.netns import cleanup_stale, missing_requirements
from faults.rows import verdict
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.scenario import resolve_scenario

__all__ = ["build_parser", "format_markdown", "main", "run_for_bench", "run_matrix"]


def run_matrix(cases: Sequence[tuple[str, str]], *, log: Callable[[str], None] = print,
               log_dir: str | Path | None = None,
               vehicle_link: str = "onboard", kernel_tcp: str = "radio",
               plan_datagrams: bool = True) -> list[dict[str, Any]]:
    """Run the cases one after the other (never in parallel: 2 cores); the rows."""
    cleanup_stale(PREFIX)
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    for k, (scenario, fault) in enumerate(cases, 1):
        log(f"[{k}/{len(cases)}] {scenario} / {fault}: {ALL_FAULTS[fault].text} ...")
        res = run_case(scenario, fault, log=log, log_dir=log_dir, vehicle_link=vehicle_link,
                       kernel_tcp=kernel_tcp, plan_datagrams=plan_datagrams)
        r = res.row
        rows.append(r)
        extra = (f", resume {r['resume_s']} s" if "resume_s" in r else
                 f", restarted agent's plans taken after {r['restart_used_s']} s"
                 if "restart_used_s" in r else "")
        if "dashboard_ok" in r:
            extra += (f", dashboard {'ok' if r['dashboard_ok'] else 'NOT ok'} (alive "
                      f"{r['dashboard_alive']}, {r['dashboard_frames']} frames in "
                      f"{r['dashboard_window_s']} s of flood, interval p50 "
                      f"{r['dashboard_frame_p50_ms']} / p90 {r['dashboard_frame_p90_ms']} ms "
                      f"(before it {r['dashboard_before_p50_ms']} / "
                      f"{r['dashboard_before_p90_ms']} ms), "
                      f"refused {r['dashboard_refused']})")
        log(f"[{k}/{len(cases)}] {scenario} / {fault}: {verdict(r)}: arrived "
            f"{r.get('arrived')}/{r.get('live_agents')} live, min distance "
            f"{r.get('min_distance_m')} m, violations {r.get('violations')}, T "
            f"{r.get('termination_time_s')} s, missed {r.get('missed_periods_pct')} %"
            f"{extra} ({r['wall_s']:.0f} s; total {time.monotonic() - t0:.0f} s)"
            + (f"\n    error: {r['error'][:400]}" if r.get("error") else ""))
    return rows


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def format_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table (one line per case)."""
    head = ("| scenario | fault | agents | live | arrived | min distance [m] | violations | "
            "T [s] | max plan age [s] | max slack | invalid dropped | missed [%] | "
            "resume [s] | verdict |")
    lines = [head, "|" + " --- |" * 14]
    for r in rows:
        lines.append("| " + " | ".join([
            str(r.get("scenario")), str(r.get("fault")), _fmt(r.get("agents")),
            _fmt(r.get("live_agents")), _fmt(r.get("arrived")),
            _fmt(r.get("min_distance_m"), 3), _fmt(r.get("violations")),
            _fmt(r.get("termination_time_s"), 1), _fmt(r.get("max_plan_age_s")),
            _fmt(r.get("max_slack"), 3), _fmt(r.get("invalid_dropped")),
            _fmt(r.get("missed_periods_pct"), 1),
            _fmt(r.get("resume_s", r.get("restart_used_s"))), verdict(r),
        ]) + " |")
    return "\n".join(lines)


def run_for_bench(quick: bool) -> list[dict[str, Any]]:
    """For ``swarm bench``: the quick (or full) matrix; [] when the machine cannot run it."""
    why = missing_requirements()
    if why is not None:
        print(f"faults scorecard skipped: {why}", flush=True)
        return []
    return run_matrix(matrix(quick=quick), log=lambda s: print(s, flush=True))


def build_parser() -> argparse.ArgumentParser:
    p = commandline_parser(
        prog="swarm faults",
        description="The safety scorecard: fly scenarios x faults as real multi-process "
        "swarms in network namespaces (router, sim+coordinator, one host per agent; zenoh "
        "clients over TCP) and judge each case by the sim's ground truth. Needs root, ip, "
        "nft and tc. Exit 0 only when every case ran and stayed safe.")
    p.add_argument("--quick", action="store_true",
                   help="a subset (~10 min): delay, loss, partition, kill, rogue publisher")
    p.add_argument("--scenario", action="append", metavar="SC",
                   help=f"scenario(s) (repeatable; default {', '.join(DEFAULT_SCENARIOS)})")
    p.add_argument("--envelope", action="store_true",
                   help="the loss sweep instead of the matrix: 10 to 70 %% loss both ways "
                   "and 50 %% towards the agents only (~9 min): where arrival stops holding")
    p.add_argument("--fault", action="append", choices=list(ALL_FAULTS), metavar="NAME",
                   help=f"fault(s) (repeatable): {', '.join(ALL_FAULTS)}")
    p.add_argument("--json", metavar="FILE", help="write the rows as JSON")
    p.add_argument("--markdown", metavar="FILE", help="write the Markdown table")
    p.add_argument("--logs", metavar="DIR", help="keep each case's report and process logs")
    p.add_argument("--vehicle-link", choices=VEHICLE_LINKS, default="onboard",
                   help="onboard (default): each agent reaches its simulated drone over a "
                   "link the network faults spare, as a companion computer reaches its "
                   "autopilot; radio: through the router, exposed to every fault")
    p.add_argument("--kernel-tcp", choices=KERNEL_TCP, default="radio",
                   help="radio (default): every host's kernel is tuned for a lossy link "
                   "(linear retransmission timeouts for thin streams, minimum RTO 50 ms), "
                   "as deploy/README.md recommends for drones; stock: Linux defaults")
    p.add_argument("--no-plan-datagrams", action="store_true",
                   help="plans over the zenoh session only (default: also as datagrams "
                   "through the router host's plan relay, swarm agent --plan-relay)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args)
    why = missing_requirements()
    if why is not None:
        print(f"swarm faults: {why}", file=sys.stderr)
        return 2
    try:
        cases = matrix(args.scenario, args.fault, args.quick, args.envelope)
        for s in dict.fromkeys(s for s, _ in cases):
            resolve_scenario(s)
    except FaultsError as exc:
        print(f"swarm faults: error: {exc}", file=sys.stderr)
        return 2
    rows = run_matrix(cases, log=lambda s: print(s, flush=True), log_dir=args.logs,
                      vehicle_link=args.vehicle_link, kernel_tcp=args.kernel_tcp,
                      plan_datagrams=not args.no_plan_datagrams)
    if args.json:
        from protocol.files import write_json_atomic

        write_json_atomic(args.json, rows)
    md = format_markdown(rows)
    print(md, flush=True)
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    return 0 if all(r.get("safe") and not r.get("error") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
