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

    b"SWD2" | key length (1 byte, 0..255) | key (UTF-8) | payload (the codec's bytes)
            | tag (32 bytes: HMAC-SHA256 of everything before it, with the swarm's plan key)

A datagram with an empty key is a *hello*: it only registers its sender with the relay
(clients that have published nothing yet still receive).

The relay (:class:`PlanRelay`, run by ``swarm router --plan-relay HOST:PORT``) keeps the
address of every client heard within ``ttl_s`` and forwards each valid non-hello datagram
to all of them but its sender. It checks the frame (magic, lengths, a ``swarm/`` key) and
the tag, never decodes: receivers validate. A datagram whose tag does not verify is dropped
and counted, by the relay (:attr:`RelayStats.unverified`; its sender is not registered
either) and by every :class:`DatagramLink` (:attr:`DatagramLink.unverified`), so only
holders of the plan key (:mod:`protocol.auth`: ``SWARM_PLAN_KEY_FILE``) can send on this
path or be sent to. The key is one per swarm: it proves a datagram comes from the swarm,
and the receivers' codec checks that its sender is the id in its key; which member may
publish which id is enforced on the zenoh side (its ACL), not here: a member holding the key
can send in another's name, and a higher seq outranks that member's own plans until it
restarts (:mod:`protocol.sequence`). A replayed datagram is a copy of an old plan, which the
neighbour table's sequence order drops.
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

from protocol.auth import load_plan_key
from protocol.errors import ConfigError, ProtocolError

__all__ = [
    "MAGIC",
    "MAX_DATAGRAM",
    "RESOLVE_EVERY_S",
    "DatagramLink",
    "PlanRelay",
    "RelayStats",
    "pack",
    "parse_hostport",
    "relay_address",
    "unpack",
    "verify",
]

log = logging.getLogger(__name__)

MAGIC = b"SWD2"
MAX_DATAGRAM = 8192  # a plan is ~0.3 kB; anything larger is not one of ours [bytes]
TAG_BYTES = hashlib.sha256().digest_size
RESOLVE_EVERY_S = 5.0  # a DatagramLink looks its relay's host name up again this often [s]
_HEAD = len(MAGIC) + 1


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


def pack(key: str, payload: bytes, secret: bytes) -> bytes:
    """One datagram for ``payload`` on ``key`` (``key=""``, no payload: a hello), tagged
    with ``secret`` (the swarm's plan key).

    :raises ValueError: key longer than 255 bytes or datagram over :data:`MAX_DATAGRAM`.
    """
    k = key.encode()
    if len(k) > 255:
        raise ValueError(f"datagram key {key[:40]!r}... is {len(k)} bytes (max 255)")
    body = MAGIC + bytes((len(k),)) + k + payload
    if len(body) + TAG_BYTES > MAX_DATAGRAM:
        raise ValueError(f"datagram of {len(body) + TAG_BYTES} bytes for {key!r} "
                         f"(max {MAX_DATAGRAM})")
    return body + hmac.digest(secret, body, "sha256")


def verify(data: bytes, secret: bytes) -> bool:
    """True if ``data`` ends in the tag ``secret`` makes of the rest (constant time)."""
    if not _HEAD + TAG_BYTES <= len(data) <= MAX_DATAGRAM:
        return False
    body = memoryview(data)[:-TAG_BYTES]
    return hmac.compare_digest(hmac.digest(secret, body, "sha256"), data[-TAG_BYTES:])


def unpack(data: bytes) -> tuple[str, bytes]:
    """``(key, payload)`` of a datagram; ``("", b"")`` for a hello. Reads the frame only:
    the tag is checked by :func:`verify` (:class:`DatagramLink` and :class:`PlanRelay`
    pass on nothing else).

    :raises ProtocolError: not one of ours (magic, lengths, key encoding).
    """
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError(f"datagram of {len(data)} bytes (max {MAX_DATAGRAM})")
    if len(data) < _HEAD + TAG_BYTES or data[:len(MAGIC)] != MAGIC:
        raise ProtocolError(f"datagram of {len(data)} bytes without the {MAGIC!r} header")
    n = data[len(MAGIC)]
    if len(data) < _HEAD + n + TAG_BYTES:
        raise ProtocolError(f"datagram cut short: key of {n} bytes, "
                            f"{len(data) - _HEAD - TAG_BYTES} left")
    try:
        key = data[_HEAD:_HEAD + n].decode()
    except UnicodeDecodeError:
        raise ProtocolError("datagram key is not UTF-8") from None
    if key and not key.startswith("swarm/"):
        raise ProtocolError(f"datagram key {key[:60]!r} is not a swarm key")
    return key, data[_HEAD + n:-TAG_BYTES]


@dataclass
class RelayStats:
    """Counters of a :class:`PlanRelay`."""

    received: int = 0
    forwarded: int = 0  # datagrams sent on (one per receiving client)
    hellos: int = 0
    dropped: int = 0  # not a datagram of ours (unverified ones included)
    unverified: int = 0  # tag missing or wrong: not from a holder of the plan key
    send_errors: int = 0
    clients: int = 0  # clients heard within the ttl, at the last datagram


class PlanRelay:
    """Fan-out of plan datagrams to every client heard within ``ttl_s`` [s].

    :param listen: ``(host, port)``; port 0 picks a free one (see :attr:`address`).
    :param ttl_s: a client silent this long gets nothing more until it sends again.
    :param max_clients: clients remembered at most (the least recently heard are forgotten).
    :param clock: monotonic clock [s], injectable for tests.
    :param secret: the swarm's plan key; ``None``: :func:`protocol.auth.load_plan_key`
        (``$SWARM_PLAN_KEY_FILE``).
    :raises ConfigError: no plan key.
    """

    def __init__(self, listen: tuple[str, int], ttl_s: float = 5.0, max_clients: int = 1024,
                 clock: Callable[[], float] = time.monotonic,
                 secret: bytes | None = None) -> None:
        if not ttl_s > 0 or max_clients < 1:
            raise ValueError(f"ttl_s {ttl_s!r} must be > 0 and max_clients {max_clients!r} >= 1")
        self._secret = load_plan_key() if secret is None else secret
        self.ttl_s = float(ttl_s)
        self.max_clients = int(max_clients)
        self.clock = clock
        self.stats = RelayStats()
        self._clients: dict[tuple[str, int], float] = {}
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

    def handle(self, data: bytes, addr: tuple[str, int]) -> None:
        """One received datagram from ``addr``: register it, forward it (exposed for tests)."""
        self.stats.received += 1
        try:
            key, _ = unpack(data)
        except ProtocolError:
            self.stats.dropped += 1
            return
        if not verify(data, self._secret):
            self.stats.dropped += 1
            self.stats.unverified += 1
            return
        now = self.clock()
        clients = self._clients
        clients.pop(addr, None)
        clients[addr] = now  # dict order: least recently heard first
        while len(clients) > self.max_clients:
            del clients[next(iter(clients))]
        if not key:
            self.stats.hellos += 1
            return
        horizon = now - self.ttl_s
        stale = [a for a, t in clients.items() if t < horizon]
        for a in stale:
            del clients[a]
        self.stats.clients = len(clients)
        for a in clients:
            if a == addr:
                continue
            try:
                self._sock.sendto(data, a)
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
    :param secret: the swarm's plan key, which tags what it sends and must have tagged what
        it passes on; ``None``: :func:`protocol.auth.load_plan_key` (``$SWARM_PLAN_KEY_FILE``).
    :raises ConfigError: no plan key.
    """

    def __init__(self, relay: tuple[str, int], copies: int = 2, hello_every_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 secret: bytes | None = None) -> None:
        if not 1 <= copies <= 8:
            raise ValueError(f"copies {copies!r} must be in 1..8")
        self._secret = load_plan_key() if secret is None else secret
        self.relay = relay
        self.copies = int(copies)
        self.hello_every_s = float(hello_every_s)
        self.clock = clock
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.unverified = 0  # datagrams dropped because their tag did not verify
        self._last_send = -1e18
        self._sock = socket.socket(socket.AF_INET6 if ":" in relay[0] else socket.AF_INET,
                                   socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._hello = pack("", b"", self._secret)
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

    def send(self, key: str, payload: bytes) -> None:
        """``copies`` datagrams of ``payload`` on ``key`` (never raises for the network)."""
        data = pack(key, payload, self._secret)
        for _ in range(self.copies):
            self._sendto(data)

    def hello(self) -> None:
        self._sendto(self._hello)

    def drain(self, limit: int = 4096) -> list[bytes]:
        """Every datagram waiting (at most ``limit``) whose tag verifies, raw; the others
        are dropped and counted (:attr:`unverified`). Sends a hello when due."""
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
            if verify(data, self._secret):
                out.append(data)
            else:
                self.unverified += 1
        self.received += len(out)
        return out

    def close(self) -> None:
        self._sock.close()
