"""Real zenoh sessions over TCP on 127.0.0.1: pub/sub, liveliness, and the router process.

Every endpoint is explicit, multicast scouting is off, every wait has a bound and every
subprocess is killed in a ``finally`` block.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protocol import keys
from protocol.codec import decode_from_key, encode
from protocol.errors import ConfigError
from protocol.messages import Plan, State
from protocol.router import main as router_main
from protocol.session import (
    ZenohConfig,
    declare_stream_publisher,
    open_session,
    parse_endpoints,
)

ROOT = Path(__file__).resolve().parents[1]
SWARM = "t1"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def spawn(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, *args],
        cwd=ROOT,
        env=child_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def stop(proc: subprocess.Popen[str]) -> None:
    """Kill a child if it is still running and reap it."""
    if proc.poll() is None:
        proc.kill()
    try:
        proc.wait(timeout=10)
    finally:
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    """First stdout line of ``proc``, or fail after ``timeout_s`` with its stderr."""
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    reader = threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True)
    reader.start()
    try:
        line = lines.get(timeout=timeout_s)
    except queue.Empty:
        pytest.fail(f"no ready line from {proc.args} within {timeout_s} s")
    if not line:
        proc.wait(timeout=5)
        err = proc.stderr.read() if proc.stderr else ""
        pytest.fail(f"{proc.args} exited with {proc.returncode} before ready: {err}")
    return line.strip()


def wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def make_plan(sender: str = "a1", seq: int = 1) -> Plan:
    return Plan(
        sender=sender,
        seq=seq,
        stamp_ns=time.time_ns(),
        ctrl_pts_m=np.arange(24, dtype=float).reshape(8, 3) / 7.0,
        t0_ns=123,
        horizon_s=2.0,
        degree=3,
        r_safe_m=0.3,
        v_max_mps=2.0,
        status="ok",
    )


class Inbox:
    """Callback-subscriber sink: decodes on zenoh's thread, hands over via a queue."""

    def __init__(self) -> None:
        self.items: queue.Queue[tuple[str, object]] = queue.Queue()

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        self.items.put((key, decode_from_key(key, sample.payload, swarm=SWARM)))

    def get(self, timeout_s: float) -> tuple[str, object]:
        try:
            return self.items.get(timeout=timeout_s)
        except queue.Empty:
            pytest.fail(f"no sample within {timeout_s} s")


def exchange_plan(pub_session: zenoh.Session, sub_session: zenoh.Session) -> None:
    """Publish one Plan from one session and check the other receives it intact."""
    inbox = Inbox()
    sub = sub_session.declare_subscriber(keys.all_plans_key(SWARM), inbox)
    try:
        pub = declare_stream_publisher(pub_session, keys.plan_key(SWARM, "a1"))
        assert pub.congestion_control == zenoh.CongestionControl.DROP
        wait_for(lambda: pub.matching_status, 10.0, "the subscriber to be matched")
        plan = make_plan()
        # DROP may lose a sample right after matching; retry a few times, boundedly.
        deadline = time.monotonic() + 10.0
        while inbox.items.empty() and time.monotonic() < deadline:
            pub.put(encode(plan))
            time.sleep(0.05)
        key, got = inbox.get(timeout_s=2.0)
        assert key == "swarm/t1/agent/a1/plan"
        assert isinstance(got, Plan)
        assert got == plan
        assert got.ctrl_pts_m[7, 2] == pytest.approx(23 / 7.0)
        pub.undeclare()
    finally:
        sub.undeclare()


# --------------------------------------------------------------------------- config


def test_config_to_zenoh_sets_explicit_endpoints() -> None:
    cfg = ZenohConfig(mode="peer", listen=["tcp/127.0.0.1:7001"], lease_s=1.5)
    conf = cfg.to_zenoh()
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("listen/endpoints") == '["tcp/127.0.0.1:7001"]'
    assert conf.get_json("connect/endpoints") == "[]"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "1500"
    assert ZenohConfig().to_zenoh().get_json("transport/link/tx/lease") == "10000"


def test_config_bounds_reconnect_retries_unless_the_file_sets_them(tmp_path: Path) -> None:
    conf = ZenohConfig(mode="client", connect=["tcp/127.0.0.1:7001"]).to_zenoh()
    assert json.loads(conf.get_json("connect/retry")) == {
        "period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0}
    own = tmp_path / "own.json5"
    own.write_text("{connect: {retry: {period_init_ms: 500, period_max_ms: 8000,"
                   " period_increase_factor: 3}}}")
    conf = ZenohConfig(mode="client", connect=["tcp/127.0.0.1:7001"],
                       config_file=str(own)).to_zenoh()
    assert json.loads(conf.get_json("connect/retry"))["period_max_ms"] == 8000


def test_config_from_cli_splits_commas() -> None:
    cfg = ZenohConfig.from_cli("client", None, "tcp/127.0.0.1:1, tcp/10.0.0.2:7447,")
    assert cfg.mode == "client"
    assert cfg.listen == []
    assert cfg.connect == ["tcp/127.0.0.1:1", "tcp/10.0.0.2:7447"]
    assert parse_endpoints(["tcp/a:1,tcp/b:2", "udp/c:3"]) == ["tcp/a:1", "tcp/b:2", "udp/c:3"]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"mode": "mesh"}, "ZenohConfig.mode: 'mesh' is not one of peer, client, router"),
        ({"listen": ["127.0.0.1:7447"]}, "invalid endpoint '127.0.0.1:7447'"),
        ({"connect": ["tcp/"]}, "invalid endpoint 'tcp/'"),
        ({"mode": "client"}, "client mode without multicast scouting needs"),
        ({"lease_s": 0.0}, "lease_s"),
        ({"lease_s": True}, "lease_s"),
        ({"multicast_scouting": "yes"}, "multicast_scouting"),
    ],
)
def test_config_rejects(kwargs: dict[str, object], pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        ZenohConfig(**kwargs)  # type: ignore[arg-type]


def test_open_session_closes_on_exception() -> None:
    cfg = ZenohConfig(listen=[endpoint()])
    seen: list[zenoh.Session] = []
    with pytest.raises(RuntimeError, match="boom"), open_session(cfg) as session:
        seen.append(session)
        session.declare_subscriber("swarm/t1/**", lambda _s: None)
        raise RuntimeError("boom")
    assert seen[0].is_closed()


def test_open_session_reports_unreachable_router() -> None:
    cfg = ZenohConfig(mode="client", connect=[endpoint()])  # nobody listens there
    with pytest.raises(ConfigError, match="cannot open zenoh session"), open_session(cfg):
        pass


# --------------------------------------------------------------------------- peers


@pytest.fixture
def peer_pair() -> Iterator[tuple[str, zenoh.Session, zenoh.Session]]:
    ep = endpoint()
    with (
        open_session(ZenohConfig(listen=[ep])) as listener,
        open_session(ZenohConfig(connect=[ep])) as connector,
    ):
        yield ep, listener, connector


@pytest.mark.timeout(60)
def test_plan_exchange_between_two_peers(
    peer_pair: tuple[str, zenoh.Session, zenoh.Session],
) -> None:
    _, listener, connector = peer_pair
    exchange_plan(connector, listener)
    exchange_plan(listener, connector)


@pytest.mark.timeout(60)
def test_spoofed_sample_is_rejected_by_receiver(
    peer_pair: tuple[str, zenoh.Session, zenoh.Session],
) -> None:
    _, listener, connector = peer_pair
    errors: queue.Queue[Exception] = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            decode_from_key(str(sample.key_expr), sample.payload, swarm=SWARM)
        except Exception as exc:
            errors.put(exc)

    sub = listener.declare_subscriber(keys.all_plans_key(SWARM), on_sample)
    try:
        pub = declare_stream_publisher(connector, keys.plan_key(SWARM, "a2"))
        wait_for(lambda: pub.matching_status, 10.0, "matching")
        deadline = time.monotonic() + 10.0
        while errors.empty() and time.monotonic() < deadline:
            pub.put(encode(make_plan(sender="a1")))  # a2's key, a1's name
            time.sleep(0.05)
        exc = errors.get(timeout=2.0)
        assert "does not match agent id 'a2'" in str(exc)
    finally:
        sub.undeclare()


LIVELINESS_CHILD = """
import sys, time
from protocol import keys
from protocol.session import ZenohConfig, open_session
with open_session(ZenohConfig(connect=[sys.argv[1]])) as s:
    token = s.liveliness().declare_token(keys.alive_key("t1", "agent", "a7"))
    print("ready", flush=True)
    time.sleep(120)
"""


@pytest.mark.timeout(60)
def test_liveliness_token_vanishes_when_process_is_killed() -> None:
    ep = endpoint()
    events: queue.Queue[tuple[str, zenoh.SampleKind]] = queue.Queue()
    with open_session(ZenohConfig(listen=[ep])) as session:
        sub = session.liveliness().declare_subscriber(
            keys.all_alive_key(SWARM),
            lambda s: events.put((str(s.key_expr), s.kind)),
            history=True,
        )
        child = spawn(["-c", LIVELINESS_CHILD, ep])
        try:
            assert read_line(child, timeout_s=20.0) == "ready"
            key, kind = events.get(timeout=10.0)
            assert (key, kind) == ("swarm/t1/alive/agent/a7", zenoh.SampleKind.PUT)
            assert keys.agent_id_from_key(key) == "a7"
            t_kill = time.monotonic()
            child.send_signal(signal.SIGKILL)
            key, kind = events.get(timeout=2.0)
            vanished_s = time.monotonic() - t_kill
            assert (key, kind) == ("swarm/t1/alive/agent/a7", zenoh.SampleKind.DELETE)
            assert vanished_s < 2.0
        finally:
            stop(child)
            sub.undeclare()


# --------------------------------------------------------------------------- router


@pytest.mark.timeout(60)
def test_router_relays_between_clients_and_stops_on_sigterm() -> None:
    ep = endpoint()
    router = spawn(["-m", "protocol.router", "--insecure", "--listen", ep])
    try:
        assert read_line(router, timeout_s=20.0) == f"router listening on {ep}"
        client_cfg = ZenohConfig(mode="client", connect=[ep])
        with open_session(client_cfg) as a, open_session(client_cfg) as b:
            exchange_plan(a, b)
            # A second message type through the same router, the other way round.
            inbox = Inbox()
            sub = a.declare_subscriber(keys.state_key(SWARM, "a2"), inbox)
            pub = declare_stream_publisher(b, keys.state_key(SWARM, "a2"))
            wait_for(lambda: pub.matching_status, 10.0, "matching through the router")
            state = State(
                sender="a2",
                seq=9,
                stamp_ns=1,
                position_m=[1.0, 2.0, 3.0],
                velocity_m_s=[0.0, 0.5, 0.0],
                failsafe=False,
            )
            deadline = time.monotonic() + 10.0
            while inbox.items.empty() and time.monotonic() < deadline:
                pub.put(encode(state))
                time.sleep(0.05)
            assert inbox.get(timeout_s=2.0) == ("swarm/t1/agent/a2/state", state)
            sub.undeclare()
            # Stop the router while clients are still connected.
            router.send_signal(signal.SIGTERM)
            assert router.wait(timeout=5.0) == 0
    finally:
        stop(router)


@pytest.mark.timeout(60)
def test_client_reconnects_within_a_second_of_the_router_coming_back() -> None:
    """A client that lost its router retries every <= 1 s (protocol.session.RECONNECT_RETRY):
    with the router down 3.5 s, zenoh's own back-off (1, 2, 4 s) would reconnect about
    3.5 s after the router is back; ours within about 1 s."""
    ep = endpoint()
    router = spawn(["-m", "protocol.router", "--insecure", "--listen", ep])
    try:
        assert read_line(router, timeout_s=20.0) == f"router listening on {ep}"
        with open_session(ZenohConfig(mode="client", connect=[ep], lease_s=2.0)) as s:
            wait_for(lambda: bool(list(s.info.routers_zid())), 10.0, "connected to the router")
            stop(router)  # SIGKILL: the TCP link closes at once
            wait_for(lambda: not list(s.info.routers_zid()), 10.0, "router loss noticed")
            time.sleep(3.5)
            router = spawn(["-m", "protocol.router", "--insecure", "--listen", ep])
            assert read_line(router, timeout_s=20.0) == f"router listening on {ep}"
            back = time.monotonic()
            wait_for(lambda: bool(list(s.info.routers_zid())), 10.0, "reconnected")
            took = time.monotonic() - back
            assert took < 1.6, f"reconnected {took:.2f} s after the router was back"
    finally:
        stop(router)


@pytest.mark.timeout(60)
def test_router_sigint_exits_zero() -> None:
    ep = endpoint()
    router = spawn(["-m", "protocol.router", "--insecure", "--listen", ep])
    try:
        assert read_line(router, timeout_s=20.0).startswith("router listening on")
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=5.0) == 0
        assert router.stderr is not None
        warning = router.stderr.read()
        assert f"warning: --insecure: no access control: any client that reaches {ep}" in warning
    finally:
        stop(router)


@pytest.mark.timeout(60)
def test_router_fails_cleanly_when_port_is_taken() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        router = spawn(["-m", "protocol.router", "--insecure", "--listen",
                        f"tcp/127.0.0.1:{port}"])
        try:
            assert router.wait(timeout=20.0) == 2
            assert router.stderr is not None
            assert "cannot open zenoh session" in router.stderr.read()
        finally:
            stop(router)


def test_router_help_explains(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        router_main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--zenoh-listen ENDPOINTS, --listen ENDPOINTS" in out  # the services' spelling too
    assert "--zenoh-config FILE, --config FILE" in out
    assert "as clients (their --zenoh-connect <endpoint>)" in out and "--mode" not in out
    assert "(default: tcp/127.0.0.1:7447)" in out and "SIGTERM" in out


def test_router_refuses_to_run_open_unless_insecure(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Without --config, or with one that enables no access control, the router does not
    start: exit 2 and one error line naming the fix (--config from swarm credentials, or
    --insecure); the tests above start it with --insecure, which warns."""
    assert router_main(["--listen", endpoint()]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("swarm router: error: no access control (no --config): give --config "
                          "with the router.json5 of swarm credentials, or --insecure"), err
    open_conf = tmp_path / "open.json5"
    open_conf.write_text('{"mode": "router"}')
    assert router_main(["--config", str(open_conf), "--listen", endpoint()]) == 2
    assert f"no access control ({open_conf} enables none)" in capsys.readouterr().err


def test_router_rejects_bad_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    assert router_main(["--listen", "nonsense"]) == 2
    assert "invalid endpoint 'nonsense'" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_router_downsamples_each_listed_key_per_subscriber_and_leaves_others() -> None:
    ep = endpoint()
    slow = [keys.state_key(SWARM, "a0"), keys.state_key(SWARM, "a1")]
    fast = keys.state_key(SWARM, "a2")
    router = spawn(["-m", "protocol.router", "--insecure", "--listen", ep,
                    *[x for k in slow for x in ("--downsample", f"{k}=10")]])
    try:
        assert read_line(router, timeout_s=20.0) == "downsampling 2 keys (egress)"
        assert read_line(router, timeout_s=20.0) == f"router listening on {ep}"
        cfg = ZenohConfig(mode="client", connect=[ep])
        counts: dict[str, int] = {}
        lock = threading.Lock()

        def count(sample: zenoh.Sample) -> None:
            with lock:
                key = str(sample.key_expr)
                counts[key] = counts.get(key, 0) + 1

        with open_session(cfg) as pub_s, open_session(cfg) as sub_s:
            sub = sub_s.declare_subscriber(keys.all_states_key(SWARM), count)
            pubs = [declare_stream_publisher(pub_s, k) for k in [*slow, fast]]
            wait_for(lambda: all(p.matching_status.matching for p in pubs), 10.0, "matching")
            start = time.monotonic()
            sent = 0
            while time.monotonic() - start < 2.0:  # 50 Hz on every key for 2 s
                for p in pubs:
                    p.put(b"state")
                sent += 1
                time.sleep(0.02)
            time.sleep(0.3)
            sub.undeclare()
        elapsed = time.monotonic() - start
        with lock:
            got = dict(counts)
        assert sent >= 60, sent  # the loop itself kept about 50 Hz
        for k in slow:  # 10 Hz each, each key on its own clock (not 10 Hz shared)
            assert 0.6 * 10 * 2.0 <= got.get(k, 0) <= 10 * elapsed + 2, (k, got)
        assert got.get(fast, 0) >= 0.9 * sent, (fast, got, sent)  # not listed: all of them
    finally:
        stop(router)


@pytest.mark.parametrize("item", ["nokey", "=10", "k=0", "k=fast", "k=5000"])
def test_router_rejects_bad_downsample_items(item: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert router_main(["--listen", endpoint(), "--downsample", item]) == 2
    err = capsys.readouterr().err
    assert f"--downsample {item!r}" in err and "KEY=HZ" in err


def test_sessions_run_without_shared_memory_unless_asked() -> None:
    """zenoh's shared-memory transport is off (its watchdog thread woke every agent 20 times a
    second); ZenohConfig(shared_memory=True) turns it on."""
    off = ZenohConfig(mode="peer").to_zenoh()
    assert json.loads(off.get_json("transport/shared_memory/enabled")) is False
    on = ZenohConfig(mode="peer", shared_memory=True).to_zenoh()
    assert json.loads(on.get_json("transport/shared_memory/enabled")) is True
