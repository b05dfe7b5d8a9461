"""`swarm bench` (or ``python -m bench`` from the checkout): the bench's command line."""

from __future__ import annotations

import argparse
import shlex
import sys

from bench.run import PARTS, run_bench
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging

#: the headroom rows take this much CPU [cores] from a 64-agent flight: an eighth and a
#: quarter of a 2-core machine (docs/architecture.md, "Scale")
HEADROOM_CORES = (0.25, 0.5)


def headroom_cores(text: str) -> tuple[float, ...]:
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


def build_parser() -> argparse.ArgumentParser:
    b = commandline_parser(
        prog="swarm bench",
        description="Print benchmark tables: planner step and Clarabel solve times for 1, 3, 7 "
        "and 15 neighbours in conflict, the same QPs solved through CasADi (qpOASES) as the "
        "baseline in the same run, simulator throughput, the safety envelope over wind, "
        "estimate noise and lag, the swarm over Zenoh and the fault scorecard. Runs from a source checkout (`make bench`).",
    )
    b.add_argument("--instances", type=int, default=300, help="QP instances per row")
    b.add_argument("--quick", action="store_true", help="fewer instances, for a smoke run")
    b.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    b.add_argument("--markdown", metavar="FILE.md",
                   help="also write the report as Markdown (atomically): date, machine, code "
                   "version, then the tables (`make bench`: docs/benchmarks.md)")
    b.add_argument("--only", choices=list(PARTS), action="append",
                   help="run only these parts (repeatable)")
    b.add_argument("--swarm-logs", metavar="DIR",
                   help="keep each `swarm up` run's logs and report under DIR/N[-batches]"
                   "[-normal][-taken-CORES] (default: discarded), e.g. to replay a run that did not "
                   "finish from its trajectory")
    b.add_argument("--headroom", type=headroom_cores, default=HEADROOM_CORES,
                   metavar="CORES[,CORES...]",
                   help="the headroom rows: fly 64 agents (plans batched) once more for each "
                   "CORES while two CPU thieves at nice -10 take that much of the machine, as "
                   "a busy hour on a shared machine does "
                   f"({','.join(f'{c:g}' for c in HEADROOM_CORES)}; 0: no headroom rows)")
    return b


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    setup_logging(args)
    return run_bench(args, command=shlex.join(["swarm", "bench", *argv]))


if __name__ == "__main__":
    sys.exit(main())
