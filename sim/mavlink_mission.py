"""The MAVLink mission protocol of an emulated PX4, for every mission type (mission, fence,
rally): upload (MISSION_COUNT, then MISSION_REQUEST_INT for each item, MISSION_ITEM_INT
received, MISSION_ACK sent), download (MISSION_REQUEST_LIST, MISSION_COUNT sent, requests
answered with items) and MISSION_CLEAR_ALL.

The items are kept per type in a :class:`MissionStore` the vehicle's links share; each link
runs its own :class:`MissionServer`. A fence upload is handed to the store's ``on_fence``,
which may refuse it (then MISSION_ACK says MAV_MISSION_INVALID and the old fence stays).
An upload whose next item does not come is asked for again every ``retry_s``, and abandoned
(MAV_MISSION_OPERATION_CANCELLED) after ``retries`` such requests. A MISSION_ITEM whose
latitude or longitude is not finite or does not fit MISSION_ITEM_INT's int32 degrees E7 ends
the upload it belongs to with MAV_MISSION_INVALID_PARAM5_X / _PARAM6_Y, as PX4 ends one on an
invalid item; outside an upload it is ignored. Either way it is counted in the emulator's
:class:`~protocol.codec.DropCounter` (reason ``invalid``); a fence upload the store refuses
counts as ``refused``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeAlias

from pymavlink.dialects.v20 import common as mav

from protocol.codec import DropCounter
from sim.mavlink_link import MavlinkLink

__all__ = ["MissionServer", "MissionStore"]


Item: TypeAlias = mav.MAVLink_mission_item_int_message
FenceLoader = Callable[[list[Item]], str | None]
"""Install these fence items; None, or why they make no fence."""

_MAX_ITEMS = 500
_INT32 = 2**31


@dataclass
class MissionStore:
    """The items of each mission type; ``on_fence`` installs an uploaded fence."""

    on_fence: FenceLoader
    items: dict[int, list[Item]] = field(default_factory=dict)

    def get(self, mission_type: int) -> list[Item]:
        return self.items.get(mission_type, [])

    def put(self, mission_type: int, items: list[Item]) -> str | None:
        """Store ``items``; for a fence, only if ``on_fence`` takes them (else its reason)."""
        if mission_type == mav.MAV_MISSION_TYPE_FENCE:
            reason = self.on_fence(items)
            if reason is not None:
                return reason
        self.items[mission_type] = items
        return None


@dataclass
class _Upload:
    mission_type: int
    count: int
    partner: tuple[int, int]
    items: list[Item] = field(default_factory=list)
    asked_at: float = 0.0
    asks: int = 0


class MissionServer:
    """The mission protocol over ``link`` for ``store``; refused items are counted in
    ``drops``."""

    def __init__(self, link: MavlinkLink, store: MissionStore, drops: DropCounter,
                 retry_s: float = 0.5, retries: int = 5) -> None:
        self._link = link
        self._drops = drops
        self._mav = link.mav
        self._store = store
        self._retry_s = retry_s
        self._retries = retries
        self._upload: _Upload | None = None

    def handlers(self) -> dict[str, Callable[[mav.MAVLink_message, float], None]]:
        """Message type -> what to do with it (received at a time [s])."""
        return {
            "MISSION_COUNT": self._count,
            "MISSION_ITEM_INT": self._item_int,
            "MISSION_ITEM": self._item_float,
            "MISSION_REQUEST_LIST": lambda msg, _now: self._send_count(msg),
            "MISSION_REQUEST_INT": lambda msg, _now: self._send_item(msg, as_int=True),
            "MISSION_REQUEST": lambda msg, _now: self._send_item(msg, as_int=False),
            "MISSION_CLEAR_ALL": lambda msg, _now: self._clear(msg),
            "MISSION_ACK": lambda _msg, _now: None,  # a download's end: nothing to do
        }

    # ----------------------------------------------------------------- upload

    def _count(self, msg: mav.MAVLink_message, now: float) -> None:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if not 0 <= msg.count <= _MAX_ITEMS:
            self._ack(partner, msg.mission_type, mav.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self._finish(_Upload(msg.mission_type, 0, partner))
            return
        self._upload = _Upload(msg.mission_type, msg.count, partner)
        self._request_next(now)

    def _item_float(self, msg: mav.MAVLink_message, now: float) -> None:
        """MISSION_ITEM (degrees as floats) taken as the MISSION_ITEM_INT it stands for."""
        x, y = _degrees_e7(msg.x), _degrees_e7(msg.y)
        if x is None or y is None:
            result = (mav.MAV_MISSION_INVALID_PARAM5_X if x is None
                      else mav.MAV_MISSION_INVALID_PARAM6_Y)
            self._refuse_item(msg, result, f"x {msg.x}, y {msg.y} are no degrees")
            return
        self._item_int(self._mav.mission_item_int_encode(
            msg.target_system, msg.target_component, msg.seq, msg.frame, msg.command,
            msg.current, msg.autocontinue, msg.param1, msg.param2, msg.param3, msg.param4,
            x, y, msg.z, msg.mission_type), now)

    def _refuse_item(self, msg: mav.MAVLink_message, result: int, why: str) -> None:
        """Drop an invalid item; the upload waiting for it ends with ``result``."""
        self._drops.drop("invalid", f"mission item {msg.seq}: {why}")
        up = self._upload
        if up is not None and msg.mission_type == up.mission_type and msg.seq == len(up.items):
            self._upload = None
            self._ack(up.partner, up.mission_type, result)

    def _item_int(self, msg: mav.MAVLink_message, now: float) -> None:
        up = self._upload
        if up is None or msg.mission_type != up.mission_type:
            return
        if msg.seq != len(up.items):
            return  # a repeat or out of order: the next request asks again
        up.items.append(msg)
        if len(up.items) == up.count:
            self._finish(up)
        else:
            up.asks = 0
            self._request_next(now)

    def _finish(self, up: _Upload) -> None:
        self._upload = None
        reason = self._store.put(up.mission_type, up.items)
        if reason is not None:
            self._drops.drop("refused", f"fence upload refused: {reason}")
        self._ack(up.partner, up.mission_type,
                  mav.MAV_MISSION_ACCEPTED if reason is None else mav.MAV_MISSION_INVALID)

    def _request_next(self, now: float) -> None:
        up = self._upload
        assert up is not None
        up.asked_at = now
        up.asks += 1
        self._link.send(self._mav.mission_request_int_encode(
            *up.partner, len(up.items), up.mission_type))

    def poll(self, now: float) -> None:
        """Ask again for an item that did not come; give up after ``retries``."""
        up = self._upload
        if up is None or now - up.asked_at < self._retry_s:
            return
        if up.asks >= self._retries:
            self._upload = None
            self._ack(up.partner, up.mission_type, mav.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._request_next(now)

    # ----------------------------------------------------------------- download, clear

    def _send_count(self, msg: mav.MAVLink_message) -> None:
        items = self._store.get(msg.mission_type)
        self._link.send(self._mav.mission_count_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), len(items), msg.mission_type))

    def _send_item(self, msg: mav.MAVLink_message, as_int: bool) -> None:
        items = self._store.get(msg.mission_type)
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        if not 0 <= msg.seq < len(items):
            self._ack(to, msg.mission_type, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[msg.seq]
        common = (it.frame, it.command, 0, it.autocontinue, it.param1, it.param2, it.param3,
                  it.param4)
        if as_int:
            out = self._mav.mission_item_int_encode(*to, msg.seq, *common, it.x, it.y, it.z,
                                                    msg.mission_type)
        else:
            out = self._mav.mission_item_encode(*to, msg.seq, *common, it.x * 1e-7,
                                                it.y * 1e-7, it.z, msg.mission_type)
        self._link.send(out)

    def _clear(self, msg: mav.MAVLink_message) -> None:
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        types = ((mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE,
                  mav.MAV_MISSION_TYPE_RALLY) if msg.mission_type == mav.MAV_MISSION_TYPE_ALL
                 else (msg.mission_type,))
        for t in types:
            self._store.put(t, [])
        self._ack(to, msg.mission_type, mav.MAV_MISSION_ACCEPTED)

    def _ack(self, to: tuple[int, int], mission_type: int, result: int) -> None:
        self._link.send(self._mav.mission_ack_encode(*to, result, mission_type))


def _degrees_e7(degrees: float) -> int | None:
    """``degrees`` as MISSION_ITEM_INT's int32 degrees E7, or None when it is none."""
    if not math.isfinite(degrees):
        return None
    e7 = round(degrees * 1e7)
    return e7 if -_INT32 <= e7 < _INT32 else None
