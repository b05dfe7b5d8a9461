"""Zenoh session configuration and helpers shared by every service.

Choices (see docs/protocol.md):

- endpoints are explicit: ``listen`` and ``connect`` are exactly what is configured
  (an empty ``listen`` means the process listens nowhere, it does not fall back to zenoh's
  ``tcp/[::]:0`` default), and multicast scouting is off unless asked for;
- streams (plans, states, setpoints, telemetry, truth) use
  :data:`zenoh.CongestionControl.DROP`: a slow or dead subscriber can never block a
  control loop, a newer sample replaces a dropped one anyway;
- the link lease (how long a silent peer stays connected, hence how long its liveliness
  tokens survive a network partition) is configurable; a killed process closes its TCP
  link, so its tokens vanish at once regardless of the lease;
- a base config file (``config_file``, ``--zenoh-config FILE`` on every service, else the
  environment variable ``SWARM_ZENOH_CONFIG``) carries what the flags do not: TLS,
  user/password authentication (the client files of ``swarm credentials``,
  :mod:`protocol.auth`), timeouts. The flags' settings (mode, listen and connect
  endpoints, multicast scouting, lease) are written over it, and so is
  zenoh's shared-memory transport, off (``ZenohConfig.shared_memory``: its watchdog thread
  cost each agent 7 % of its CPU);
- a lost router is retried every 0.25 s doubling to 1 s (:data:`RECONNECT_RETRY`), not
  zenoh's 1 s doubling to 4 s, unless the base file sets ``connect/retry``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import zenoh

from protocol.errors import ConfigError

__all__ = [
    "CONFIG_ENV",
    "MODES",
    "ZenohConfig",
    "declare_stream_publisher",
    "open_session",
    "parse_endpoints",
]

MODES = ("peer", "client", "router")
CONFIG_ENV = "SWARM_ZENOH_CONFIG"  # base config file when no --zenoh-config is given
#: How often a session retries a router it lost (or never reached): zenoh's default backs
#: off 1, 2, 4, 4 ... s, so a client whose first attempts fell in a partition could wait 4 s
#: more after the network healed; here 0.25 s doubling to at most 1 s. A base config file
#: that sets ``connect/retry`` keeps its own.
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


def parse_endpoints(text: str | Sequence[str] | None, what: str = "endpoint") -> list[str]:
    """Split comma-separated endpoints (``"tcp/127.0.0.1:7447,tcp/10.0.0.2:7447"``).

    :param text: a comma-separated string, a list of such strings, or ``None``.
    :param what: name used in error messages (``"--connect"``...).
    :raises ConfigError: an endpoint is not ``<protocol>/<address>``.
    """
    if text is None:
        return []
    items = [text] if isinstance(text, str) else list(text)
    out: list[str] = []
    for item in items:
        if not isinstance(item, str):
            raise ConfigError(f"{what}: expected str, got {type(item).__name__}")
        for part in item.split(","):
            part = part.strip()
            if part:
                _check_endpoint(part, what)
                out.append(part)
    return out


def _check_endpoint(endpoint: str, what: str) -> None:
    proto, sep, addr = endpoint.partition("/")
    if not sep or not addr or proto not in _PROTOCOLS:
        raise ConfigError(
            f"{what}: invalid endpoint {endpoint!r}, expected <protocol>/<address> with "
            f"protocol one of {', '.join(_PROTOCOLS)} (e.g. tcp/127.0.0.1:7447)"
        )


@dataclass(frozen=True)
class ZenohConfig:
    """How a process joins the Zenoh network.

    :ivar mode: ``"peer"``, ``"client"`` (talks only through a router) or ``"router"``.
    :ivar listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``; empty: none.
    :ivar connect: endpoints to connect to.
    :ivar multicast_scouting: discover peers by UDP multicast (off by default: explicit
        endpoints only, so tests and multi-swarm hosts never cross-talk).
    :ivar lease_s: link lease [s]: a link that stays silent this long is closed, and with
        it the remote's liveliness tokens. ``None``: zenoh's default (10 s).
    :ivar keep_alive: keep-alive messages per lease (zenoh's default 4); more of them keep
        a lossy link's lease from expiring when a few are lost.
    :ivar config_file: base zenoh config file (json5) the settings above are written over;
        ``None``: ``$SWARM_ZENOH_CONFIG`` if set, else zenoh's defaults.
    :ivar shared_memory: zenoh's shared-memory transport, written over the base file too.
        Off by default: the swarm's messages are small (a 64-agent plan batch, the largest,
        is about 16 KB), and with it on every session ran a watchdog thread that woke 20
        times a second. Measured at 32 agents: zenoh's threads took 5.1 ms of CPU a second
        per agent with it, 3.7 without (7 % of an agent's CPU).
    """

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    lease_s: float | None = None
    config_file: str | None = None
    keep_alive: int | None = None
    shared_memory: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"ZenohConfig.mode: {self.mode!r} is not one of {', '.join(MODES)}")
        object.__setattr__(self, "listen", parse_endpoints(self.listen, "ZenohConfig.listen"))
        object.__setattr__(self, "connect", parse_endpoints(self.connect, "ZenohConfig.connect"))
        if type(self.multicast_scouting) is not bool:
            raise ConfigError("ZenohConfig.multicast_scouting: expected bool")
        if self.mode == "client" and not self.connect and not self.multicast_scouting:
            raise ConfigError(
                "ZenohConfig.connect: client mode without multicast scouting needs at least "
                "one router endpoint"
            )
        if self.lease_s is not None and (
            isinstance(self.lease_s, bool)
            or not isinstance(self.lease_s, int | float)
            or not 0.1 <= self.lease_s <= 3600.0
        ):
            raise ConfigError(f"ZenohConfig.lease_s: {self.lease_s!r} outside [0.1, 3600] s")
        if self.keep_alive is not None and (type(self.keep_alive) is not int
                                            or not 1 <= self.keep_alive <= 100):
            raise ConfigError(f"ZenohConfig.keep_alive: {self.keep_alive!r} outside 1..100")

    @classmethod
    def from_cli(
        cls,
        mode: str = "peer",
        listen: str | Sequence[str] | None = None,
        connect: str | Sequence[str] | None = None,
        *,
        multicast_scouting: bool = False,
        lease_s: float | None = None,
        config_file: str | None = None,
        keep_alive: int | None = None,
    ) -> ZenohConfig:
        """Build from command-line values; ``listen``/``connect`` are comma-separated.

        :raises ConfigError: bad mode or endpoint.
        """
        return cls(
            mode=mode,
            listen=parse_endpoints(listen, "--listen"),
            connect=parse_endpoints(connect, "--connect"),
            multicast_scouting=multicast_scouting,
            lease_s=lease_s,
            config_file=config_file,
            keep_alive=keep_alive,
        )

    def apply(self, conf: zenoh.Config) -> zenoh.Config:
        """Write these settings into an existing ``zenoh.Config`` (e.g. one from a file)."""
        try:
            conf.insert_json5("mode", json.dumps(self.mode))
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
            if self.lease_s is not None:
                conf.insert_json5("transport/link/tx/lease", str(round(self.lease_s * 1000)))
            if self.keep_alive is not None:
                conf.insert_json5("transport/link/tx/keep_alive", str(self.keep_alive))
            conf.insert_json5("transport/shared_memory/enabled",
                              json.dumps(self.shared_memory))
            if json.loads(conf.get_json("connect/retry")) is None:
                conf.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh rejected the configuration: {exc}") from None
        return conf

    def base_file(self) -> str | None:
        """The base config file in use: ``config_file``, else ``$SWARM_ZENOH_CONFIG``."""
        return self.config_file or os.environ.get(CONFIG_ENV) or None

    def to_zenoh(self) -> zenoh.Config:
        """A ``zenoh.Config`` holding these settings over the base config file (or zenoh's
        defaults without one).

        :raises ConfigError: the file is missing or zenoh rejects it.
        """
        path = self.base_file()
        if path is None:
            return self.apply(zenoh.Config())
        if not os.path.isfile(path):
            raise ConfigError(f"zenoh config file {path}: no such file")
        try:
            conf = zenoh.Config.from_file(path)
        except (zenoh.ZError, ValueError) as exc:
            raise ConfigError(f"zenoh config file {path}: {exc}") from None
        return self.apply(conf)


@contextmanager
def open_session(cfg: ZenohConfig | zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a zenoh session and always close it, even if the body raises.

    A session with callback subscribers that is never closed keeps zenoh's threads alive
    and hangs interpreter exit, hence this context manager.

    :raises ConfigError: the session could not be opened (bad config, port in use,
        client mode with no reachable router...).
    """
    conf = cfg.to_zenoh() if isinstance(cfg, ZenohConfig) else cfg
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open zenoh session ({_describe(cfg)}): "
                          f"{zenoh_reason(exc)}") from None
    try:
        yield session
    finally:
        session.close()


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source location it ends with (``at
    /root/.cargo/.../orchestrator.rs:447.``), and, when no router answered, what to check."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(exc)).strip()
    if text.startswith("Unable to connect"):
        text += " (is a router listening there? `swarm router`, or `swarm up` starts one)"
    return text


def _describe(cfg: ZenohConfig | zenoh.Config) -> str:
    if isinstance(cfg, ZenohConfig):
        base = cfg.base_file()
        return (f"mode={cfg.mode}, listen={cfg.listen}, connect={cfg.connect}"
                + (f", config file {base}" if base else ""))
    return "config given as zenoh.Config"


def declare_stream_publisher(
    session: zenoh.Session,
    key: str,
    *,
    express: bool = False,
    priority: zenoh.Priority | None = None,
) -> zenoh.Publisher:
    """Declare a publisher for a high-rate stream whose latest sample is all that matters.

    Uses :data:`zenoh.CongestionControl.DROP`, so ``put`` never blocks the caller when a
    link or subscriber is congested. Not ``express`` by default: zenoh then batches what is
    queued on a link into one frame. Measured here through a router (64 keys at 50 Hz, the
    sim's states): an express ``put`` took about 120 us of the caller's time against 20 us,
    for 0.3 ms more median latency; the sim spent a third of its time in express puts at 64
    drones and fell behind real time.
    The publisher is undeclared when the session closes, or with ``with``/``undeclare()``.

    :param session: an open session.
    :param key: a concrete key from :mod:`protocol.keys` (no wildcards).
    :param express: flush each sample on its own instead of batching.
    :param priority: zenoh priority; ``None``: zenoh's default (``DATA``).
    """
    kwargs: dict[str, object] = {
        "congestion_control": zenoh.CongestionControl.DROP,
        "express": express,
    }
    if priority is not None:
        kwargs["priority"] = priority
    return session.declare_publisher(key, **kwargs)  # type: ignore[arg-type]


def drain(subscriber: Any) -> Iterator[Any]:
    """Every sample a ring- or FIFO-channel subscriber holds now, oldest first, without
    blocking; stops quietly once the subscriber is undeclared or its session closed. Lets a
    loop take a high-rate stream in one batch instead of a Python callback per sample."""
    while subscriber is not None:
        try:
            sample = subscriber.try_recv()
        except zenoh.ZError:
            return
        if sample is None:
            return
        yield sample


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh options every service takes: ``--zenoh-mode``, ``--zenoh-connect``,
    ``--zenoh-listen``, ``--zenoh-config``; read them back with :func:`zenoh_config_from_args`."""
    parser.add_argument("--zenoh-mode", choices=["client", "peer"], default="client",
                        help="client of a router (default), or peer")
    parser.add_argument("--zenoh-connect", default="tcp/127.0.0.1:7447",
                        help="router endpoint(s), comma-separated (default tcp/127.0.0.1:7447)")
    parser.add_argument("--zenoh-listen", default=None,
                        help="endpoints to listen on (peer mode), comma-separated")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="base zenoh config file (json5: TLS, user/password...); the flags "
                        "above override it (default: $SWARM_ZENOH_CONFIG)")


def zenoh_config_from_args(args: argparse.Namespace, lease_s: float | None = None,
                           keep_alive: int | None = None) -> ZenohConfig:
    """The :class:`ZenohConfig` of options added by :func:`add_zenoh_arguments`."""
    return ZenohConfig.from_cli(args.zenoh_mode, args.zenoh_listen, args.zenoh_connect,
                                lease_s=lease_s, config_file=args.zenoh_config,
                                keep_alive=keep_alive)

