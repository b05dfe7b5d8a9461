"""What the agent runtime needs of the network, as a protocol (no zenoh here).

The runtime publishes its plan and telemetry through a :class:`Transport` and reads the
newest mission and swarm command from it. Neighbour plans and liveliness events go from the
transport straight into a :class:`NeighbourSink` (the runtime's
:class:`agent.neighbours.NeighbourTable`), on whatever thread the transport receives them.

Implementations: :mod:`agent.zenoh_transport` (Eclipse Zenoh), :mod:`sim.network` (the fast
simulator's in-memory network) and the fakes in ``tests/test_runtime.py``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from agent.neighbours import NeighbourPlan
from protocol.clock import from_ns
from protocol.messages import Command, Mission, Plan, Telemetry

if TYPE_CHECKING:  # protocol.batch imports zenoh, which the agent core never does
    from protocol.batch import PlanBatch

__all__ = ["NeighbourSink", "Transport", "neighbour_plan_from_wire"]


class NeighbourSink(Protocol):
    """Where a transport delivers what it hears of the neighbours (thread-safe)."""

    def offer(self, plan: NeighbourPlan) -> bool:
        """A neighbour's plan arrived; True if it was newer than the one held."""

    def offer_many(self, plans: list[NeighbourPlan]) -> list[NeighbourPlan]:
        """Several plans arrived together (a batch): :meth:`offer` each in turn; returns
        the plans kept."""

    def offer_columns(self, senders: list[str], seq: np.ndarray, t0: np.ndarray,
                      ctrl: np.ndarray, v_max: np.ndarray, status: list[str],
                      degree: int, horizon_s: float) -> int:
        """Plans of one layout arrived together, in columns (a batch; see
        :meth:`agent.neighbours.NeighbourTable.offer_columns`); returns how many were kept."""

    def set_far(self, senders: list[str], until: float) -> None:
        """The router's personal batch names ``senders`` far from this agent: set them
        aside until ``until`` [s, shared clock] (see
        :meth:`agent.neighbours.NeighbourTable.set_far`)."""

    def mark_lost(self, sender: str, now: float) -> None:
        """``sender``'s liveliness vanished at ``now`` [s, shared clock]."""

    def mark_alive(self, sender: str) -> None:
        """``sender``'s liveliness (re)appeared."""


class Transport(Protocol):
    """The agent's link to the swarm."""

    def start(self, sink: NeighbourSink) -> None:
        """Declare everything and begin delivering neighbour events into ``sink``."""

    def poll(self) -> int:
        """Deliver into the sink whatever arrived but was not delivered yet (a transport that
        delivers on its own threads returns 0); the runtime calls it at the start of every
        period. Returns the number of samples taken."""

    def publish_plan(self, plan: Plan) -> None:
        """Send this period's plan to every neighbour (never blocks)."""

    def publish_telemetry(self, telemetry: Telemetry) -> None:
        """Send this period's health figures (never blocks)."""

    def latest_mission(self) -> Mission | None:
        """The newest valid mission for this agent, or None before the first."""

    def latest_command(self) -> Command | None:
        """The newest swarm command (start, stop, land, hold), or None before the first."""

    def invalid_dropped(self) -> int:
        """Received messages dropped as invalid, spoofed or stale so far."""

    def last_heard(self) -> float | None:
        """When [s, shared clock] the swarm was last heard (a neighbour's plan or any
        mission), or None if never: the runtime's radio-loss check."""

    def close(self) -> None:
        """Undeclare everything (idempotent)."""


def neighbour_plan_from_wire(msg: Plan) -> NeighbourPlan:
    """A validated wire plan as the neighbour table holds it: ``t0`` [s] on the shared
    (wall) clock, the spline layout, and the sender's speed bound [m/s]."""
    return NeighbourPlan(
        sender=msg.sender,
        seq=msg.seq,
        t0=from_ns(msg.t0_ns),
        ctrl=np.asarray(msg.ctrl_pts_m, dtype=float),  # read-only already (a wire message)
        horizon_s=msg.horizon_s,
        degree=msg.degree,
        v_max_mps=msg.v_max_mps,
        status=str(msg.status),
    )


def neighbour_plans_from_batch(batch: PlanBatch) -> list[NeighbourPlan]:
    """The plans of a checked batch as :func:`neighbour_plan_from_wire` gives them, built
    from its columns (each plan's control points a read-only view of the batch's)."""
    out, row, ctrl = [], 0, batch.ctrl_pts_m
    for sender, seq, t0, horizon, degree, n, v_max, status in zip(
            batch.sender, batch.seq, batch.t0_ns, batch.horizon_s.tolist(), batch.degree,
            batch.n_ctrl, batch.v_max_mps.tolist(), batch.status, strict=True):
        out.append(NeighbourPlan(sender, seq, from_ns(t0), ctrl[row:row + n], horizon, degree,
                                 v_max, status))
        row += n
    return out
