"""The plan relay in a process of its own (``swarm relay``).

The plan datagram path (:mod:`protocol.datagram`) needs one :class:`~protocol.datagram.PlanRelay`
per swarm. ``swarm router --plan-relay HOST:PORT`` serves it from the router's process;
``swarm relay`` serves the same relay alone, beside a router that has none (the upstream
zenohd of deploy/docker-compose.yml, a ``zenohd`` on a ground station):

``swarm relay --listen HOST:PORT`` (default ``0.0.0.0:7449``) reads the swarm's relay key
from ``$SWARM_PLAN_KEY_FILE`` (``plan.key``; :mod:`protocol.plan_keys`), prints ``plan relay
on HOST:PORT`` once it serves, and after SIGINT or SIGTERM its counters (``plan relay
stopped received=... forwarded=... dropped=... unverified=... foreign=...
replayed=...``) and exits 0.
No key, a member's key, or an address it cannot take: one line naming it, exit 2.

``swarm relay --check HOST:PORT`` is a container health check: exit 0 when some process
holds that UDP port (the relay does), 1 when it is free.
"""

from __future__ import annotations

import errno
import socket
import sys
from collections.abc import Sequence

from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.datagram import PlanRelay, relay_address
from protocol.errors import ConfigError, SwarmError
from protocol.metrics import MetricsServer, add_metrics_arguments, metrics_endpoint
from protocol.router_metrics import RouterMetrics
from protocol.signals import stop_on_signals

__all__ = ["DEFAULT_LISTEN", "close_relay", "main", "open_relay", "port_held", "run"]

DEFAULT_LISTEN = "0.0.0.0:7449"


def open_relay(address: tuple[str, int]) -> PlanRelay:
    """A :class:`PlanRelay` serving ``address`` on its thread; prints its ready line.

    :raises ConfigError: no plan key, or the address cannot be taken.
    """
    try:
        relay = PlanRelay(address).start()
    except OSError as exc:
        raise ConfigError(str(exc)) from None
    print(f"plan relay on {address[0]}:{relay.address[1]}", flush=True)
    return relay


def close_relay(relay: PlanRelay) -> None:
    """Stop ``relay`` and print its counters."""
    relay.close()
    st = relay.stats
    print(f"plan relay stopped received={st.received} forwarded={st.forwarded} "
          f"dropped={st.dropped} unverified={st.unverified} foreign={st.foreign} "
          f"replayed={st.replayed}", flush=True)


def run(address: tuple[str, int], metrics: tuple[int | None, str] = (None, "127.0.0.1")
        ) -> int:
    """Serve the relay on ``address`` until SIGINT/SIGTERM (main thread only), and its
    counters as Prometheus metrics on ``metrics`` (port, None: off; host).

    :returns: 0 after a clean shutdown.
    :raises ConfigError: as :func:`open_relay`, or the metrics port cannot be taken.
    """
    counters = RouterMetrics()
    with stop_on_signals() as stop, MetricsServer(counters.registry, *metrics):
        relay = counters.relay = open_relay(address)
        try:
            while not stop.wait(0.2):
                pass
        finally:
            close_relay(relay)
    return 0


def port_held(address: tuple[str, int]) -> bool:
    """True if some socket holds the UDP port of ``address`` (binding it fails with
    ``EADDRINUSE``); False if it is free."""
    family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        try:
            s.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return True
            raise
    return False


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry of ``swarm relay``."""
    p = commandline_parser(
        prog="swarm relay",
        description="Serve the plan relay alone: the UDP fan-out of the agents' signed plan "
        "datagrams (agents and coordinator: --plan-relay to this address), beside a zenoh "
        "router without one. Needs SWARM_PLAN_KEY_FILE (the relay key plan.key of swarm "
        "credentials). "
        "Prints 'plan relay on HOST:PORT' when ready; exit 0 on Ctrl-C or SIGTERM.")
    p.add_argument("--listen", default=DEFAULT_LISTEN, metavar="HOST:PORT",
                   help=f"UDP address to serve (default {DEFAULT_LISTEN})")
    p.add_argument("--check", default=None, metavar="HOST:PORT",
                   help="only check that a process holds this UDP port (exit 0) or not "
                   "(exit 1): a container health check")
    add_metrics_arguments(p)
    args = p.parse_args(argv)
    setup_logging(args)
    try:
        if args.check is not None:
            check = relay_address(args.check, "--check")
            assert check is not None
            return 0 if port_held(check) else 1
        listen = relay_address(args.listen, "--listen")
        assert listen is not None
        return run(listen, metrics_endpoint(args))
    except (SwarmError, OSError) as exc:
        print(f"swarm relay: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
