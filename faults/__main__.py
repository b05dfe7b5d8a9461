"""``python -m faults cleanup [--prefix swt] [--all]``: remove what crashed fault runs left.

Deletes namespaces named ``<prefix><pid>-<n>-<host>`` whose owner process is gone (with
``--all``: also those of live runs), the processes still inside them, and the root-namespace
``unreachable`` routes recorded in ``/run/swarm-faults``. Prints what it removed.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from faults import FaultsError
from faults.netns import DEFAULT_PREFIX, cleanup_stale, missing_requirements


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m faults", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("cleanup", help="remove namespaces/routes left by crashed runs")
    c.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"name prefix ({DEFAULT_PREFIX})")
    c.add_argument("--all", action="store_true", help="also testbeds of running processes")
    args = p.parse_args(argv)
    why = missing_requirements()
    if why:
        print(f"faults: {why}", file=sys.stderr)
        return 2
    try:
        removed = cleanup_stale(args.prefix, include_live=args.all)
    except FaultsError as exc:
        print(f"faults: error: {exc}", file=sys.stderr)
        return 1
    for item in removed:
        print(f"removed {item}")
    print(f"{len(removed)} item(s) removed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
