"""The plan datagram path (protocol.datagram): frames, the relay's fan-out on real UDP
sockets, the agent transport and the coordinator taking what arrives, the delaying proxy's
UDP leg."""

from __future__ import annotations

import asyncio
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import pytest

from agent.neighbours import NeighbourTable
from agent.zenoh_transport import ZenohTransport
from coordinator.process import Coordinator, CoordinatorConfig
from coordinator.swarm import free_port
from faults.harness import child_env
from faults.proxy import DelayProxy
from protocol import keys
from protocol.auth import PLAN_KEY_ENV, write_private
from protocol.clock import to_ns
from protocol.codec import encode
from protocol.datagram import (
    DOWN,
    MAGIC,
    MAX_DATAGRAM,
    RESOLVE_EVERY_S,
    TAG_BYTES,
    UP,
    DatagramLink,
    Frame,
    PlanRelay,
    may_send,
    pack,
    parse_hostport,
    retag,
    unpack,
    verify,
)
from protocol.errors import ConfigError, ProtocolError
from protocol.messages import Plan, Telemetry
from protocol.plan_keys import member_key, member_key_text
from protocol.processes import ManagedProcess
from protocol.scenario import resolve_scenario
from protocol.session import ZenohConfig, open_session

SW = "dg"
KEY = secrets.token_bytes(32)  # the swarm's relay key in these tests


def member(user: str) -> tuple[str, bytes]:
    return user, member_key(KEY, user)


def Link(relay: tuple[str, int], copies: int = 2, user: str = "agent-a") -> DatagramLink:
    return DatagramLink(relay, copies=copies, member=member(user))


_LAST = [0]  # the last counter packed() gave


def _counter() -> int:
    """The next counter as a link numbers its datagrams: its clock [us], rising."""
    _LAST[0] = max(_LAST[0] + 1, time.time_ns() // 1000)
    return _LAST[0]


def packed(user: str, key: str, payload: bytes, counter: int | None = None) -> bytes:
    """A datagram as ``user`` sends it to the relay (numbered after the previous one)."""
    return pack(user, key, payload, member_key(KEY, user),
                _counter() if counter is None else counter)


def said(data: bytes) -> tuple[str, str, bytes]:
    """What a datagram says, whatever its counter: member, key, payload."""
    frame = unpack(data)
    return frame.member, frame.key, frame.payload


def Relay(listen: tuple[str, int] = ("127.0.0.1", 0), **kw: object) -> PlanRelay:
    return PlanRelay(listen, secret=KEY, **kw)  # type: ignore[arg-type]


def plan(sender: str, seq: int, t0: float | None = None) -> Plan:
    t0 = time.time() if t0 is None else t0
    ctrl = np.linspace([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], 6)
    return Plan(sender=sender, seq=seq, stamp_ns=time.time_ns(), ctrl_pts_m=ctrl,
                t0_ns=to_ns(t0), horizon_s=3.0, degree=3, r_safe_m=0.3,
                v_max_mps=1.0, status="ok")


def wait_until(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


# --------------------------------------------------------------------------- frames


def test_frame_round_trip_hello_and_every_malformed_kind_is_rejected() -> None:
    key = keys.plan_key(SW, "a1")
    payload = encode(plan("a1", 1))
    assert unpack(packed("agent-a1", key, payload, 7)) == Frame("agent-a1", key, payload, 7)
    assert unpack(packed("coordinator", "", b"", 2**63 - 1)) == Frame("coordinator", "", b"",
                                                                        2**63 - 1)
    tag = b"t" * TAG_BYTES
    c8 = bytes(8)  # a counter
    bad = {
        "random bytes": b"\x00\x01garbage",
        "empty": b"",
        "wrong magic": b"XXXX\x01a\x03abc" + tag,
        "cut short": packed("agent-a1", key, b"")[:12],
        "member not utf-8": MAGIC + c8 + b"\x02\xff\xfe\x00" + tag,
        "member not an id": MAGIC + c8 + b"\x03a/b\x00" + tag,
        "key not utf-8": MAGIC + c8 + b"\x01a\x02\xff\xfe" + tag,
        "no key length": MAGIC + c8 + b"\x01a" + tag,
        "not a swarm key": packed("agent-a1", "other/a1/plan", payload),
        "oversized": MAGIC + c8 + b"\x01a\x00" + b"x" * MAX_DATAGRAM,
        "counter over 2**63-1": MAGIC + b"\xff" * 8 + b"\x01a\x00" + tag,
    }
    for what, data in bad.items():
        with pytest.raises(ProtocolError):
            unpack(data)
            pytest.fail(what)
    with pytest.raises(ValueError, match="over 255"):
        packed("agent-a1", "swarm/" + "k" * 300, b"")
    with pytest.raises(ValueError, match="counter"):
        packed("agent-a1", key, b"", -1)
    with pytest.raises(ValueError, match="max"):
        packed("agent-a1", key, b"x" * MAX_DATAGRAM)
    head = len(MAGIC) + 8 + 2 + len("agent-a1") + len(key)
    with pytest.raises(ValueError, match="max"):  # the tag counts in the size limit
        packed("agent-a1", key, b"x" * (MAX_DATAGRAM - head - TAG_BYTES + 1))
    assert parse_hostport("10.0.0.1:7449") == ("10.0.0.1", 7449)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_hostport("10.0.0.1")


def test_tags_are_per_member_and_per_direction() -> None:
    """A member's tag verifies under its own key only, and only towards the relay; the
    relay's retag verifies under the receiver's key only, and only towards the receiver."""
    key, payload = keys.plan_key(SW, "a"), b"p"
    up = packed("agent-a", key, payload)
    ka, kb = member_key(KEY, "agent-a"), member_key(KEY, "agent-b")
    assert ka != kb and len(ka) == 32
    assert verify(up, ka, UP) and not verify(up, kb, UP) and not verify(up, ka, DOWN)
    down = retag(up, kb)
    assert unpack(down) == unpack(up)
    assert verify(down, kb, DOWN) and not verify(down, kb, UP) and not verify(down, ka, DOWN)
    assert member_key_text("agent-a", KEY) == f"agent-a {ka.hex()}\n"


def test_a_member_may_send_only_on_its_own_plan_and_telemetry_keys() -> None:
    assert may_send("agent-a", keys.plan_key(SW, "a"))
    assert may_send("agent-a", keys.telemetry_key(SW, "a"))
    assert may_send("coordinator", "") and may_send("agent-a", "")  # hellos
    assert not may_send("agent-a", keys.plan_key(SW, "b"))
    assert not may_send("agent-b", keys.plan_key(SW, "a"))
    assert not may_send("agent-a", keys.setpoint_key(SW, "a"))
    assert not may_send("coordinator", keys.plan_key(SW, "a"))
    assert not may_send("agent-a", keys.control_key(SW))
    assert not may_send("agent-a", "swarm/dg/agent/a/plan/x")


# --------------------------------------------------------------------------- the relay


def _drain_until(link: DatagramLink, n: int, timeout_s: float = 5.0) -> list[bytes]:
    got: list[bytes] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += link.drain()
        time.sleep(0.005)
    return got


def test_relay_fans_each_datagram_out_to_every_other_client_and_drops_junk() -> None:
    with Relay() as relay:
        addr = relay.address
        a, b, c = (Link(addr, copies=2, user=f"agent-{x}") for x in "abc")
        try:
            for link in (a, b, c):
                link.hello()
            assert wait_until(lambda: relay.stats.hellos == 3)
            key = keys.plan_key(SW, "a")
            a.send(key, b"payload-1")
            got_b, got_c = _drain_until(b, 2), _drain_until(c, 2)
            sent = ("agent-a", key, b"payload-1")
            assert [said(d) for d in got_b] == [said(d) for d in got_c] == [sent] * 2
            time.sleep(0.1)
            assert [d for d in a.drain() if unpack(d).key] == []  # never back to its sender
            assert relay.stats.forwarded == 4
            # junk is counted and never forwarded
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            for junk in (b"", b"garbage", MAGIC + b"\x05ab", MAGIC + b"\x00" + b"x" * MAX_DATAGRAM):
                raw.sendto(junk, addr)
            raw.close()
            assert wait_until(lambda: relay.stats.dropped == 4)
            time.sleep(0.1)
            assert b.drain() == [] and relay.stats.forwarded == 4
        finally:
            for link in (a, b, c):
                link.close()


def test_link_looks_a_relay_host_name_up_once_and_counts_an_unknown_one() -> None:
    """A relay given by host name (``relay:7449`` in a compose network) is reached at the
    address the name resolves to, looked up again only every RESOLVE_EVERY_S; a name that
    does not resolve makes sends fail and count, never raise."""
    now = [0.0]
    lookups: list[str] = []
    real = socket.getaddrinfo

    def counting(host: str, *args: object, **kw: object) -> object:
        lookups.append(host)
        return real(host, *args, **kw)  # type: ignore[arg-type]

    with Relay() as relay, pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket, "getaddrinfo", counting)
        link = DatagramLink(("localhost", relay.address[1]), copies=2, clock=lambda: now[0],
                            member=member("agent-a"))
        try:
            for _ in range(5):
                link.send(keys.plan_key(SW, "a"), b"p")
            assert wait_until(lambda: relay.stats.received == 10)
            assert lookups == ["localhost"] and link.send_errors == 0
            now[0] = RESOLVE_EVERY_S
            link.hello()
            assert lookups == ["localhost"] * 2
        finally:
            link.close()
    unknown = DatagramLink(("no-such-relay.invalid", 7449), copies=2, member=member("agent-a"))
    try:
        unknown.send(keys.plan_key(SW, "a"), b"p")
        assert unknown.sent == 0 and unknown.send_errors == 2
    finally:
        unknown.close()


def test_relay_forgets_silent_clients_after_the_ttl_and_caps_their_number() -> None:
    now = [0.0]
    relay = Relay(ttl_s=5.0, max_clients=3, clock=lambda: now[0])
    try:
        sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
        for s in sinks:
            s.bind(("127.0.0.1", 0))
        addrs = [s.getsockname() for s in sinks]
        def hello() -> bytes:
            return packed("agent-x", "", b"")

        relay.handle(hello(), addrs[0])
        now[0] = 4.0
        relay.handle(hello(), addrs[1])
        now[0] = 6.0  # addrs[0] silent for 6 s > ttl
        relay.handle(packed("agent-x", keys.plan_key(SW, "x"), b"p"), addrs[2])
        assert relay.stats.forwarded == 1 and relay.stats.clients == 2
        relay.handle(hello(), addrs[0])
        relay.handle(hello(), addrs[3])  # 4 clients > max 3: the least recently heard goes
        assert len(relay._clients) == 3 and addrs[1] not in relay._clients
        for s in sinks:
            s.close()
    finally:
        relay.close()


# --------------------------------------------------------------------------- consumers


def test_agent_transport_takes_plans_from_datagrams_once_and_counts_garbage() -> None:
    """Two agents whose zenoh sessions never meet (isolated peers, no scouting): a's plans
    reach b only through the relay; two copies count as one plan; garbage is dropped."""
    iso = ZenohConfig(mode="peer", multicast_scouting=False)
    with Relay() as relay, open_session(iso) as sa, open_session(iso) as sb:
        la = Link(relay.address, copies=2, user="agent-a")
        lb = Link(relay.address, copies=2, user="agent-b")
        ta = ZenohTransport(sa, SW, "a", datagrams=la)
        tb = ZenohTransport(sb, SW, "b", datagrams=lb)
        table_a, table_b = NeighbourTable("a"), NeighbourTable("b")
        ta.start(table_a)
        tb.start(table_b)
        try:
            tb.poll()  # b's hello registers it with the relay
            assert wait_until(lambda: relay.stats.hellos >= 1)
            ta.publish_plan(plan("a", 1))
            assert wait_until(lambda: (tb.poll(), tb.datagram_plans)[1] >= 1)
            time.sleep(0.1)
            tb.poll()
            assert tb.datagram_plans == 1 and tb.received_plans == 1  # the copy was skipped
            assert table_b.dropped_old == 0 and table_b.accepted == 1
            ta.publish_plan(plan("a", 2))
            assert wait_until(lambda: (tb.poll(), tb.datagram_plans)[1] >= 2)
            assert table_b.accepted == 2
            # spoofed (key a, sender c) and junk: counted, not taken
            spoof = encode(plan("c", 7))
            la.send(keys.plan_key(SW, "a"), spoof)
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            raw.bind(("127.0.0.1", 0))
            raw.sendto(packed("agent-a", "", b""), relay.address)
            raw.sendto(packed("agent-a", keys.plan_key(SW, "a"), b"\x93garbage"), relay.address)
            raw.close()
            assert wait_until(lambda: (tb.poll(), tb.drops.total)[1] >= 2)
            assert tb.drops.count("spoofed") == 1 and tb.drops.count("invalid") == 1
            assert table_b.accepted == 2
        finally:
            ta.close()
            tb.close()


def test_coordinator_revives_an_agent_only_with_a_plan_made_after_its_loss() -> None:
    sc = resolve_scenario("paper-4")
    with open_session(ZenohConfig(mode="peer", multicast_scouting=False)) as s:
        coord = Coordinator(CoordinatorConfig(scenario="paper-4", swarm=SW), sc, s,
                            out=lambda _: None)
        try:
            aid = coord.machine.ids[0]
            st = coord.machine.rec.agents[aid]
            st.seen, st.alive, st.lost_at_s = True, False, 3.0
            coord.machine.lost_wall[aid] = 1000.0
            coord.machine.revive(plan(aid, 5, t0=999.9))  # in flight when it died
            assert st.lost and st.revived == 0
            coord.machine.revive(plan(aid, 6, t0=1000.2))
            assert not st.lost and st.alive and st.revived == 1 and st.lost_at_s is None
        finally:
            coord.close()


def test_coordinator_counts_telemetry_from_datagrams() -> None:
    sc = resolve_scenario("paper-4")
    with Relay() as relay, \
            open_session(ZenohConfig(mode="peer", multicast_scouting=False)) as s:
        link = Link(relay.address, copies=1, user="coordinator")
        coord = Coordinator(CoordinatorConfig(scenario="paper-4", swarm=SW), sc, s,
                            out=lambda _: None, datagrams=link)
        aid = coord.machine.ids[1]
        sender = Link(relay.address, copies=2, user=f"agent-{aid}")
        try:
            from protocol.messages import Phase

            coord.machine.phase = Phase.FLYING
            coord._poll_datagrams()  # its hello
            assert wait_until(lambda: relay.stats.hellos >= 1)
            for seq in (1, 2):
                tel = Telemetry(sender=aid, seq=seq, stamp_ns=time.time_ns(), qp_ms=0.2,
                                step_ms=1.0,
                                status="ok", slack_max=0.0, conflicts=0, neighbours=3,
                                oldest_plan_age_s=0.4 * seq, missed_periods=0,
                                invalid_dropped=0, arrived=False, goal_m=[0.0, 0.0, 1.0],
                                blocked_by="")
                sender.send(keys.telemetry_key(SW, aid), encode(tel))
            st = coord.machine.rec.agents[aid]
            assert wait_until(lambda: (coord._poll_datagrams(), st.periods)[1] >= 2)
            time.sleep(0.1)
            coord._poll_datagrams()
            assert st.periods == 2  # four datagrams, two telemetry messages
            assert st.max_plan_age_s == pytest.approx(0.8)
        finally:
            sender.close()
            link.close()
            coord.close()


# --------------------------------------------------------------------------- authentication


def test_relay_and_links_drop_what_their_members_did_not_tag() -> None:
    """Unsigned, forged (another key) and tampered datagrams: the relay drops and counts
    every one and forwards none; sent straight to a link (bypassing the relay), the link
    drops and counts them, and a member's own datagram too: a link takes only what the
    relay tagged for it. The members' signed datagrams still go through."""
    key = keys.plan_key(SW, "a")
    payload = encode(plan("a", 1))
    good = packed("agent-a", key, payload)
    forged = pack("agent-a", key, payload, secrets.token_bytes(32), _counter())
    tampered = good[:-TAG_BYTES - 1] + bytes([good[-TAG_BYTES - 1] ^ 1]) + good[-TAG_BYTES:]
    unsigned = good[:-TAG_BYTES]
    ka = member_key(KEY, "agent-a")
    assert verify(good, ka, UP) and not any(verify(d, ka, UP)
                                            for d in (forged, tampered, unsigned))
    n = 20
    with Relay() as relay:
        a, b = Link(relay.address, user="agent-a"), Link(relay.address, user="agent-b")
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            b.hello()
            assert wait_until(lambda: relay.stats.hellos == 1)
            raw.sendto(pack("agent-z", "", b"", secrets.token_bytes(32), 1), relay.address)
            for _ in range(n):
                for bad in (forged, tampered, unsigned):
                    raw.sendto(bad, relay.address)
            assert wait_until(lambda: relay.stats.unverified == 3 * n + 1)
            assert relay.stats.hellos == 1 and len(relay._clients) == 1  # never registered
            for _ in range(n):
                a.send(key, payload)  # two copies each
            got = _drain_until(b, 2 * n)
            assert len(got) == 2 * n and all(said(d) == said(good) for d in got)
            assert relay.stats.forwarded == 2 * n and b.unverified == 0
            # straight to b's socket, past the relay: b drops them itself
            here = b._sock.getsockname()
            for _ in range(n):
                for bad in (forged, tampered, unsigned, good):
                    raw.sendto(bad, here)
            for_b = retag(good, member_key(KEY, "agent-b"))
            raw.sendto(for_b, here)
            got = _drain_until(b, 1)
            time.sleep(0.1)
            got += b.drain()
            assert got == [for_b] and b.unverified == 4 * n
        finally:
            raw.close()
            a.close()
            b.close()


def test_a_replayed_datagram_registers_no_address_and_reaches_nobody() -> None:
    """The reflection attack: a captured hello (or plan) sent again from another address
    (a victim's, spoofed) would make the relay stream the swarm's plans there. The relay
    counts it as replayed and the victim gets nothing; the member's own copies, a restarted
    member's newer counter and the members' plans still go through."""
    now = [0.0]
    relay = Relay(clock=lambda: now[0])
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    try:
        for s in sinks:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        member_at, victim, b = (s.getsockname() for s in sinks)
        hello, older = packed("agent-m", "", b""), packed("agent-m", "", b"")
        hello, older = older, hello  # "older" has the lower counter
        relay.handle(hello, member_at)
        relay.handle(hello, member_at)  # the member's second copy
        relay.handle(packed("agent-b", "", b""), b)
        for replay in (hello, older, packed("agent-m", "", b"", 0)):
            relay.handle(replay, victim)
        relay.handle(older, member_at)  # an older counter from the member's own address
        assert relay.stats.hellos == 3 and relay.stats.replayed == 4
        assert set(relay._clients) == {member_at, b}
        n = 30
        for i in range(n):
            relay.handle(packed("agent-b", keys.plan_key(SW, "b"), f"plan-{i}".encode()), b)
        assert relay.stats.forwarded == n  # to the member only

        def received(sock: socket.socket) -> int:
            count = 0
            while True:
                try:
                    sock.recv(MAX_DATAGRAM + 1)
                except BlockingIOError:
                    return count
                count += 1

        time.sleep(0.1)
        assert received(sinks[1]) == 0 and received(sinks[0]) == n
        now[0] = 1.0  # the member restarts on another port: its newer counter registers it
        relay.handle(packed("agent-m", "", b""), victim)
        assert relay.stats.hellos == 4 and victim in relay._clients
    finally:
        for s in sinks:
            s.close()
        relay.close()


def test_a_member_cannot_send_in_another_members_name() -> None:
    """Member m holds its own key only. Its datagrams on a's plan key (m's tag: foreign)
    and in a's name (m's key under a's name: unverified) are dropped by the relay and never
    reach b, with a plan whose seq would outrank every plan a sends; a's own plans do."""
    key = keys.plan_key(SW, "a")
    forged_plan = encode(plan("a", 2**40))
    with Relay() as relay:
        a, b = Link(relay.address, user="agent-a"), Link(relay.address, user="agent-b")
        m = Link(relay.address, copies=1, user="agent-m")
        in_a_name = DatagramLink(relay.address, copies=1,
                                 member=("agent-a", member_key(KEY, "agent-m")))
        try:
            b.hello()
            assert wait_until(lambda: relay.stats.hellos == 1)
            n = 25
            for i in range(n):
                m.send(key, forged_plan)
                in_a_name.send(key, forged_plan)
                a.send(key, encode(plan("a", i + 1)))
            got = _drain_until(b, 2 * n)
            time.sleep(0.1)
            got += b.drain()
            assert len(got) == 2 * n
            assert all(unpack(d).member == "agent-a" and unpack(d).payload != forged_plan
                       for d in got)
            assert relay.stats.foreign == n and relay.stats.unverified == n
            assert relay.stats.forwarded == 2 * n
        finally:
            for link in (a, b, m, in_a_name):
                link.close()


def test_datagram_path_needs_the_right_key_file(tmp_path, monkeypatch) -> None:
    """No key: neither a link nor a relay starts; the key file of $SWARM_PLAN_KEY_FILE is
    the default; a link refuses the relay key and another member's key, the relay a
    member's. Prints the cost of signing and verifying one plan datagram."""
    monkeypatch.delenv(PLAN_KEY_ENV, raising=False)
    with pytest.raises(ConfigError, match=PLAN_KEY_ENV):
        DatagramLink(("127.0.0.1", 9), copies=1)
    with pytest.raises(ConfigError, match=PLAN_KEY_ENV):
        PlanRelay(("127.0.0.1", 0))
    from protocol.plan_keys import load_member_key

    relay_file = str(write_private(tmp_path / "plan.key", KEY.hex()))
    own = str(write_private(tmp_path / "plan-agent-a.key", member_key_text("agent-a", KEY)))
    with pytest.raises(ConfigError, match="relay key"):
        load_member_key(relay_file)
    with pytest.raises(ConfigError, match="not of 'agent-b'"):
        load_member_key(own, expect="agent-b")
    monkeypatch.setenv(PLAN_KEY_ENV, own)
    with pytest.raises(ConfigError, match="member key of 'agent-a'"):
        PlanRelay(("127.0.0.1", 0))
    assert load_member_key(expect="agent-a") == member("agent-a")
    monkeypatch.setenv(PLAN_KEY_ENV, relay_file)
    with PlanRelay(("127.0.0.1", 0)) as relay:
        monkeypatch.setenv(PLAN_KEY_ENV, own)
        link = DatagramLink(relay.address, copies=1)
        try:
            link.hello()
            assert wait_until(lambda: relay.stats.hellos == 1) and relay.stats.unverified == 0
        finally:
            link.close()
    key, payload = keys.plan_key(SW, "a"), encode(plan("a", 1))
    ka = member_key(KEY, "agent-a")
    reps = 20000
    t0 = time.perf_counter()
    for _ in range(reps):
        pack("agent-a", key, payload, ka, 1)
    t_pack = (time.perf_counter() - t0) / reps * 1e6
    data = pack("agent-a", key, payload, ka, 1)
    t0 = time.perf_counter()
    for _ in range(reps):
        verify(data, ka, UP)
    t_verify = (time.perf_counter() - t0) / reps * 1e6
    print(f"plan datagram of {len(data)} bytes: pack+tag {t_pack:.2f} us, "
          f"verify {t_verify:.2f} us (the relay: one verify and one tag per receiver)")


def test_an_agent_with_another_members_key_or_the_relay_key_refuses_to_start(tmp_path) -> None:
    """``swarm agent --plan-relay`` given the relay's key or another agent's: exit 2 before
    it flies, one line naming the file and whose key it holds."""
    relay_file = write_private(tmp_path / "plan.key", KEY.hex())
    other = write_private(tmp_path / "plan-agent-a2.key", member_key_text("agent-a2", KEY))
    argv = [sys.executable, "-m", "coordinator.cli", "agent", "--id", "a1", "--scenario",
            "paper-4", "--plan-relay", "127.0.0.1:9", "--zenoh-mode", "peer",
            "--swarm-id", f"k{time.time_ns() % 10**8}"]
    for file, says in ((relay_file, "relay key"), (other, "key of 'agent-a2', not of 'agent-a1'")):
        res = subprocess.run(argv, env={**child_env(), PLAN_KEY_ENV: str(file)},
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and str(file) in res.stderr and says in res.stderr, (
            res.returncode, res.stderr[-500:])


# --------------------------------------------------------------------------- swarm relay


def _relay_metrics(port: int) -> dict[str, float]:
    """The relay's counters from its /metrics, parsed with prometheus_client's parser:
    datagrams by outcome, and its clients."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for smp in fam.samples:
            if smp.name == "swarm_relay_datagrams_total":
                out[smp.labels["outcome"]] = smp.value
            elif smp.name == "swarm_relay_clients":
                out["clients"] = smp.value
    return out


def test_swarm_relay_process_fans_out_alone_and_its_health_check_sees_it(tmp_path) -> None:
    """``swarm relay`` as a real process: it refuses to start without the relay key (exit
    2, naming the variable), serves signed datagrams between two links, drops a forged one
    and one a member sent on another's key (its /metrics counts them), its ``--check`` says
    0 while it holds the port and 1 once it stopped (SIGTERM: exit 0 and its counters)."""
    port = free_port()
    swarm = [sys.executable, "-m", "coordinator.cli", "relay"]
    env = {k: v for k, v in child_env().items() if k != PLAN_KEY_ENV}
    res = subprocess.run([*swarm, "--listen", f"127.0.0.1:{port}"], env=env,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and PLAN_KEY_ENV in res.stderr, res.stderr
    env[PLAN_KEY_ENV] = str(write_private(tmp_path / "plan.key", KEY.hex()))  # the relay's
    check = [*swarm, "--check", f"127.0.0.1:{port}"]
    metrics_port = free_port()
    proc = ManagedProcess([*swarm, "--listen", f"127.0.0.1:{port}", "--metrics-port",
                           str(metrics_port)], name="relay", env=env)
    try:
        proc.wait_for_line(f"plan relay on 127.0.0.1:{port}", timeout=20)
        assert subprocess.run(check, env=env, timeout=30).returncode == 0
        a = Link(("127.0.0.1", port), user="agent-a")
        b = Link(("127.0.0.1", port), user="agent-b")
        forger = DatagramLink(("127.0.0.1", port), copies=1,
                              member=("agent-a", secrets.token_bytes(32)))
        other = Link(("127.0.0.1", port), copies=1, user="agent-m")
        try:
            b.hello()
            time.sleep(0.2)
            key = keys.plan_key(SW, "a")
            forger.send(key, b"forged")
            other.send(key, b"foreign")
            a.send(key, b"signed")
            got = _drain_until(b, 2)
            assert [said(d) for d in got] == [("agent-a", key, b"signed")] * 2
            scraped = _relay_metrics(metrics_port)
            assert scraped["forwarded"] == 2 and scraped["unverified"] == 1, scraped
            assert scraped["foreign"] == 1 and scraped["dropped"] == 2, scraped
            assert scraped["received"] >= 4 and scraped["clients"] >= 1, scraped
        finally:
            for link in (a, b, forger, other):
                link.close()
        proc.send_signal(signal.SIGTERM, group=False)
        assert proc.wait(timeout=10) == 0
        line = proc.wait_for_line(lambda x: x.startswith("plan relay stopped"), timeout=5)
        assert "forwarded=2 " in line and line.endswith("unverified=1 foreign=1 replayed=0"), line
        assert subprocess.run(check, env=env, timeout=30).returncode == 1
    finally:
        proc.close()


# --------------------------------------------------------------------------- the proxy


def test_delay_proxy_delays_udp_both_ways_in_order() -> None:
    """A UDP echo target behind the proxy: 40 datagrams 2 ms apart, 30 ms +- 10 ms each
    way; every reply comes back, in order, at least ~2 x 20 ms after it was sent."""

    async def scenario() -> tuple[list[int], list[float], int]:
        echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        echo.bind(("127.0.0.1", 0))
        echo.setblocking(False)
        loop = asyncio.get_running_loop()

        def bounce() -> None:
            for _ in range(64):
                try:
                    data, addr = echo.recvfrom(2048)
                except BlockingIOError:
                    return
                echo.sendto(data, addr)

        loop.add_reader(echo.fileno(), bounce)
        got: list[int] = []
        rtt: list[float] = []
        sent_at: dict[int, float] = {}
        async with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 1), delay_ms=30, jitter_ms=10,
                              seed=2, udp_target=echo.getsockname()) as proxy:
            client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            client.setblocking(False)
            for i in range(40):
                sent_at[i] = loop.time()
                client.sendto(str(i).encode(), ("127.0.0.1", proxy.port))
                await asyncio.sleep(0.002)
            deadline = loop.time() + 5.0
            while len(got) < 40 and loop.time() < deadline:
                try:
                    data = client.recv(2048)
                except BlockingIOError:
                    await asyncio.sleep(0.005)
                    continue
                i = int(data)
                got.append(i)
                rtt.append((loop.time() - sent_at[i]) * 1000)
            ups = proxy.stats.datagrams_up
            client.close()
        loop.remove_reader(echo.fileno())
        echo.close()
        return got, rtt, ups

    got, rtt, ups = asyncio.run(scenario())
    assert got == list(range(40)), "lost or reordered"
    assert ups == 40
    assert min(rtt) >= 38.0, f"round trip {min(rtt):.1f} ms < 2 x (30 - 10) ms"
    assert statistics.median(rtt) >= 50.0
