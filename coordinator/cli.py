"""`swarm`: one command, one subcommand per job.

Each subcommand's module is imported only when it runs, so `swarm --help` stays fast and a
service's dependencies load only in the process that needs them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from protocol.scenario import ScenarioError


def _simulate(args: argparse.Namespace) -> int:
    from coordinator.simulate_cmd import run_simulate

    return run_simulate(args)


#: the bench's headroom rows take this much CPU [cores] from a 64-agent flight: an eighth and
#: a quarter of the 2-core machine this was built on (docs/architecture.md, "Scale")
HEADROOM_CORES = (0.25, 0.5)


def _headroom_cores(text: str) -> tuple[float, ...]:
    """``--headroom``: comma-separated cores, each in (0, 2]; ``0`` alone: no rows."""
    out = []
    for part in text.split(","):
        try:
            v = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r} is not a number of cores") from None
        if not 0.0 <= v <= 2.0:
            raise argparse.ArgumentTypeError(f"{part!r}: the thieves take 0 to 2 cores")
        if v > 0:
            out.append(v)
    return tuple(out)


def _bench(args: argparse.Namespace) -> int:
    from coordinator.bench import run_bench

    return run_bench(args)


SCENARIO_HELP = (
    "a preset (paper-4, paper-8), a generator (antipodal:N, random:N:SEED) or a path to a "
    "scenario .toml file"
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm",
        description="Drone-swarm flight stack: B-spline MPC planners with buffered Voronoi "
        "cells, exchanging plans over Eclipse Zenoh.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    s = sub.add_parser(
        "simulate",
        help="fly a scenario in the fast in-process simulator (virtual time)",
        description="Fly a scenario in one process, in virtual time: every agent runs the real "
        "planner, plans pass through a simulated network ([network] in the scenario), the "
        "plant gives the ground truth. Prints the paper-style summary; exit code 0 only when "
        "every agent arrived and no pair ever came closer than r_min.",
    )
    s.add_argument("scenario", help=SCENARIO_HELP)
    s.add_argument("--json", metavar="FILE", help="write the run report as JSON (atomically)")
    s.add_argument("--plot", metavar="FILE.png", help="draw top and side views of the run")
    s.add_argument("--delay", type=float, metavar="S", help="override [network] delay_s")
    s.add_argument("--jitter", type=float, metavar="S", help="override [network] jitter_s")
    s.add_argument("--loss", type=float, metavar="P", help="override [network] loss (0..1)")
    s.add_argument("--seed", type=int, default=0, help="plant noise seed (default 0)")
    s.add_argument("--noise", type=float, metavar="M_S2",
                   help="plant acceleration noise std [m/s^2] (default 0.02)")
    s.add_argument("--stall", action="append", metavar="ID:FROM:TO", default=[],
                   help="agent ID does not plan from FROM to TO [s] (a frozen companion "
                   "computer): its drone flies on along its last plan and brakes to a hover "
                   "after the plant's failsafe time (0.5 s); repeatable, one per agent")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=_simulate)

    b = sub.add_parser(
        "bench",
        help="benchmarks: planner and QP times against a CasADi baseline, simulator speed",
        description="Print benchmark tables: planner step and Clarabel solve times for 1, 3, 7 "
        "and 15 neighbours in conflict, the same QPs solved through CasADi (qpOASES) as the "
        "baseline in the same run, and simulator throughput.",
    )
    b.add_argument("--instances", type=int, default=300, help="QP instances per row (300)")
    b.add_argument("--quick", action="store_true", help="fewer instances, for a smoke run")
    b.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    b.add_argument("--only", choices=["planner", "sim", "swarm", "faults"], action="append",
                   help="run only these parts (repeatable)")
    b.add_argument("--swarm-logs", metavar="DIR",
                   help="keep each `swarm up` run's logs and report under DIR/N[-batches]"
                   "[-normal][-taken-CORES] (default: discarded), e.g. to replay a run that did not "
                   "finish from its trajectory")
    b.add_argument("--headroom", type=_headroom_cores, default=HEADROOM_CORES,
                   metavar="CORES[,CORES...]",
                   help="the headroom rows: fly 64 agents (plans batched) once more for each "
                   "CORES while two CPU thieves at nice -10 take that much of the machine, as "
                   "a busy hour on a shared machine does "
                   f"({','.join(f'{c:g}' for c in HEADROOM_CORES)}; 0: no headroom rows)")
    b.set_defaults(func=_bench)

    _add_later_commands(sub)
    return p


def _add_later_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Service entry points, each its own module with its own parser."""
    services: list[tuple[str, str, str]] = [
        ("router", "protocol.router", "a Zenoh router (zenoh-python in router mode)"),
        # distributed swarm (agent/, sim/, coordinator/ processes over Zenoh)
        ("agent", "agent.__main__", "one drone's agent process (planner + vehicle over Zenoh)"),
        ("sim", "sim.process", "the real-time plant for every drone, with ground truth"),
        ("coordinator", "coordinator.process", "missions, start, termination, run report"),
        ("up", "coordinator.launcher", "fly a scenario: router, sim, coordinator, N agents"),
        # web dashboard (dashboard/): watch and steer the live swarm in a browser
        ("dashboard", "dashboard.__main__", "web dashboard: watch and steer the live swarm"),
        # fault injection (faults/): the safety scorecard in network namespaces (root)
        ("faults", "faults.scorecard", "safety scorecard: scenarios x network/process faults"),
    ]
    for name, module, text in services:
        sp = sub.add_parser(name, help=text, add_help=False)
        sp.set_defaults(func=_delegate(module), delegate=True)


def _delegate(module: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        import importlib

        mod = importlib.import_module(module)
        return int(mod.main(args.rest) or 0)

    return run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    # delegated services parse their own arguments (and their own --help)
    args, rest = parser.parse_known_args(argv)
    if getattr(args, "delegate", False):
        args.rest = rest
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
