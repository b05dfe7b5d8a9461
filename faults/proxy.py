"""A userspace delaying TCP (and UDP) proxy (the test kernel has no netem).

Every chunk read from one side is written to the other side ``delay + jitter`` later, where
``jitter`` is drawn per chunk (uniform in ``[-j, +j]`` or normal with std ``j``). Within a
connection and direction nothing is ever reordered: a chunk's release time is
``max(previous release, arrival + max(0, delay + jitter))``. Both directions are delayed, so
a request/response round trip costs ``2 * delay``.

Buffers are bounded: each direction holds at most ``max_chunks`` chunks of at most
``chunk_size`` bytes; when full, the proxy stops reading, TCP's window closes and the sender
blocks (back-pressure, as on a slow link). The delay can be changed while running
(:meth:`DelayProxy.set_delay`; from outside via ``--control FILE`` + SIGHUP); a change
applies to chunks that arrive afterwards.

Command line (prints ``proxy listening on HOST:PORT -> HOST:PORT ...`` when ready, exits 0 on
SIGTERM/SIGINT)::

    python -m faults.proxy --listen 10.213.5.10:7448 --target 10.213.5.10:7447 \\
        --delay-ms 100 --jitter-ms 20 --seed 1 [--distribution normal] [--control FILE]

With ``--control FILE``, SIGHUP re-reads FILE, a JSON object with any of ``delay_ms``,
``jitter_ms``, ``distribution``, and the proxy prints ``proxy delay set delay_ms=...``.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import random
import signal
import socket
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

from protocol.datagram import MAX_DATAGRAM, parse_hostport

__all__ = ["DISTRIBUTIONS", "DelayProxy", "ProxyStats", "main", "next_release", "parse_hostport"]

DISTRIBUTIONS = ("uniform", "normal")


def next_release(prev_release: float, arrival: float, delay: float) -> float:
    """Release time of a chunk: never before the previous one, never before it arrived.

    :param prev_release: release time of the previous chunk of the same direction [s].
    :param arrival: when the chunk was read [s].
    :param delay: sampled delay for it [s] (negative values count as 0).
    """
    return max(prev_release, arrival + max(0.0, delay))


@dataclass
class ProxyStats:
    """Counters of a running proxy."""

    connections: int = 0
    active: int = 0
    bytes_up: int = 0  # client -> target
    bytes_down: int = 0  # target -> client
    chunks: int = 0
    datagrams_up: int = 0  # UDP, client -> udp target
    datagrams_down: int = 0
    datagrams_dropped: int = 0  # too many UDP flows, or a send that failed


class DelayProxy:
    """An asyncio TCP proxy that delays every chunk, order-preserving per connection.

    :param listen: ``(host, port)`` to listen on; port 0 picks a free one (see :attr:`port`).
    :param target: ``(host, port)`` to forward each connection to.
    :param delay_ms: constant one-way delay [ms], applied in both directions.
    :param jitter_ms: jitter [ms]: half-width (uniform) or std (normal).
    :param distribution: ``"uniform"`` or ``"normal"``.
    :param seed: seed of the jitter generator (``None``: random).
    :param chunk_size: largest chunk read at once [bytes].
    :param max_chunks: chunks buffered per direction before back-pressure.
    :param udp_target: ``(host, port)``: also forward UDP datagrams that arrive on the
        listen address (same port) there, each delayed like a chunk and never reordered
        within a client's flow and direction; replies go back to the client from the
        listen address. None: TCP only.
    """

    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        *,
        delay_ms: float = 0.0,
        jitter_ms: float = 0.0,
        distribution: str = "uniform",
        seed: int | None = None,
        chunk_size: int = 65536,
        max_chunks: int = 64,
        udp_target: tuple[str, int] | None = None,
        max_udp_flows: int = 256,
    ) -> None:
        self.listen = listen
        self.udp_target = udp_target
        self.max_udp_flows = max_udp_flows
        self._udp: socket.socket | None = None
        self._flows: dict[tuple[str, int], _UdpFlow] = {}
        self.target = target
        self._rng = random.Random(seed)
        self.delay_ms = 0.0
        self.jitter_ms = 0.0
        self.distribution = "uniform"
        self.set_delay(delay_ms, jitter_ms, distribution)
        if chunk_size < 1 or max_chunks < 1:
            raise ValueError("chunk_size and max_chunks must be >= 1")
        self.chunk_size = chunk_size
        self.max_chunks = max_chunks
        self.stats = ProxyStats()
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    # -- configuration ------------------------------------------------------

    def set_delay(
        self,
        delay_ms: float,
        jitter_ms: float | None = None,
        distribution: str | None = None,
    ) -> None:
        """Change delay (and optionally jitter/distribution) for chunks arriving from now on.

        :raises ValueError: negative values or an unknown distribution.
        """
        jitter = self.jitter_ms if jitter_ms is None else jitter_ms
        dist = self.distribution if distribution is None else distribution
        if not 0 <= delay_ms <= 60_000 or not 0 <= jitter <= 60_000:
            raise ValueError(f"delay_ms {delay_ms!r} / jitter_ms {jitter!r} outside 0..60000")
        if dist not in DISTRIBUTIONS:
            raise ValueError(f"distribution {dist!r}: expected one of {', '.join(DISTRIBUTIONS)}")
        self.delay_ms, self.jitter_ms, self.distribution = float(delay_ms), float(jitter), dist

    def sample_delay_s(self) -> float:
        """One delay draw [s] (may be below 0 before :func:`next_release` clips it)."""
        j = self.jitter_ms
        if j <= 0:
            extra = 0.0
        elif self.distribution == "uniform":
            extra = self._rng.uniform(-j, j)
        else:
            extra = self._rng.gauss(0.0, j)
        return (self.delay_ms + extra) / 1000.0

    # -- lifecycle ------------------------------------------------------------

    @property
    def port(self) -> int:
        """The port actually listened on (after :meth:`start`)."""
        if self._server is None or not self._server.sockets:
            raise RuntimeError("proxy not started")
        return int(self._server.sockets[0].getsockname()[1])

    async def start(self) -> None:
        self._server = await asyncio.start_server(
            self._on_client, self.listen[0], self.listen[1], reuse_address=True
        )
        if self.udp_target is not None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((self.listen[0], self.port))
            except OSError:
                sock.close()
                raise
            sock.setblocking(False)
            self._udp = sock
            asyncio.get_running_loop().add_reader(sock.fileno(), self._udp_from_clients)

    async def close(self) -> None:
        """Stop listening, abort every connection, wait for their tasks."""
        loop = asyncio.get_running_loop()
        for flow in self._flows.values():
            loop.remove_reader(flow.sock.fileno())
            flow.sock.close()
        self._flows.clear()
        if self._udp is not None:
            loop.remove_reader(self._udp.fileno())
            self._udp.close()
            self._udp = None
        if self._server is not None:
            self._server.close()
        tasks = list(self._tasks)
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None

    async def __aenter__(self) -> DelayProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- UDP ------------------------------------------------------------------

    def _udp_from_clients(self) -> None:
        sock, loop = self._udp, asyncio.get_running_loop()
        if sock is None or self.udp_target is None:
            return
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            flow = self._flows.get(addr[:2])
            if flow is None:
                if len(self._flows) >= self.max_udp_flows:
                    self.stats.datagrams_dropped += 1
                    continue
                up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                up.setblocking(False)
                up.connect(self.udp_target)
                flow = self._flows[addr[:2]] = _UdpFlow(up)
                loop.add_reader(up.fileno(), self._udp_from_target, addr[:2])
            flow.prev_up = next_release(flow.prev_up, loop.time(), self.sample_delay_s())
            flow.up.append((flow.prev_up, data))
            loop.call_at(flow.prev_up, self._udp_flush, flow, addr[:2], True)

    def _udp_from_target(self, client: tuple[str, int]) -> None:
        flow, loop = self._flows.get(client), asyncio.get_running_loop()
        if flow is None:
            return
        for _ in range(256):
            try:
                data = flow.sock.recv(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # the target was unreachable for an earlier datagram
                continue
            flow.prev_down = next_release(flow.prev_down, loop.time(), self.sample_delay_s())
            flow.down.append((flow.prev_down, data))
            loop.call_at(flow.prev_down, self._udp_flush, flow, client, False)

    def _udp_flush(self, flow: _UdpFlow, client: tuple[str, int], up: bool) -> None:
        """Send, in arrival order, every datagram of one direction whose time has come
        (the event loop may run timers due at the same instant in any order)."""
        queue, now = (flow.up if up else flow.down), asyncio.get_running_loop().time()
        sock = flow.sock if up else self._udp
        while queue and queue[0][0] <= now:
            _, data = queue.popleft()
            if sock is None or sock.fileno() < 0:
                return  # closed meanwhile
            try:
                if up:
                    sock.send(data)
                else:
                    sock.sendto(data, client)
            except OSError:
                self.stats.datagrams_dropped += 1
                continue
            if up:
                self.stats.datagrams_up += 1
            else:
                self.stats.datagrams_down += 1

    # -- connections ----------------------------------------------------------

    async def _on_client(self, c_reader: asyncio.StreamReader,
                         c_writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)  # type: ignore[arg-type]
        self.stats.connections += 1
        self.stats.active += 1
        t_writer: asyncio.StreamWriter | None = None
        try:
            try:
                t_reader, tw = await asyncio.wait_for(
                    asyncio.open_connection(*self.target), 10.0
                )
            except (OSError, TimeoutError):
                return  # closing the client is what an unreachable target looks like
            t_writer = tw
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._direction(c_reader, tw, up=True))
                tg.create_task(self._direction(t_reader, c_writer, up=False))
        except* (ConnectionError, OSError):
            pass
        finally:
            self.stats.active -= 1
            for w in (c_writer, t_writer):
                if w is not None:
                    w.close()
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(w.wait_closed(), 1.0)
            self._tasks.discard(task)  # type: ignore[arg-type]

    async def _direction(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                         *, up: bool) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(self.max_chunks)

        async def pump_in() -> None:
            prev = 0.0
            while True:
                data = await reader.read(self.chunk_size)
                now = loop.time()
                prev = next_release(prev, now, self.sample_delay_s())
                await queue.put((prev, data))  # blocks when full: back-pressure
                if not data:
                    return

        async def pump_out() -> None:
            while True:
                release, data = await queue.get()
                wait = release - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if not data:
                    if writer.can_write_eof():
                        writer.write_eof()
                    return
                writer.write(data)
                await writer.drain()
                self.stats.chunks += 1
                if up:
                    self.stats.bytes_up += len(data)
                else:
                    self.stats.bytes_down += len(data)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(pump_in())
            tg.create_task(pump_out())


@dataclass
class _UdpFlow:
    """One UDP client's socket towards the target and its last release times."""

    sock: socket.socket
    prev_up: float = 0.0
    prev_down: float = 0.0
    up: collections.deque[tuple[float, bytes]] = field(default_factory=collections.deque)
    down: collections.deque[tuple[float, bytes]] = field(default_factory=collections.deque)


# --------------------------------------------------------------------------- CLI


def _load_control(path: str) -> dict[str, object]:
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    unknown = set(data) - {"delay_ms", "jitter_ms", "distribution"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    return data


async def _serve(args: argparse.Namespace) -> int:
    proxy = DelayProxy(
        parse_hostport(args.listen),
        parse_hostport(args.target),
        delay_ms=args.delay_ms,
        jitter_ms=args.jitter_ms,
        distribution=args.distribution,
        seed=args.seed,
        chunk_size=args.chunk_size,
        max_chunks=args.max_chunks,
        udp_target=parse_hostport(args.udp_target) if args.udp_target else None,
    )
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def reload() -> None:
        try:
            data = _load_control(args.control)
            delay = data.get("delay_ms", proxy.delay_ms)
            jitter = data.get("jitter_ms", proxy.jitter_ms)
            dist = data.get("distribution", proxy.distribution)
            proxy.set_delay(float(delay), float(jitter), str(dist))  # type: ignore[arg-type]
        except (OSError, ValueError, TypeError) as exc:
            print(f"proxy control error: {exc}", flush=True)
            return
        print(f"proxy delay set delay_ms={proxy.delay_ms:g} jitter_ms={proxy.jitter_ms:g} "
              f"distribution={proxy.distribution}", flush=True)

    loop.add_signal_handler(signal.SIGTERM, stop.set)
    loop.add_signal_handler(signal.SIGINT, stop.set)
    if args.control:
        loop.add_signal_handler(signal.SIGHUP, reload)
    try:
        await proxy.start()
    except OSError as exc:
        print(f"faults.proxy: error: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 2
    udp = f" udp -> {args.udp_target}" if args.udp_target else ""
    print(f"proxy listening on {proxy.listen[0]}:{proxy.port} -> {args.target}{udp} "
          f"delay_ms={proxy.delay_ms:g} jitter_ms={proxy.jitter_ms:g} "
          f"distribution={proxy.distribution}", flush=True)
    try:
        await stop.wait()
    finally:
        await proxy.close()
    s = proxy.stats
    print(f"proxy stopped connections={s.connections} bytes_up={s.bytes_up} "
          f"bytes_down={s.bytes_down} datagrams_up={s.datagrams_up} "
          f"datagrams_down={s.datagrams_down}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m faults.proxy",
        description="Delaying TCP proxy: forwards each connection to --target, delaying every "
        "chunk by --delay-ms plus jitter, in both directions, never reordering.",
    )
    p.add_argument("--listen", required=True, metavar="HOST:PORT")
    p.add_argument("--target", required=True, metavar="HOST:PORT")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay [ms] (0)")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="jitter [ms]: uniform half-width or normal std (0)")
    p.add_argument("--distribution", choices=DISTRIBUTIONS, default="uniform")
    p.add_argument("--seed", type=int, default=None, help="jitter seed")
    p.add_argument("--chunk-size", type=int, default=65536, help="bytes per read (65536)")
    p.add_argument("--max-chunks", type=int, default=64,
                   help="chunks buffered per direction before back-pressure (64)")
    p.add_argument("--udp-target", metavar="HOST:PORT", default=None,
                   help="also forward UDP datagrams arriving on --listen's address there, "
                   "each delayed the same way (per client flow, never reordered)")
    p.add_argument("--control", metavar="FILE",
                   help="JSON file re-read on SIGHUP: delay_ms, jitter_ms, distribution")
    args = p.parse_args(argv)
    try:
        parse_hostport(args.listen)
        parse_hostport(args.target)
        if args.udp_target:
            parse_hostport(args.udp_target)
        DelayProxy(("", 0), ("", 0), delay_ms=args.delay_ms, jitter_ms=args.jitter_ms)
    except ValueError as exc:
        p.error(str(exc))
    return asyncio.run(_serve(args))


if __name__ == "__main__":
    sys.exit(main())
