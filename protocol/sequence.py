"""Sequence numbers that survive restarts.

A sender numbers its messages per topic from an *epoch*: the microseconds of its clock
(the shared wall clock; a virtual clock in the fast simulator) when its process started,
then one more per message. A process started again under the same id (systemd, compose)
therefore numbers above everything it sent before, so receivers that keep only a higher
seq take its messages at once, without a second ordering field on the wire. An honest
sender's seq never runs ahead of its clock: it sends far fewer than a million messages a
second. A receiver therefore refuses a seq above its own clock in microseconds plus
:data:`MAX_SEQ_LEAD_S` (:func:`seq_plausible`) as implausible: a forged seq of ``2**63 - 1``
is dropped (counted) instead of silencing its id for good. One under the bound still
outranks the id's own messages until its process starts again (its epoch is its start), so
a seq is only as good as the check of who may send for that id: on zenoh the router's ACL
lets only that agent publish its keys; on the plan datagram path the relay passes on only
what that agent signed with its own key (:mod:`protocol.datagram`).

Seqs of one epoch step by one; a step of more than :data:`EPOCH_JUMP` is a new epoch (a
restarted sender): :func:`new_epoch` tells counters to start again from there.
"""

from __future__ import annotations

__all__ = ["EPOCH_JUMP", "MAX_SEQ_LEAD_S", "new_epoch", "seq_origin", "seq_plausible"]

MAX_SEQ_LEAD_S = 5.0
"""How far [s] a sender's seq may run ahead of the receiver's clock in microseconds (clock
offsets between hosts, and the few messages a second every sender sends)."""

EPOCH_JUMP = 100_000
"""A seq this much above the previous one of a sender starts a new epoch (a restart)."""

_MAX_U63 = 2**63 - 1


def seq_origin(now_s: float) -> int:
    """The first seq of a process whose clock reads ``now_s`` [s] at its start."""
    return min(max(0, int(now_s * 1e6)), _MAX_U63)


def seq_plausible(seq: int, now_s: float) -> bool:
    """False for a seq no honest sender can have yet at ``now_s`` [s, receiver's clock]."""
    return seq <= (now_s + MAX_SEQ_LEAD_S) * 1e6


def new_epoch(previous: int, seq: int) -> bool:
    """True if ``seq`` belongs to a newer epoch than ``previous`` (its sender restarted)."""
    return seq - previous > EPOCH_JUMP
