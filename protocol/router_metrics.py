"""The Prometheus metrics of the swarm's own router and plan relay (``swarm router``,
``swarm relay`` with ``--metrics-port``): the counters their parts already keep, read at
each scrape (:class:`protocol.metrics.Figures`).

- ``swarm_relay_datagrams_total{outcome}``: plan datagrams the relay ``received``,
  ``forwarded`` (one per receiving client), ``dropped`` (not passed on: among them the
  ``unverified``, whose tag is not their member's, the ``foreign``, a member's on a key
  not its own, and the ``replayed``, a member's sent again) and ``send_errors``; ``swarm_relay_clients``: the clients heard within its
  ttl.
- ``swarm_router_plans_received_total``: plans the batcher took;
  ``swarm_router_batches_total{kind}``: batches sent (``swarm``, ``personal``);
  ``swarm_router_raw_dropped_total``: rejected plans left out of a full batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry

from protocol.metrics import Figure, Figures

__all__ = ["RouterMetrics"]


class RouterMetrics:
    """A registry over a router's plan ``relay`` and ``batcher`` (either None until it
    runs, or when there is none)."""

    def __init__(self) -> None:
        self.relay: Any = None
        self.batcher: Any = None
        self.registry = CollectorRegistry()
        self.registry.register(Figures(self.figures))

    def figures(self) -> Iterator[Figure]:
        """What a scrape reads now."""
        if self.relay is not None:
            st = self.relay.stats
            for outcome in ("received", "forwarded", "dropped", "unverified", "foreign",
                            "replayed", "send_errors"):
                yield Figure("swarm_relay_datagrams", "counter", "plan datagrams of the relay, "
                             "by outcome", getattr(st, outcome), (("outcome", outcome),))
            yield Figure("swarm_relay_clients", "gauge", "relay clients heard within its ttl",
                         st.clients)
        b = self.batcher
        if b is not None:
            yield Figure("swarm_router_plans_received", "counter", "plans the batcher took",
                         b.received)
            for kind, n in (("swarm", b.batches), ("personal", b.personal)):
                yield Figure("swarm_router_batches", "counter", "plan batches sent, by kind",
                             n, (("kind", kind),))
            yield Figure("swarm_router_raw_dropped", "counter", "rejected plans left out of a "
                         "full batch", b.raw_dropped)
