"""A standalone Zenoh router for the swarm (``swarm router``).

Run ``python -m protocol.router --zenoh-config router.json5 --zenoh-listen
tcp/127.0.0.1:7447`` (``router.json5`` from ``swarm credentials``); services then use
``--zenoh-mode client --zenoh-connect tcp/127.0.0.1:7447``. The router has multicast
scouting off and listens only on the given endpoints. It takes no message over
:data:`~protocol.auth.ROUTER_MAX_MESSAGE_BYTES` from a link: a larger one is dropped where it
arrives and goes to no subscriber. It prints one ready line
``router listening on <endpoints>`` on stdout once the session is open, and exits with 0
after SIGINT or SIGTERM.

``--plan-relay HOST:PORT`` also serves the plan datagram path (:mod:`protocol.datagram`):
a UDP fan-out of the agents' plan datagrams (agents: ``--plan-relay`` to the same address),
which passes on only datagrams their members signed on their own keys; it needs the relay
key (``$SWARM_PLAN_KEY_FILE`` naming ``plan.key``, :mod:`protocol.plan_keys`). Its ready line ``plan relay on HOST:PORT`` comes before the router's.
``swarm relay`` (:mod:`protocol.relay`) serves the same relay alone, beside a router
without one.

With ``--config`` the file is the router's configuration: ``swarm credentials`` (and
``swarm up``, per run) write one with user/password authentication and the swarm's access
control list (:mod:`protocol.auth`). Without a config that enables access control the router
refuses to start (exit 2, one line naming the fix) unless ``--insecure`` is given: it then
admits any client, for development on loopback, and warns so on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

import zenoh

from protocol.auth import MESSAGE_LIMIT_KEY, ROUTER_MAX_MESSAGE_BYTES, has_access_control
from protocol.batch import DEFAULT_BATCH_S, PlanBatcher
from protocol.commandline import parser as commandline_parser
from protocol.commandline import setup_logging
from protocol.datagram import relay_address
from protocol.errors import ConfigError, SwarmError
from protocol.metrics import MetricsServer, add_metrics_arguments, metrics_endpoint
from protocol.relay import close_relay, open_relay
from protocol.router_metrics import RouterMetrics
from protocol.session import ZenohConfig, open_session, parse_endpoints
from protocol.signals import stop_on_signals

__all__ = ["DEFAULT_LISTEN", "downsampling_config", "main", "parse_downsample", "run"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def downsampling_config(rules: dict[str, float]) -> list[dict[str, object]]:
    """zenoh's ``downsampling`` setting for ``rules`` (key expression -> Hz): the router
    forwards at most that many puts a second on each key expression, on each link it sends
    on (egress). A rule keeps one clock per link, not per key: a wildcard would share one
    rate between all the keys it matches, so give one concrete key per stream. The rules
    come checked from :func:`parse_downsample`."""
    return [{"flows": ["egress"], "messages": ["put"],
             "rules": [{"key_expr": k, "freq": float(hz)} for k, hz in rules.items()]}]


def parse_downsample(items: Sequence[str]) -> dict[str, float]:
    """``KEY=HZ`` items (``--downsample``) as a dict; :class:`ConfigError` names a bad one."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, hz = item.rpartition("=")
        try:
            rate = float(hz)
        except ValueError:
            rate = -1.0
        if not sep or not key or not 0.1 <= rate <= 1000.0:
            raise ConfigError(f"--downsample {item!r}: expected KEY=HZ with 0.1 <= HZ <= 1000")
        out[key] = rate
    return out


def _router_config(listen: list[str], config_file: str | None, insecure: bool
                   ) -> tuple[ZenohConfig | zenoh.Config, list[Any]]:
    """The router's configuration (``config_file`` as it is but for the mode and, when
    given, the listen endpoints) and the endpoints it listens on; refused without access
    control unless ``insecure`` (then a warning is printed).

    :raises ConfigError: the file does not load, or it enables no access control."""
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
        conf, guarded = base, has_access_control(base)
    else:
        conf = ZenohConfig(mode="router", listen=list(listen) or [DEFAULT_LISTEN])
        shown, guarded = conf.listen, False
    if not guarded and not insecure:
        where = "no --config" if config_file is None else f"{config_file} enables none"
        raise ConfigError(f"no access control ({where}): give --config with the router.json5 "
                          "of swarm credentials, or --insecure to run open on loopback for "
                          "development")
    if not guarded:
        print(f"swarm router: warning: --insecure: no access control: any client that reaches "
              f"{','.join(map(str, shown))} may publish anything", file=sys.stderr, flush=True)
    return conf, list(shown)


def run(listen: list[str], config_file: str | None = None,
        plan_relay: tuple[str, int] | None = None, batch_plans_s: float | None = None,
        downsample: dict[str, float] | None = None, insecure: bool = False,
        near_plans: bool = False, metrics: tuple[int | None, str] = (None, "127.0.0.1")
        ) -> int:
    """Run a router until SIGINT/SIGTERM.

    Must be called from the main thread (it installs signal handlers).

    :param listen: endpoints to listen on; empty: :data:`DEFAULT_LISTEN`.
    :param config_file: optional zenoh JSON5 config file, used as it is but for the mode
        (router) and, when ``listen`` is not empty, the listen endpoints.
    :param downsample: key expression -> Hz: forward at most that rate per link
        (:func:`downsampling_config`).
    :param near_plans: with ``batch_plans_s``, also each agent's personal batch
        (:class:`~protocol.batch.PlanBatcher` ``near``).
    :param insecure: run without access control (any client may publish anything) when the
        config does not enable it; otherwise that is refused.
    :param metrics: the port (None: off) and host of its Prometheus metrics
        (:class:`~protocol.router_metrics.RouterMetrics`).
    :returns: process exit code: 0 after a clean shutdown.
    :raises ConfigError: bad endpoints or config file, no access control without
        ``insecure``, or the session cannot be opened.
    """
    conf, shown = _router_config(listen, config_file, insecure)
    if isinstance(conf, ZenohConfig):
        conf = conf.to_zenoh()
    conf.insert_json5(MESSAGE_LIMIT_KEY, str(ROUTER_MAX_MESSAGE_BYTES))
    if downsample:
        try:
            conf.insert_json5("downsampling", json.dumps(downsampling_config(downsample)))
        except zenoh.ZError as exc:
            raise ConfigError(f"--downsample: zenoh rejected it: {exc}") from None
    counters = RouterMetrics()
    relay = None
    if plan_relay is not None:
        try:
            relay = counters.relay = open_relay(plan_relay)
        except ConfigError as exc:
            raise ConfigError(f"--plan-relay: {exc}") from None
    try:
        with stop_on_signals() as stop, open_session(conf) as session, \
                MetricsServer(counters.registry, *metrics):
            batcher = counters.batcher = (None if batch_plans_s is None else
                                          PlanBatcher(session, batch_plans_s, near=near_plans))
            try:
                if batcher is not None:
                    batcher.start()
                    print(f"plan batches every {batch_plans_s:g} s"
                          + (", personal ones too" if near_plans else ""), flush=True)
                if downsample:
                    print(f"downsampling {len(downsample)} keys (egress)", flush=True)
                print(f"router listening on {','.join(map(str, shown))}", flush=True)
                while not stop.wait(0.2):
                    pass
            finally:
                if batcher is not None:
                    batcher.close()
    finally:
        if relay is not None:
            close_relay(relay)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """``swarm router``'s flags."""
    parser = commandline_parser(
        prog="swarm router",
        description=(
            "Run a Zenoh router for the swarm. Agents, the simulator, the coordinator and "
            "the dashboard connect to it as clients (their --zenoh-connect <endpoint>). "
            "Multicast scouting is off; the router listens only on the given endpoints. "
            "Prints 'router listening on <endpoints>' when ready; stops cleanly (exit 0) "
            "on Ctrl-C or SIGTERM."
        ),
    )
    parser.add_argument(
        "--zenoh-listen", "--listen",
        dest="listen",
        action="append",
        default=[],
        metavar="ENDPOINTS",
        help=(
            "endpoint(s) to listen on, comma-separated or repeated, "
            f"e.g. tcp/0.0.0.0:7447 (default: {DEFAULT_LISTEN})"
        ),
    )
    parser.add_argument(
        "--zenoh-config", "--config",
        dest="config",
        default=None,
        metavar="FILE",
        help="zenoh JSON5 config file: authentication, access control, TLS (swarm "
        "credentials writes one); the router refuses to start without access control "
        "unless --insecure",
    )
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="run without authentication and access control (any client may publish "
        "anything): for development on loopback only; prints a warning",
    )
    parser.add_argument(
        "--plan-relay",
        default=None,
        metavar="HOST:PORT",
        help=(
            "also relay the agents' plan datagrams on this UDP address (the session-free "
            "plan path for lossy radios; agents use --plan-relay with the same address)"
        ),
    )
    parser.add_argument(
        "--plan-batches",
        choices=["off", "on", "near"],
        default="off",
        help=(
            "on: also publish every swarm's plans as one batch every --batch-interval "
            "seconds on swarm/<id>/plans (agents with --plan-batches on read those instead "
            "of every plan: far fewer messages in large swarms); near: also each agent's "
            "personal batch on swarm/<id>/plans/near/<agent>, only the plans that can "
            "constrain it and the ids of the senders far from it (agents with --plan-batches "
            "near read that instead)"
        ),
    )
    parser.add_argument(
        "--batch-interval",
        type=float,
        default=DEFAULT_BATCH_S,
        metavar="S",
        help="seconds between two plan batches, 0.005..1 (with --plan-batches on or near)",
    )
    parser.add_argument(
        "--downsample",
        action="append",
        default=[],
        metavar="KEY=HZ",
        help=(
            "forward at most HZ puts a second on KEY to each subscriber link (repeatable; "
            "one concrete key each: a wildcard shares one rate between its keys). swarm up "
            "uses it for the drones' states to the agents in large swarms on one machine"
        ),
    )
    add_metrics_arguments(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry: parse ``argv`` and call :func:`run`."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args)
    try:
        if not 0.005 <= args.batch_interval <= 1.0:
            raise ConfigError(f"--batch-interval: {args.batch_interval} s outside 0.005..1")
        batches = None if args.plan_batches == "off" else args.batch_interval
        return run(parse_endpoints(args.listen, "--listen"), args.config,
                   relay_address(args.plan_relay),
                   batches, parse_downsample(args.downsample), args.insecure,
                   args.plan_batches == "near", metrics_endpoint(args))
    except SwarmError as exc:
        print(f"swarm router: error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
