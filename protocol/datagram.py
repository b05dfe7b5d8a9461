"""The plan datagram path: plans as single UDP datagrams beside the zenoh session.

Zenoh carries plans over one reliable link per client (TCP or QUIC). On a very lossy radio
that link stalls for seconds in its retransmission backoff and then its session closes, so
every plan behind the stalled one is late or lost (docs/faults.md, finding 3). A plan is a
few hundred bytes and only the newest one matters, so it needs no retransmission: this path
sends each plan as ``copies`` independent datagrams to a relay, which sends every datagram
on to every other client it has heard from. Whatever arrives is validated exactly like a
zenoh sample (same key, same codec, same sender check) and goes through the neighbour
table, which orders by sequence number: duplicates and late copies are dropped there, and a
plan that comes both ways counts once.

Wire format of a datagram (at most :data:`MAX_DATAGRAM` bytes)::

    b"SWD4" | counter (8 bytes, big-endian) | member length (1 byte)
            | member (UTF-8: the sender's user name)
            | key length (1 byte, 0..255) | key (UTF-8) | payload (the codec's bytes)
            | tag (32 bytes: HMAC-SHA256 of a direction byte and everything before it)

The counter is the sender's wall clock in microseconds at the send, and more than the
previous one of that sender (:class:`DatagramLink`): it rises across restarts too.

A datagram with an empty key is a *hello*: it only registers its sender with the relay
(clients that have published nothing yet still receive).

Every member has a key of its own (:mod:`protocol.plan_keys`), derived from the relay's. A
member tags what it sends with its key (direction :data:`UP`). The relay
(:class:`PlanRelay`, run by ``swarm router --plan-relay HOST:PORT`` or ``swarm relay``)
derives the sender's key from the member name and checks the tag, and it passes a datagram
on only when its key is the sender's own: ``agent-<id>`` may send on
``agent/<id>/{plan,telemetry}``, any other member hellos only. It keeps the address and the
member name of every client heard within ``ttl_s`` and sends each datagram on to every
other client, tagged for that receiver with the receiver's key (direction :data:`DOWN`).
A :class:`DatagramLink` passes on only datagrams tagged for it so, which no other member
can make. What fails is dropped and counted: by the relay (:attr:`RelayStats.unverified`,
:attr:`RelayStats.foreign`; the sender is not registered either) and by every link
(:attr:`DatagramLink.unverified`). The receivers decode and check the payload as a zenoh
sample (its sender must be the id in its key).

A datagram is registered and passed on only while it is *fresh*: its counter above every
counter the relay has seen from that member, or equal to the latest one and from the
address that sent it (the sender's copies). Anything else is a replay, counted as
:attr:`RelayStats.replayed`: a datagram captured on the air and sent again, from any
source address, registers no address and reaches nobody, so the relay cannot be made to
stream a swarm's plans to a victim's address. A replayed datagram sent straight to a link
is a copy of an old plan, which the neighbour table's sequence order drops.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from protocol import keys
from protocol.auth import agent_user
from protocol.errors import ConfigError, ProtocolError
from protocol.plan_keys import load_member_key, load_relay_key, member_key

__all__ = [
    "DOWN",
    "MAGIC",
    "MAX_DATAGRAM",
    "RESOLVE_EVERY_S",
    "UP",
    "DatagramLink",
    "Frame",
    "PlanRelay",
    "RelayStats",
    "may_send",
    "pack",
    "parse_hostport",
    "relay_address",
    "retag",
    "unpack",
    "verify",
]

log = logging.getLogger(__name__)

MAGIC = b"SWD4"
UP = b"\x01"  # the direction of a member's datagram to the relay, in its tag
DOWN = b"\x02"  # the direction of the relay's datagram to a member
_RELAYED = frozenset(("plan", "telemetry"))  # the agent topics the path carries
MAX_DATAGRAM = 8192  # a plan is ~0.3 kB; anything larger is not one of ours [bytes]
TAG_BYTES = hashlib.sha256().digest_size
RESOLVE_EVERY_S = 5.0  # a DatagramLink looks its relay's host name up again this often [s]
_COUNTER = 8  # bytes of the counter after the magic
_HEAD = len(MAGIC) + _COUNTER + 1
_MAX_COUNTER = 2**63 - 1


def parse_hostport(text: str) -> tuple[str, int]:
    """``"10.0.0.1:7447"`` -> ``("10.0.0.1", 7447)``; ``"[::1]:80"`` works too.

    :raises ValueError: no port or a port outside 0..65535.
    """
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def relay_address(text: str | None, flag: str = "--plan-relay") -> tuple[str, int] | None:
    """The ``HOST:PORT`` of a ``--plan-relay`` flag (None: not given).

    :raises ConfigError: not ``HOST:PORT`` (the message names ``flag``).
    """
    if text is None:
        return None
    try:
        return parse_hostport(text)
    except ValueError as exc:
        raise ConfigError(f"{flag}: {exc}") from None


def pack(member: str, key: str, payload: bytes, secret: bytes, counter: int) -> bytes:
    """One datagram from ``member`` for ``payload`` on ``key`` (``key=""``, no payload: a
    hello) numbered ``counter``, tagged with ``secret`` (the member's key) for the relay
    (:data:`UP`).

    :raises ValueError: member or key longer than 255 bytes, a counter outside
        0..2**63-1, or a datagram over :data:`MAX_DATAGRAM`.
    """
    m, k = member.encode(), key.encode()
    if len(m) > 255 or len(k) > 255:
        raise ValueError(f"datagram member {member[:40]!r} or key {key[:40]!r} over 255 bytes")
    if not 0 <= counter <= _MAX_COUNTER:
        raise ValueError(f"datagram counter {counter!r} outside 0..2**63-1")
    body = (MAGIC + counter.to_bytes(_COUNTER, "big") + bytes((len(m),)) + m
            + bytes((len(k),)) + k + payload)
    if len(body) + TAG_BYTES > MAX_DATAGRAM:
        raise ValueError(f"datagram of {len(body) + TAG_BYTES} bytes for {key!r} "
                         f"(max {MAX_DATAGRAM})")
    return body + _tag(secret, UP, body)


def _tag(secret: bytes, direction: bytes, body: bytes | memoryview) -> bytes:
    mac = hmac.new(secret, direction, hashlib.sha256)
    mac.update(body)  # the frame as it is, not a copy behind the direction byte
    return mac.digest()


def retag(data: bytes, secret: bytes) -> bytes:
    """``data`` (a verified datagram) tagged for its receiver with ``secret`` (the
    receiver's key, :data:`DOWN`): what the relay sends on."""
    body = data[:-TAG_BYTES]
    return body + _tag(secret, DOWN, body)


def verify(data: bytes, secret: bytes, direction: bytes) -> bool:
    """True if ``data`` ends in the tag ``secret`` makes of the rest in ``direction``
    (:data:`UP` or :data:`DOWN`; constant time)."""
    if not _HEAD + TAG_BYTES <= len(data) <= MAX_DATAGRAM:
        return False
    return hmac.compare_digest(_tag(secret, direction, memoryview(data)[:-TAG_BYTES]),
                               data[-TAG_BYTES:])


@dataclass(frozen=True)
class Frame:
    """What a datagram says: its sender's user name, its key ("" for a hello), its payload,
    and its counter (the sender's clock in microseconds, rising)."""

    member: str
    key: str
    payload: bytes
    counter: int


def _text(data: bytes, at: int, what: str) -> tuple[str, int]:
    """The length-prefixed UTF-8 field at ``at`` and the offset after it."""
    n = data[at]
    end = at + 1 + n
    if len(data) < end + TAG_BYTES:
        raise ProtocolError(f"datagram cut short: {what} of {n} bytes, "
                            f"{len(data) - at - 1 - TAG_BYTES} left")
    try:
        return data[at + 1:end].decode(), end
    except UnicodeDecodeError:
        raise ProtocolError(f"datagram {what} is not UTF-8") from None


def unpack(data: bytes) -> Frame:
    """The :class:`Frame` of a datagram. Reads the frame only: the tag is checked by
    :func:`verify` (:class:`DatagramLink` and :class:`PlanRelay` pass on nothing else).

    :raises ProtocolError: not one of ours (magic, lengths, encodings, a member name that
        is not an id, a key outside the swarm's).
    """
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError(f"datagram of {len(data)} bytes (max {MAX_DATAGRAM})")
    if len(data) < _HEAD + 1 + TAG_BYTES or data[:len(MAGIC)] != MAGIC:
        raise ProtocolError(f"datagram of {len(data)} bytes without the {MAGIC!r} header")
    counter = int.from_bytes(data[len(MAGIC):len(MAGIC) + _COUNTER], "big")
    if counter > _MAX_COUNTER:
        raise ProtocolError(f"datagram counter {counter} over 2**63-1")
    member, at = _text(data, len(MAGIC) + _COUNTER, "member")
    if not keys.is_valid_id(member):
        raise ProtocolError(f"datagram member {member[:60]!r} is not a user name")
    if len(data) < at + 1 + TAG_BYTES:
        raise ProtocolError("datagram cut short before its key")
    key, at = _text(data, at, "key")
    if key and not key.startswith("swarm/"):
        raise ProtocolError(f"datagram key {key[:60]!r} is not a swarm key")
    return Frame(member, key, data[at:-TAG_BYTES], counter)


def may_send(member: str, key: str) -> bool:
    """Whether ``member`` may send on ``key`` over the relay: a hello always; otherwise
    only an agent, on its own plan and telemetry keys."""
    if not key:
        return True
    try:
        parsed = keys.parse_key(key)
    except ProtocolError:
        return False
    return (parsed.kind == "agent" and parsed.topic in _RELAYED
            and parsed.agent_id is not None and member == agent_user(parsed.agent_id))


@dataclass
class RelayStats:
    """Counters of a :class:`PlanRelay`."""

    received: int = 0
    forwarded: int = 0  # datagrams sent on (one per receiving client)
    hellos: int = 0
    dropped: int = 0  # not passed on (the unverified and foreign ones included)
    unverified: int = 0  # tag missing or wrong: not from the member it names
    replayed: int = 0  # tagged by its member, but not fresh (module docstring)
    foreign: int = 0  # tagged by its member, but on a key not that member's own
    send_errors: int = 0
    clients: int = 0  # clients heard within the ttl, at the last datagram


@dataclass
class _Member:
    """What the relay knows of a member: its key, and its latest counter and the address
    that sent it."""

    key: bytes
    counter: int = -1
    addr: tuple[str, int] | None = None

    def fresh(self, counter: int, addr: tuple[str, int]) -> bool:
        """Whether a datagram numbered ``counter`` from ``addr`` is fresh: above the latest
        (which it becomes), or the latest again from its own address (a copy)."""
        if counter > self.counter:
            self.counter, self.addr = counter, addr
            return True
        return counter == self.counter and addr == self.addr


class PlanRelay:
    """Fan-out of plan datagrams to every client heard within ``ttl_s`` [s].

    :param listen: ``(host, port)``; port 0 picks a free one (see :attr:`address`).
    :param ttl_s: a client silent this long gets nothing more until it sends again.
    :param max_clients: clients remembered at most (the least recently heard are forgotten).
    :param clock: monotonic clock [s], injectable for tests.
    :param secret: the swarm's relay key; ``None``:
        :func:`protocol.plan_keys.load_relay_key` (``$SWARM_PLAN_KEY_FILE``).
    :raises ConfigError: no relay key.
    """

    def __init__(self, listen: tuple[str, int], ttl_s: float = 5.0, max_clients: int = 1024,
                 clock: Callable[[], float] = time.monotonic,
                 secret: bytes | None = None) -> None:
        if not ttl_s > 0 or max_clients < 1:
            raise ValueError(f"ttl_s {ttl_s!r} must be > 0 and max_clients {max_clients!r} >= 1")
        self._secret = load_relay_key() if secret is None else secret
        self._members: dict[str, _Member] = {}  # by member name (verified ones only)
        self.ttl_s = float(ttl_s)
        self.max_clients = int(max_clients)
        self.clock = clock
        self.stats = RelayStats()
        # address -> (when heard [s], its member's key)
        self._clients: dict[tuple[str, int], tuple[float, bytes]] = {}
        self._sock = socket.socket(socket.AF_INET6 if ":" in listen[0] else socket.AF_INET,
                                   socket.SOCK_DGRAM)
        try:
            self._sock.bind(listen)
        except OSError as exc:
            self._sock.close()
            raise OSError(f"plan relay: cannot listen on {listen[0]}:{listen[1]}: {exc}") from None
        self._sock.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def _member(self, member: str, key: bytes) -> _Member:
        """A verified member's state (bounded: a swarm has far fewer members than that;
        unverified names are never kept, so they cannot push the members' state out)."""
        known = self._members.get(member)
        if known is None:
            if len(self._members) >= 4 * self.max_clients:
                self._members.clear()
            known = self._members[member] = _Member(key)
        return known

    def _admit(self, data: bytes, addr: tuple[str, int]) -> tuple[str, bytes] | None:
        """``(key, sender's member key)`` of a datagram to pass on or register, else None
        (counted)."""
        try:
            frame = unpack(data)
        except ProtocolError:
            self.stats.dropped += 1
            return None
        known = self._members.get(frame.member)
        secret = known.key if known is not None else member_key(self._secret, frame.member)
        if not verify(data, secret, UP):
            self.stats.dropped += 1
            self.stats.unverified += 1
            return None
        if not self._member(frame.member, secret).fresh(frame.counter, addr):
            self.stats.dropped += 1
            self.stats.replayed += 1
            return None
        if not may_send(frame.member, frame.key):
            self.stats.dropped += 1
            self.stats.foreign += 1
            return None
        return frame.key, secret

    def handle(self, data: bytes, addr: tuple[str, int]) -> None:
        """One received datagram from ``addr``: register it, forward it (exposed for tests)."""
        self.stats.received += 1
        admitted = self._admit(data, addr)
        if admitted is None:
            return
        key, secret = admitted
        now = self.clock()
        clients = self._clients
        clients.pop(addr, None)
        clients[addr] = (now, secret)  # dict order: least recently heard first
        while len(clients) > self.max_clients:
            del clients[next(iter(clients))]
        if not key:
            self.stats.hellos += 1
            return
        horizon = now - self.ttl_s
        stale = [a for a, (t, _) in clients.items() if t < horizon]
        for a in stale:
            del clients[a]
        self.stats.clients = len(clients)
        for a, (_, receiver) in clients.items():
            if a == addr:
                continue
            try:
                self._sock.sendto(retag(data, receiver), a)
                self.stats.forwarded += 1
            except OSError:  # unreachable client, full buffer: a datagram is lost, as on air
                self.stats.send_errors += 1

    def serve_once(self, timeout_s: float = 0.2) -> int:
        """Handle every datagram that arrives within ``timeout_s``; returns how many."""
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        n = 0
        for _ in range(4096 if ready else 0):  # bounded: a flood cannot starve the stop flag
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP errors of earlier sends surface here on some stacks
                continue
            self.handle(data, addr[:2])
            n += 1
        return n

    def start(self) -> PlanRelay:
        """Serve on a daemon thread until :meth:`close`."""
        def loop() -> None:
            while not self._stop.is_set():
                self.serve_once(0.2)

        self._thread = threading.Thread(target=loop, name="plan-relay", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> PlanRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class DatagramLink:
    """A client of a :class:`PlanRelay`: send datagrams, drain what arrived (non-blocking).

    :param relay: ``(host, port)`` of the relay; a host name (``relay`` in a compose
        network) is looked up at start and again every :data:`RESOLVE_EVERY_S` at most, so
        no datagram waits for a name lookup and a relay that moves is followed.
    :param copies: datagrams sent per message (independent losses: with a delivery
        probability p per datagram, ``1 - (1 - p) ** copies`` per message).
    :param hello_every_s: a hello goes out from :meth:`drain` if nothing was sent this long.
    :param member: ``(user name, its key)``: what tags what it sends, and must have tagged
        (through the relay) what it passes on; ``None``:
        :func:`protocol.plan_keys.load_member_key` (``$SWARM_PLAN_KEY_FILE``).
    :raises ConfigError: no member key.
    """

    def __init__(self, relay: tuple[str, int], copies: int = 2, hello_every_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 member: tuple[str, bytes] | None = None) -> None:
        if not 1 <= copies <= 8:
            raise ValueError(f"copies {copies!r} must be in 1..8")
        self.member, self._secret = load_member_key() if member is None else member
        self.relay = relay
        self.copies = int(copies)
        self.hello_every_s = float(hello_every_s)
        self.clock = clock
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.unverified = 0  # datagrams dropped: not tagged for this member by the relay
        self._last_send = -1e18
        self._sock = socket.socket(socket.AF_INET6 if ":" in relay[0] else socket.AF_INET,
                                   socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._counter = -1  # the last datagram's counter
        self._target: tuple[str, int] | None = None  # the relay's numeric address
        self._resolved_at = -1e18
        self._resolve()

    def _resolve(self) -> None:
        """Look the relay's host up (its address stays the last one found when it cannot
        be resolved; before the first one, sends fail and are counted)."""
        self._resolved_at = self.clock()
        try:
            info = socket.getaddrinfo(self.relay[0], self.relay[1], self._sock.family,
                                      socket.SOCK_DGRAM)
            self._target = (str(info[0][4][0]), int(info[0][4][1]))
        except (OSError, IndexError):  # no such name (yet)
            pass

    def _sendto(self, data: bytes) -> None:
        if self.clock() - self._resolved_at >= RESOLVE_EVERY_S:
            self._resolve()
        try:
            if self._target is None:
                raise OSError(f"relay host {self.relay[0]!r} not resolved")
            self._sock.sendto(data, self._target)
            self.sent += 1
        except OSError:  # no route yet, full buffer: lost like on air
            self.send_errors += 1
        self._last_send = self.clock()

    def _pack(self, key: str, payload: bytes) -> bytes:
        """A datagram numbered by the wall clock [us], above the previous one."""
        self._counter = max(self._counter + 1, time.time_ns() // 1000)
        return pack(self.member, key, payload, self._secret, self._counter)

    def send(self, key: str, payload: bytes) -> None:
        """``copies`` datagrams of ``payload`` on ``key`` (never raises for the network)."""
        data = self._pack(key, payload)
        for _ in range(self.copies):
            self._sendto(data)

    def hello(self) -> None:
        self._sendto(self._pack("", b""))

    def drain(self, limit: int = 4096) -> list[bytes]:
        """Every datagram waiting (at most ``limit``) that the relay tagged for this member,
        raw; the others are dropped and counted (:attr:`unverified`). Sends a hello when
        due."""
        if self.clock() - self._last_send >= self.hello_every_s:
            self.hello()
        out: list[bytes] = []
        for _ in range(limit):
            try:
                data = self._sock.recv(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # an ICMP error of an earlier send: nothing to read there
                continue
            if verify(data, self._secret, DOWN):
                out.append(data)
            else:
                self.unverified += 1
        self.received += len(out)
        return out

    def close(self) -> None:
        self._sock.close()
