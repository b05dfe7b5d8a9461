"""`swarm`: one command, one subcommand per job.

Each subcommand's module is imported only when it runs, so `swarm --help` stays fast and a
service's dependencies load only in the process that needs them.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path

from protocol.commandline import EXIT_INTERRUPTED, EXIT_PIPE, EXIT_REFUSED
from protocol.scenario import ScenarioError

#: in a source checkout, the bench package sits beside the product packages (outside the
#: installed ones); an installed wheel has none
BENCH_INIT = Path(__file__).resolve().parents[1] / "bench" / "__init__.py"


def _load_checkout_bench() -> bool:
    """Make the checkout's ``bench`` package importable; False where there is none."""
    if "bench" in sys.modules:
        return True
    if not BENCH_INIT.is_file():
        return False
    # An editable install maps only the product packages, so the console script cannot import
    # bench/ by name: load that one package from the checkout this coordinator package belongs
    # to (its submodules then import from its folder), rather than adding a sys.path entry.
    spec = importlib.util.spec_from_file_location(
        "bench", BENCH_INIT, submodule_search_locations=[str(BENCH_INIT.parent)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench"] = module
    spec.loader.exec_module(module)
    return True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm",
        description="Drone-swarm flight stack: B-spline MPC planners with buffered Voronoi "
        "cells, exchanging plans over Eclipse Zenoh.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    _add_commands(sub)
    return p


def _version() -> str:
    """The installed distribution's version (pyproject.toml's), or that it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bvc-swarm")
    except PackageNotFoundError:
        return "(not installed)"


def _add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """One module per subcommand, each with its own parser (and its own --help)."""
    commands: list[tuple[str, str, str]] = [
        ("simulate", "sim.cli", "fly a scenario in the fast in-process simulator (virtual time)"),
        ("bench", "bench.__main__", "benchmarks, from a source checkout: planner and QP times "
         "against a CasADi baseline, simulator speed, the swarm, the fault scorecard"),
        ("router", "protocol.router", "a Zenoh router (zenoh-python in router mode)"),
        ("relay", "protocol.relay", "the plan relay alone (the plan datagram path's UDP "
         "fan-out), beside a router without one"),
        ("credentials", "protocol.auth", "a swarm's Zenoh users, passwords, access control "
         "and plan datagram key, as files (deploy/README.md)"),
        # distributed swarm (agent/, sim/, coordinator/ processes over Zenoh)
        ("agent", "agent.__main__", "one drone's agent process (planner + vehicle over Zenoh)"),
        ("sim", "sim.process", "the real-time plant for every drone, with ground truth"),
        ("coordinator", "coordinator.process", "missions, start, termination, run report"),
        ("up", "coordinator.launcher", "fly a scenario: router, sim, coordinator, N agents"),
        ("control", "coordinator.control", "send the swarm start, stop, hold or land, as the "
         "dashboard's buttons do"),
        ("emulate", "sim.emulate", "a scenario's drones as PX4-like MAVLink autopilots, "
         "nothing else (UDP 14540+i to the agents, 14550 to a ground station)"),
        ("replay", "coordinator.replay", "a flight recording (run.mcap): its channels and "
         "events; --replan: the planners fed their recorded inputs again"),
        # web dashboard (dashboard/): watch and steer the live swarm in a browser
        ("dashboard", "dashboard.__main__", "web dashboard: watch and steer the live swarm"),
        # fault injection (faults/): the safety scorecard in network namespaces (root)
        ("faults", "faults.scorecard", "safety scorecard: scenarios x network/process faults"),
    ]
    for name, module, text in commands:
        sp = sub.add_parser(name, help=text, add_help=False)
        sp.set_defaults(func=_delegate(module))


def _delegate(module: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        if module.startswith("bench.") and not _load_checkout_bench():
            print("swarm bench: the bench runs from a source checkout (`make bench`), not "
                  "from an installed package", file=sys.stderr)
            return EXIT_REFUSED
        mod = importlib.import_module(module)
        return int(mod.main(args.rest) or 0)

    return run


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    # the subcommands parse their own arguments (and their own --help)
    args, rest = parser.parse_known_args(argv)
    args.rest = rest
    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except KeyboardInterrupt:
        print("swarm: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader went away (`swarm ... | head`): nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PIPE


if __name__ == "__main__":
    sys.exit(main())
