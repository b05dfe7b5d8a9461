"""A standalone Zenoh router for the swarm (will become ``swarm router``).

Run ``python -m protocol.router --listen tcp/127.0.0.1:7447``; services then use
``--mode client --connect tcp/127.0.0.1:7447``. The router has multicast scouting off and
listens only on the given endpoints. It prints one ready line
``router listening on <endpoints>`` on stdout once the session is open, and exits with 0
after SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import zenoh

from protocol.errors import ConfigError, SwarmError
from protocol.session import ZenohConfig, open_session, parse_endpoints
from protocol.signals import stop_on_signals

__all__ = ["DEFAULT_LISTEN", "main", "run"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def run(listen: list[str], config_file: str | None = None) -> int:
    """Run a router until SIGINT/SIGTERM.

    Must be called from the main thread (it installs signal handlers).

    :param listen: endpoints to listen on; empty: :data:`DEFAULT_LISTEN`.
    :param config_file: optional zenoh JSON5 config file, used as it is but for the mode
        (router) and, when ``listen`` is not empty, the listen endpoints.
    :returns: process exit code: 0 after a clean shutdown.
    :raises ConfigError: bad endpoints or config file, or the session cannot be opened.
    """
    conf: ZenohConfig | zenoh.Config
    if config_file is not None:
        # The file is the configuration (listen and connect endpoints, TLS, ACLs); only the
        # mode, and the listen endpoints when given on the command line, are set here.
        try:
            base = zenoh.Config.from_file(config_file)
            base.insert_json5("mode", '"router"')
            if listen:
                base.insert_json5("listen/endpoints", json.dumps(list(listen)))
            shown = json.loads(base.get_json("listen/endpoints") or "[]")
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ConfigError(f"{config_file}: cannot load zenoh config: {exc}") from None
        conf = base
    else:
        conf = ZenohConfig(mode="router", listen=list(listen) or [DEFAULT_LISTEN])
        shown = conf.listen
    with stop_on_signals() as stop, open_session(conf):
        print(f"router listening on {','.join(map(str, shown))}", flush=True)
        while not stop.wait(0.2):
            pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry: parse ``argv`` and call :func:`run`."""
    parser = argparse.ArgumentParser(
        prog="swarm router",
        description=(
            "Run a Zenoh router for the swarm. Agents, the simulator, the coordinator and "
            "the dashboard connect to it in client mode (--mode client --connect <endpoint>). "
            "Multicast scouting is off; the router listens only on the given endpoints. "
            "Prints 'router listening on <endpoints>' when ready; stops cleanly (exit 0) "
            "on Ctrl-C or SIGTERM."
        ),
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINTS",
        help=(
            "endpoint(s) to listen on, comma-separated or repeated, "
            f"e.g. tcp/0.0.0.0:7447 (default: {DEFAULT_LISTEN})"
        ),
    )
    parser.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="optional zenoh JSON5 config file for advanced settings (TLS, ACLs...)",
    )
    args = parser.parse_args(argv)
    try:
        return run(parse_endpoints(args.listen, "--listen"), args.config)
    except SwarmError as exc:
        print(f"swarm router: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
