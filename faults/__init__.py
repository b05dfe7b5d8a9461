"""Real network and process faults for multi-process swarm tests.

- :mod:`faults.netns`: :class:`~faults.netns.Testbed`, a switch namespace with a bridge and
  one network namespace per host, every participant run with ``ip netns exec``;
- :mod:`faults.nft`: loss, partitions (nftables ``bridge`` rules on the switch) and bandwidth
  limits (``tc tbf`` on the switch ports), each removable by its handle;
- :mod:`faults.proxy`: a userspace delaying TCP proxy (the kernel has no netem);
- :mod:`faults.harness`: a zenoh router in the testbed, client arguments, process faults.

See docs/faults.md. Everything here needs root, ``ip``, ``nft`` and ``tc`` except
:mod:`faults.proxy`, which runs anywhere.
"""

from __future__ import annotations

from protocol.errors import SwarmError

__all__ = ["FaultsError"]


class FaultsError(SwarmError):
    """A fault-injection step failed (a command exited non-zero, a process did not start)."""
