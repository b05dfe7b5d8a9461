"""Prometheus metrics of a service, with ``prometheus_client``.

Each long-running service (agent, sim, coordinator, dashboard) keeps its own registry and,
with ``--metrics-port PORT``, serves it at ``http://HOST:PORT/metrics`` from a thread of its
own (``--metrics-host``, loopback by default: the figures say where drones are). Names follow
Prometheus' conventions: the ``swarm_`` prefix, SI units in the name (``_seconds``,
``_meters``), counters ending in ``_total``. Counters a service already keeps are read when
scraped (:class:`Figures`), so the hot path pays nothing for them; histograms are observed
where their events happen.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from protocol.errors import ConfigError

log = logging.getLogger(__name__)

#: histogram buckets [s]: a solve or a planning step; an age or a latency of a plan
SOLVE_BUCKETS = (5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1)
AGE_BUCKETS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class Figure(NamedTuple):
    """One sample read at scrape time: ``kind`` is ``counter`` (the name without
    ``_total``) or ``gauge``; ``labels`` its label values, by name."""

    name: str
    kind: str
    help: str
    value: float
    labels: tuple[tuple[str, str], ...] = ()


class Figures(Collector):
    """A collector of what ``read`` returns at each scrape (figures of one name share its
    kind, help and label names)."""

    def __init__(self, read: Callable[[], Iterable[Figure]]) -> None:
        self._read = read

    def collect(self) -> Iterator[Any]:
        families: dict[str, Any] = {}
        for f in self._read():
            fam = families.get(f.name)
            if fam is None:
                cls = CounterMetricFamily if f.kind == "counter" else GaugeMetricFamily
                fam = families[f.name] = cls(f.name, f.help, labels=[k for k, _ in f.labels])
            fam.add_metric([v for _, v in f.labels], float(f.value))
        yield from families.values()


PORT_ENV = "SWARM_METRICS_PORT"
HOST_ENV = "SWARM_METRICS_HOST"


def _env_port() -> int | None:
    text = os.environ.get(PORT_ENV, "").strip()
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"${PORT_ENV}: {text!r} is not a port number") from None


def add_metrics_arguments(p: argparse.ArgumentParser) -> None:
    """``--metrics-port`` and ``--metrics-host`` (defaults: ``$SWARM_METRICS_PORT``, unset
    or empty: off; ``$SWARM_METRICS_HOST``, else loopback)."""
    g = p.add_argument_group("metrics")
    g.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                   help="serve Prometheus metrics on http://HOST:PORT/metrics (default: "
                   f"${PORT_ENV}, else off)")
    g.add_argument("--metrics-host", default=None, metavar="HOST",
                   help=f"interface of the metrics endpoint (default: ${HOST_ENV}, else "
                   "127.0.0.1)")


def metrics_endpoint(args: argparse.Namespace) -> tuple[int | None, str]:
    """The port (None: off) and host :func:`add_metrics_arguments` chose.

    :raises ConfigError: ``$SWARM_METRICS_PORT`` is not a number."""
    port = args.metrics_port if args.metrics_port is not None else _env_port()
    return port, args.metrics_host or os.environ.get(HOST_ENV) or "127.0.0.1"


class MetricsServer:
    """A registry served over HTTP while open (``port`` None: not served at all)."""

    def __init__(self, registry: CollectorRegistry, port: int | None,
                 host: str = "127.0.0.1") -> None:
        self.registry = registry
        self.port = port
        self.host = host
        self._server: Any = None

    def __enter__(self) -> MetricsServer:
        if self.port is None:
            return self
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--metrics-port: {self.port} outside 0..65535")
        try:
            self._server, _ = start_http_server(self.port, self.host, self.registry)
        except OSError as exc:
            raise ConfigError(f"--metrics-port {self.port}: cannot listen on {self.host} "
                              f"({exc.strerror})") from None
        self.port = int(self._server.server_address[1])
        log.info("metrics on http://%s:%d/metrics", self.host, self.port)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
