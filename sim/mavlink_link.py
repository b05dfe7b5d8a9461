"""The emulated autopilot's MAVLink 2 link: one UDP socket, sending first.

The socket is bound to an ephemeral port on ``host`` and sends to ``host:port``, i.e.
pymavlink's ``udpout:<host>:<port>``; the ground station listens there and answers to the
address our packets came from (PX4 SITL's direction). Several vehicles' links may share one
socket, a :class:`Radio`: like vehicles on one telemetry radio, a ground station then sees
one peer, and every vehicle hears everything it sends (each keeps what is addressed to it). Messages are built and parsed with
pymavlink's v2.0 ``common`` dialect objects directly, so the link neither depends on nor
changes pymavlink's process-wide ``MAVLINK20`` setting.
"""

from __future__ import annotations

import socket
from collections import deque
from collections.abc import Iterator

from pymavlink.dialects.v20 import common as mav

__all__ = ["MavlinkLink", "Radio"]


class Radio:
    """A UDP socket bound to an ephemeral port on ``host``, sending to ``host:port``, shared
    by the links :meth:`attach` ed to it: each datagram received goes to every one of them."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.dest = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._inboxes: list[deque[bytes]] = []

    def attach(self) -> deque[bytes]:
        """A new listener's inbox: every datagram received from now on."""
        inbox: deque[bytes] = deque(maxlen=1000)
        self._inboxes.append(inbox)
        return inbox

    def detach(self, inbox: deque[bytes]) -> None:
        """Stop filling ``inbox``; the socket closes with the last listener."""
        if inbox in self._inboxes:
            self._inboxes.remove(inbox)
        if not self._inboxes:
            self._sock.close()

    def pump(self) -> None:
        """Read every datagram waiting into every inbox."""
        while True:
            try:
                data = self._sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable before the ground station listens
                return
            for inbox in self._inboxes:
                inbox.append(data)

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.dest)
        except OSError:
            pass  # nobody listening yet: UDP, like a radio


class MavlinkLink:
    """MAVLink 2 as system ``sysid``, component autopilot, over UDP towards ``host:port``.

    Over a socket of its own, or over ``radio`` shared with other vehicles' links.
    :attr:`mav` builds the messages to :meth:`send`. While the link is down (:meth:`drop`)
    nothing is sent and everything received is dropped, like a radio out of range.
    """

    def __init__(self, sysid: int, port: int, host: str = "127.0.0.1",
                 radio: Radio | None = None) -> None:
        self._radio = Radio(port, host) if radio is None else radio
        self._inbox = self._radio.attach()
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True  # MAVSDK sends messages outside the common dialect
        self.up = True

    def receive(self) -> Iterator[mav.MAVLink_message]:
        """Every message received since the last call, in order; none while down."""
        self._radio.pump()
        while self._inbox:
            data = self._inbox.popleft()
            if self.up:
                yield from self.mav.parse_buffer(data) or []

    def send(self, msg: mav.MAVLink_message) -> None:
        """Send ``msg`` (nothing while down, nothing raised when nobody listens)."""
        if not self.up:
            return
        self._radio.send(msg.pack(self.mav))

    def drop(self) -> None:
        """Lose the link: from now on nothing is sent and everything received is dropped."""
        self.up = False

    def restore(self) -> None:
        """Bring the link back after :meth:`drop`."""
        self.up = True

    def close(self) -> None:
        self._radio.detach(self._inbox)
