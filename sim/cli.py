"""`swarm simulate`: the fast in-process simulator from the command line."""

from __future__ import annotations

import argparse
import math
import sys

from coordinator.summary import summary_table
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.files import write_json_atomic
from protocol.progress import stuck_text
from protocol.scenario import ScenarioError, resolve_scenario
from sim.fast import simulate
from sim.plant_config import add_plant_arguments, plant_config_for, plant_overrides

SCENARIO_HELP = (
    "a preset (paper-4, paper-8), a generator (antipodal:N, random:N:SEED) or a path to a "
    "scenario .toml file"
)


def build_parser() -> argparse.ArgumentParser:
    s = commandline_parser(
        prog="swarm simulate",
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
    s.add_argument("--stall", action="append", metavar="ID:FROM:TO", default=[],
                   help="agent ID does not plan from FROM to TO [s] (a frozen companion "
                   "computer): its drone flies on along its last plan and brakes to a hover "
                   "after the plant's failsafe time (0.5 s); repeatable, one per agent")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    add_plant_arguments(s)
    return s


def parse_stalls(specs: list[str], ids: list[str]) -> dict[str, tuple[float, float]]:
    """``--stall ID:FROM:TO`` values -> {id: (from, to)}; ScenarioError naming the bad one."""
    out: dict[str, tuple[float, float]] = {}
    for spec in specs:
        aid, _, times = spec.partition(":")
        t_from, _, t_to = times.partition(":")
        try:
            interval = (float(t_from), float(t_to))
        except ValueError:
            raise ScenarioError(f"--stall {spec!r}: expected ID:FROM:TO with times in "
                                "seconds") from None
        if aid not in ids:
            raise ScenarioError(f"--stall {spec!r}: no agent {aid!r} in the scenario")
        if aid in out:
            raise ScenarioError(f"--stall {spec!r}: {aid} already stalls (one interval each)")
        if not (math.isfinite(interval[0]) and math.isfinite(interval[1])
                and 0.0 <= interval[0] <= interval[1]):
            raise ScenarioError(f"--stall {spec!r}: need 0 <= FROM <= TO")
        out[aid] = interval
    return out


def run_simulate(args: argparse.Namespace) -> int:
    scenario = resolve_scenario(args.scenario)
    stalls = parse_stalls(args.stall, [a.id for a in scenario.agents])
    net = {}
    for key, val in (("delay_s", args.delay), ("jitter_s", args.jitter), ("loss", args.loss)):
        if val is not None:
            if val < 0 or (key == "loss" and val > 0.99):
                raise ScenarioError(f"--{key.split('_')[0]} = {val!r}: out of range")
            net[key] = val
    if net:
        scenario = scenario.with_network(**net)
    plant = plant_config_for(scenario, plant_overrides(args))

    def progress(t: float, arrived: int, dmin: float) -> None:
        print(f"  t={t:5.1f} s  arrived {arrived}/{scenario.n}  min distance {dmin:.3f} m",
              file=sys.stderr, flush=True)

    print(f"simulating {scenario.name}: {scenario.n} agents, r_min {scenario.r_min} m, "
          f"up to {scenario.duration:.0f} s", file=sys.stderr, flush=True)
    result = simulate(scenario, plant_config=plant, stalls=stalls,
                      progress=None if args.quiet else progress)
    report = result.report()
    report["network"] = scenario.to_dict()["network"]
    print(summary_table(report))
    for ep in report["stuck"]:
        print(stuck_text(ep))
    print(f"margin {result.margin_m:.3f} m: {result.margin_why}")
    warning = result.margin_warning()
    if warning:
        print(warning)
    print(f"(simulated {result.sim_time_s:.1f} s in {result.wall_time_s:.2f} s wall, "
          f"{_factor(result.sim_time_s / max(result.wall_time_s, 1e-9))} real time)")
    if args.json:
        report["trajectory_10hz"] = result.trajectories.round(4).tolist()
        write_json_atomic(args.json, report)
        print(f"report written to {args.json}")
    if args.plot:
        from sim.plot import plot_result

        plot_result(result, scenario.name, args.plot)
        print(f"figure written to {args.plot}")
    return 0 if result.success else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args)
    return run_simulate(args)


def _factor(x: float) -> str:
    """A real-time factor: whole times from 10x, else to a tenth (0.8x is not 1x)."""
    return f"{x:.0f}x" if x >= 10 else f"{x:.1f}x"
