"""`swarm bench`: benchmark tables, each with a baseline measured in the same run.

- planner: planner step, and DAQP and Clarabel solve times for 1, 3, 7 and 15 neighbours
  in conflict, the same QPs through CasADi's qpOASES as the baseline (:mod:`bench.planner`),
  and the plan decode times;
- sim: the fast simulator's real-time factor on paper-8 (:mod:`bench.simulator`);
- envelope: violations and arrival over wind gusts, estimate noise and tracking lag in the
  fast simulator, with ``swarm up`` spot checks (:mod:`bench.envelope`);
- swarm: plan-message latency over Zenoh and the largest real-time swarm; then the headroom:
  64 agents again while CPU thieves take ``--headroom`` cores away (the row with nothing
  taken is its baseline) (:mod:`bench.swarm`);
- faults: the fault scorecard (when its package is present).

Each table is printed as it is done; ``--json`` writes the figures, ``--markdown`` the
report (:mod:`bench.markdown`) and its plots in ``img/`` beside it: the solver comparison,
the envelope and the scale curve (:mod:`bench.plots`).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.envelope import SPOTS
from bench.markdown import Part, document, write_markdown
from bench.provenance import machine
from bench.tables import Table
from protocol.files import write_json_atomic

PARTS = ("planner", "sim", "envelope", "swarm", "faults")
QUICK_INSTANCES = 60
DENSITY_NS = (8, 16, 32, 64)  # the swarm part's constant-density rows (random:N:1)

#: a part's figures (merged into the JSON) and its report section (None: it could not run
#: on this machine)
Outcome = tuple[dict[str, Any], Part | None]


def _show(block: Table | str) -> Table | str:
    print(block.text() if isinstance(block, Table) else block, flush=True)
    return block


def _img(args: argparse.Namespace, name: str) -> Path:
    """Where a plot of the Markdown report goes: ``img/NAME`` beside it."""
    return Path(args.markdown).parent / "img" / name


def _planner(args: argparse.Namespace) -> Outcome:
    from bench.planner import (
        bench_codec,
        bench_planner,
        codec_table,
        planner_table,
        ratio_table,
    )
    from bench.plots import solver_plot

    n = QUICK_INSTANCES if args.quick else args.instances
    rounds = 1 if args.quick else 3
    intro = (f"planner and QP ({n} instances per row, each instance's least time of {rounds} "
             "rounds): the planner step (assembly, solve, unpacking) with its solver (DAQP "
             "by default, warm-started from the previous period; Clarabel when it fails), "
             "each instance planned one period earlier first, as in flight; the step's first QP "
             "solved again by DAQP (cold, and warm from that period), Clarabel and "
             "CasADi/qpOASES (the solver call alone); targets at 7 and 15 conflicts: "
             "qpOASES / DAQP >= 4x, qpOASES / step >= 2x, p99 <= 2x the median; paper: "
             "13.9 / 18.4 ms")
    print(intro, flush=True)
    rows = bench_planner(n, rounds=rounds)
    planner = _show(planner_table(rows))
    ratios = _show(ratio_table(rows))
    c = bench_codec(500 if args.quick else 2000)
    codec = _show(codec_table(c))
    blocks: list[Table | str] = [planner, ratios, codec]
    if args.markdown:
        solver_plot(rows, _img(args, "solvers.png"))
        blocks.insert(2, "![median times per conflict count by solver](img/solvers.png)")
    print()
    return {"planner": rows, "codec": c}, Part("Planner and QP", intro, blocks)


def _sim(args: argparse.Namespace) -> Outcome:
    from bench import simulator

    repeats = 1 if args.quick else 3
    large = 0 if args.quick else 1
    intro = (f"fast simulator real-time factor on {simulator.SCENARIO} (median of {repeats}; "
             f"target >= {simulator.REALTIME_FACTOR_TARGET:g}x real time)"
             + (f" and on {simulator.LARGE} (one run; target >= {simulator.LARGE_TARGET:g}x)"
                if large else ""))
    print(intro, flush=True)
    s = simulator.bench_sim(repeats, large)
    table = _show(simulator.sim_table(s))
    print()
    return {"sim": s}, Part("Fast simulator", intro, [table])


def _envelope(args: argparse.Namespace) -> Outcome:
    import tempfile

    from bench.envelope import FULL, QUICK, intro, plot, spot_checks, spot_table, sweep
    from bench.envelope import tables as envelope_tables

    grid = QUICK if args.quick else FULL
    text = intro(grid["seeds"])
    print(text, flush=True)
    results = sweep(grid, progress=lambda line: print(line, file=sys.stderr, flush=True))
    blocks: list[Table | str] = [_show(t) for t in envelope_tables(results)]
    spots: list[dict[str, Any]] = []
    if not args.quick:
        with tempfile.TemporaryDirectory(prefix="envelope-") as logs:
            spots = spot_checks(SPOTS, Path(logs), progress=lambda line: print(
                line, file=sys.stderr, flush=True))
        blocks.append(_show(spot_table(spots)))
    if args.markdown:
        plot(results, _img(args, "envelope.png"))
        blocks.append("![the envelope: closest pair over r_min per cell](img/envelope.png)")
    print()
    return ({"envelope": {"cells": results, "spots": spots}},
            Part("Envelope: wind, estimate error, tracking lag", text, blocks))


def _swarm(args: argparse.Namespace) -> Outcome:
    from bench.plots import scale_plot
    from bench.swarm import bench_latency, bench_scale, density_table, latency_table, scale_table

    intro = ("swarm over Zenoh: plan latency (router vs peer to peer), then `swarm up "
             "--agents N` for the largest real-time swarm ...")
    print(intro, flush=True)
    latency = bench_latency(n_msgs=300 if args.quick else 1000)
    lat = _show(latency_table(latency))
    print()
    scale = bench_scale(ns=(8, 16) if args.quick else (8, 16, 32, 64),
                        batched=() if args.quick else (48, 64),
                        batched_normal=() if args.quick else (64,),
                        headroom=(() if args.quick else [(64, c) for c in args.headroom]),
                        unrecorded=(8,),
                        density=DENSITY_NS,
                        density_modes=("near",) if args.quick else ("on", "near"),
                        log_dir=args.swarm_logs)
    sc = _show(scale_table(scale))
    print()
    dens = _show(density_table(scale))
    blocks: list[Table | str] = [lat, sc, dens]
    if args.markdown:
        scale_plot(scale, _img(args, "scale.png"))
        blocks.append("![swarm up against N: what an agent receives, its CPU, missed "
                      "periods](img/scale.png)")
    print()
    return {"swarm": {"latency": latency, "scale": scale}}, Part("Swarm over Zenoh", intro, blocks)


def _faults(args: argparse.Namespace) -> Outcome:
    if importlib.util.find_spec("faults.scorecard") is None:
        return {}, None
    scorecard: Any = importlib.import_module("faults.scorecard")
    intro = "the fault scorecard's quick matrix (network namespaces; needs root, ip, nft and tc)"
    rows = scorecard.run_for_bench(quick=True)
    table = _show(scorecard.format_markdown(rows))
    return {"faults": rows}, Part("Fault scorecard", intro, [table]) if rows else None


RUNNERS: dict[str, Callable[[argparse.Namespace], Outcome]] = {
    "planner": _planner, "sim": _sim, "envelope": _envelope, "swarm": _swarm,
    "faults": _faults}


def _mode(args: argparse.Namespace, ran: list[str]) -> str:
    """How the parts that ran were run: quick (a smoke run) or full, with their sizes."""
    if args.quick:
        sizes = {"planner": f"{QUICK_INSTANCES} QP instances per row in 1 round",
                 "sim": "1 simulator run",
                 "envelope": "a 2 x 2 x 2 grid on paper-8 and random:16:1, 1 seed, no spot "
                 "checks",
                 "swarm": "300 latency messages, swarms of 8 and 16 agents only (no batched, "
                 "baseline-policy or headroom rows), random:N:1 for N = 8, 16, 32, 64 with "
                 "personal batches"}
    else:
        cores = ", ".join(f"{c:g}" for c in args.headroom) or "no"
        sizes = {"planner": f"{args.instances} QP instances per row, least of 3 rounds each",
                 "sim": "median of 3 simulator runs",
                 "envelope": "3 x 4 x 3 cells on 4 scenarios, 3 seeds each, "
                 f"{len(SPOTS)} swarm up spot checks",
                 "swarm": "1000 latency messages, swarms of 8, 16, 32 and 64 agents, 48 and 64 "
                 f"batched, 64 under the normal policy, headroom rows with {cores} cores taken, "
                 "random:N:1 for N = 8, 16, 32, 64 with batches and personal batches"}
    done = [f"{p}: {sizes[p]}" for p in ran if p in sizes]
    mode = "quick (a smoke run, not the full bench)" if args.quick else "full"
    return "; ".join([mode, *done])


def run_bench(args: argparse.Namespace, command: str = "swarm bench") -> int:
    """Run the chosen parts in order; ``command``: the command line, for the report."""
    chosen = [p for p in PARTS if p in (args.only or PARTS)]
    facts = machine()  # the date, load and code as the bench starts
    results: dict[str, Any] = {}
    parts: list[Part] = []
    ran: list[str] = []
    for name in chosen:
        figures, part = RUNNERS[name](args)
        results.update(figures)
        if part is not None:
            parts.append(part)
            ran.append(name)
    if args.json:
        write_json_atomic(args.json, results)
        print(f"figures written to {args.json}", file=sys.stderr)
    if args.markdown:
        not_run = [p for p in PARTS if p not in ran]
        write_markdown(args.markdown, document(parts, facts, command, ran, not_run, _mode(args, ran)))
        print(f"report written to {args.markdown}", file=sys.stderr)
    return 0
