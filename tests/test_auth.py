"""Authentication and access control (protocol.auth): the generated files, and a router
with the generated ACL in network namespaces, where a client without credentials can
neither publish nor subscribe, an agent cannot publish under another agent's id, and the
plan relay passes on only datagrams their members signed on their own keys."""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from coordinator.swarm import free_port
from faults.netns import Testbed, missing_requirements
from protocol import keys
from protocol.auth import (
    OBSERVER,
    Credentials,
    TlsFiles,
    agent_user,
    main,
    publisher,
    write_bundle,
)
from protocol.errors import ConfigError, ProtocolError
from protocol.session import ZenohConfig

SW = "au"
IDS = ["a0", "a1", "a2"]
N = 20


def test_bundle_files_are_private_and_parse_as_zenoh_configs(tmp_path: Path) -> None:
    creds = Credentials.generate(SW, IDS, vehicle_state=["a2"])
    bundle = write_bundle(creds, tmp_path / "b", ["tcp/0.0.0.0:7447"], ["tcp/router:7447"])
    assert stat.S_IMODE(bundle.folder.stat().st_mode) == 0o700
    files = sorted(bundle.folder.iterdir())
    # a client file and a plan key per user (services, agents)
    assert len(files) == 4 + 2 * len(creds.users) == 4 + 2 * (5 + 3)
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    from protocol.plan_keys import load_member_key, load_relay_key, member_key

    relay_key = load_relay_key(str(bundle.plan_key))
    for user in creds.users:  # each its own key, derived from the relay's
        assert load_member_key(str(bundle.member_plan_key(user)), expect=user) == (
            user, member_key(relay_key, user))
    assert len({member_key(relay_key, u) for u in creds.users}) == len(creds.users)
    lines = bundle.dictionary.read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == sorted(creds.users)
    assert len({p for p in creds.passwords.values()}) == len(creds.users)  # all distinct
    assert len(bytes.fromhex(bundle.plan_key.read_text())) == 32
    router = zenoh.Config.from_file(str(bundle.router))
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    acl = json.loads(router.get_json("access_control"))
    by_id = {r["id"]: r for r in acl["rules"]}
    assert by_id["agent-a0-publish"]["key_exprs"] == [
        f"swarm/{SW}/agent/a0/{t}"
        for t in ("plan", "setpoint", "trajectory", "telemetry", "inputs")]
    assert "recorder-publish" not in by_id and "recorder-tokens" not in by_id  # reads only
    assert f"swarm/{SW}/agent/a2/state" in by_id["agent-a2-publish"]["key_exprs"]
    assert not any("state" in k for k in by_id["agent-a1-publish"]["key_exprs"])
    vehicle = json.loads(zenoh.Config.from_file(str(bundle.vehicle_router))
                         .get_json("access_control"))
    assert vehicle["default_permission"] == "deny"
    grants = {r["id"]: r["key_exprs"] for r in vehicle["rules"]}
    assert grants == {"members-read": [f"swarm/{SW}/**"], "members-receive": [f"swarm/{SW}/**"],
                      "batcher-interest": ["swarm/*/agent/*/plan"],  # a declaration only
                      **{f"agent-{a}-publish": [f"swarm/{SW}/agent/{a}/trajectory",
                                                f"swarm/{SW}/agent/{a}/setpoint"] for a in IDS}}
    assert bundle.env("sim")["SWARM_VEHICLE_CONFIG"] == str(bundle.vehicle_router)
    assert "SWARM_VEHICLE_CONFIG" not in bundle.env("agent-a0")
    for user in creds.users:
        conf = zenoh.Config.from_file(str(bundle.client(user)))
        assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == user
        # the services' flags are written over it
        ZenohConfig(mode="client", connect=["tcp/127.0.0.1:1"],
                    config_file=str(bundle.client(user))).to_zenoh()
    with pytest.raises(ConfigError):
        bundle.client("agent-a9")


def test_publisher_of_every_key_and_bad_inputs() -> None:
    assert publisher(keys.plan_key(SW, "a1")) == agent_user("a1") == "agent-a1"
    assert publisher(keys.telemetry_key(SW, "a0")) == "agent-a0"
    assert publisher(keys.state_key(SW, "a0")) == "sim"
    assert publisher(keys.truth_key(SW)) == "sim"
    assert publisher(keys.mission_key(SW, "a0")) == "coordinator"
    assert publisher(keys.control_key(SW)) == "coordinator"
    with pytest.raises(ProtocolError):
        publisher(keys.plan_batch_key(SW))
    with pytest.raises(ConfigError):
        Credentials.generate(SW, ["a0", "a0"])
    with pytest.raises(ConfigError):
        Credentials.generate(SW, ["a0"], vehicle_state=["a5"])


def test_swarm_credentials_command_writes_a_tls_bundle(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "secrets"
    rc = main(["paper-4", "--out", str(out), "--swarm-id", "field", "--listen",
               "tls/0.0.0.0:7447", "--connect", "tls/10.0.0.1:7447", "--tls-dir",
               "/etc/swarm/tls", "--install-dir", "/etc/swarm/auth"])
    assert rc == 0, capsys.readouterr().err
    assert "4 agents, 9 users" in capsys.readouterr().out
    router = zenoh.Config.from_file(str(out / "router.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(router.get_json("transport/auth/usrpwd/dictionary_file")) == \
        "/etc/swarm/auth/credentials.txt"
    tls = json.loads(router.get_json("transport/link/tls"))
    assert tls["listen_certificate"] == "/etc/swarm/tls/router-cert.pem"
    client = zenoh.Config.from_file(str(out / "client-agent-a3.json5"))
    assert json.loads(client.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(client.get_json("transport/link/tls/root_ca_certificate")) == \
        "/etc/swarm/tls/ca.pem"
    assert main(["paper-4", "--out", str(tmp_path / "x"), "--vehicle-state", "a9"]) == 2


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_tls_bundle_with_openssl_certificates_carries_plans(tmp_path: Path) -> None:
    """The certificates made as deploy/README.md says, a bundle with --tls-dir: over
    tls/127.0.0.1 agent a0's N plans arrive, its puts on a1's key do not."""
    tls = tmp_path / "tls"
    tls.mkdir()
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    _openssl("req", "-x509", *ec, "-days", "2", "-subj", "/CN=swarm CA", "-keyout",
             "ca-key.pem", "-out", "ca.pem", cwd=tls)
    _openssl("req", *ec, "-subj", "/CN=ground", "-keyout", "router-key.pem", "-out",
             "router.csr", cwd=tls)
    (tls / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
             "-CAcreateserial", "-days", "2", "-extfile", "san.ext", "-out", "router-cert.pem",
             cwd=tls)
    ep = f"tls/127.0.0.1:{free_port()}"
    files = TlsFiles(str(tls / "ca.pem"), str(tls / "router-cert.pem"),
                     str(tls / "router-key.pem"))
    bundle = write_bundle(Credentials.generate(SW, IDS), tmp_path / "auth", [ep], [ep],
                          tls=files)

    def client(user: str) -> zenoh.Session:
        return zenoh.open(ZenohConfig(mode="client", connect=[ep],
                                      config_file=str(bundle.client(user))).to_zenoh())

    got: list[str] = []
    with zenoh.open(zenoh.Config.from_file(str(bundle.router))), client(OBSERVER) as obs, \
            client(agent_user("a0")) as a0:
        obs.declare_subscriber(f"swarm/{SW}/**", lambda smp: got.append(str(smp.key_expr)))
        pub = a0.declare_publisher(keys.plan_key(SW, "a0"))
        for _ in range(50):  # bounded: until the route exists
            if pub.matching_status.matching:
                break
            time.sleep(0.1)
        for _ in range(N):
            a0.put(keys.plan_key(SW, "a1"), b"spoof")
            pub.put(b"plan")
        deadline = time.monotonic() + 5.0
        while len(got) < N and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
    print(f"over TLS: {got.count(keys.plan_key(SW, 'a0'))} of {N} own plans, "
          f"{got.count(keys.plan_key(SW, 'a1'))} of {N} spoofed")
    assert got.count(keys.plan_key(SW, "a0")) == N and len(got) == N


# --------------------------------------------------------------------------- in namespaces

_net_why = missing_requirements()

#: runs in a testbed host (nothing outside the testbed can reach it). Zenoh: open a session
#: as the config file says (exit 3 if it cannot), then publish N puts on KEY ("pub") or
#: count what arrives on KEY for S seconds ("sub"). Plan datagrams: "dgrecv" drains a link
#: for S seconds and counts the payloads by their prefix; "dgsend" sends N signed, N forged
#: (another key), N unsigned datagrams on KEY, and N signed by the member whose key file is
#: argv[5] (not KEY's agent). Each logs in to the relay with its own plan key file.
PROBE = """
import collections, json, secrets, sys, time, zenoh
mode, arg, key, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
if mode.startswith("dg"):
    from protocol.datagram import TAG_BYTES, DatagramLink, pack, parse_hostport, unpack
    from protocol.plan_keys import load_member_key
    relay, (member, secret) = parse_hostport(arg), load_member_key()
    if mode == "dgrecv":
        link = DatagramLink(relay, copies=1)
        link.hello()
        print("hello sent", flush=True)
        got, end = collections.Counter(), time.monotonic() + float(sys.argv[5])
        while time.monotonic() < end:
            for d in link.drain():
                got[unpack(d).payload.split(b"-")[0].decode()] += 1
            time.sleep(0.01)
        print("datagrams", json.dumps(got), "unverified", link.unverified, flush=True)
    else:
        good = DatagramLink(relay, copies=1)
        forger = DatagramLink(relay, copies=1, member=(member, secrets.token_bytes(32)))
        other = DatagramLink(relay, copies=1, member=load_member_key(sys.argv[5]))
        for i in range(n):
            forger.send(key, f"forged-{i}".encode())
            unsigned = pack(member, key, f"unsigned-{i}".encode(), secret, i)[:-TAG_BYTES]
            forger._sock.sendto(unsigned, relay)
            other.send(key, f"foreign-{i}".encode())
            good.send(key, f"signed-{i}".encode())
            time.sleep(0.005)
        captured = good._pack(key, b"replay-0")  # sent by a0, then again from elsewhere
        good._sendto(captured)
        time.sleep(0.05)
        forger._sock.sendto(captured, relay)
        print("sent", n, flush=True)
    sys.exit(0)
try:
    s = zenoh.open(zenoh.Config.from_file(arg))
except zenoh.ZError as exc:
    print("open failed:", str(exc)[:80], flush=True)
    sys.exit(3)
print("session open", flush=True)
if mode == "pub":
    pub = s.declare_publisher(key)
    time.sleep(1.0)
    for i in range(n):
        pub.put(str(i).encode())
        time.sleep(0.01)
    time.sleep(0.5)
    print("published", n, flush=True)
else:
    got = collections.Counter()
    sub = s.declare_subscriber(key, lambda smp: got.update([str(smp.key_expr)]))
    print("subscribed", flush=True)
    time.sleep(float(sys.argv[5]))
    print("received", json.dumps(got), flush=True)
s.close()
"""


def _anonymous(endpoint: str, user: str | None = None,
               password: str | None = None) -> dict[str, Any]:
    conf: dict[str, Any] = {"mode": "client", "connect": {"endpoints": [endpoint],
                                                         "timeout_ms": 3000},
                            "scouting": {"multicast": {"enabled": False}}}
    if user is not None:
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return conf


def _last_json(proc: Any, prefix: str) -> dict[str, int]:
    line = next(ln for ln in reversed(proc.lines()) if ln.startswith(prefix))
    return dict(json.loads(line[len(prefix):].split(" unverified")[0]))


@pytest.mark.net
@pytest.mark.timeout(240)
@pytest.mark.skipif(_net_why is not None, reason=_net_why or "")
def test_router_acl_in_namespaces_shuts_out_strangers_and_spoofers() -> None:
    """A router with the generated ACL and plan relay in one namespace, clients in others.
    (a) no credentials, a wrong password, an unknown user: no session, so none of their N
    puts reach a valid subscriber, and they receive none of a valid publisher's N puts;
    (b) agent a0 on a1's plan key: 0 of N arrive, on its own key N of N; (c) the relay
    forwards a0's N signed datagrams and drops the 2 N forged and unsigned ones and the N
    that a1 signed with its own key on a0's."""
    from faults.harness import child_env
    from protocol.auth import PLAN_KEY_ENV

    with Testbed(["router", "agent", "stranger", "watch"], prefix="swau") as tb:
        rip = tb.host("router").ip
        endpoint = f"tcp/{rip}:7447"
        work = tb.tmpdir()
        bundle = write_bundle(Credentials.generate(SW, IDS), work / "auth", [endpoint],
                              [endpoint])
        env = child_env({PLAN_KEY_ENV: str(bundle.plan_key)})

        def probe(host: str, *args: object, user: str = OBSERVER) -> Any:
            own = {PLAN_KEY_ENV: str(bundle.member_plan_key(user))}
            return tb.host(host).popen([sys.executable, "-c", PROBE, *map(str, args)],
                                       name=f"{host}-{args[0]}", env={**env, **own})

        router = tb.host("router").popen(
            [sys.executable, "-m", "protocol.router", "--config", str(bundle.router),
             "--plan-relay", f"{rip}:7449"], name="router", env=env)
        router.wait_for_line("router listening", timeout=30)
        plan_a0, plan_a1 = keys.plan_key(SW, "a0"), keys.plan_key(SW, "a1")
        watch = probe("watch", "sub", bundle.client(OBSERVER), f"swarm/{SW}/**", 0, 14)
        watch.wait_for_line("subscribed", timeout=30)

        strangers = []
        for name, conf in {"none": _anonymous(endpoint),
                           "wrong-password": _anonymous(endpoint, "agent-a0", "not-it"),
                           "unknown-user": _anonymous(endpoint, "mallory", "x" * 32)}.items():
            f = work / f"{name}.json5"
            f.write_text(json.dumps(conf))
            strangers += [(name, probe("stranger", "pub", f, plan_a1, N)),
                          (name, probe("stranger", "sub", f, f"swarm/{SW}/**", 0, 6))]
        a0 = bundle.client(agent_user("a0"))
        own, spoof = probe("agent", "pub", a0, plan_a0, N), probe("agent", "pub", a0, plan_a1, N)
        for name, p in strangers:
            assert p.wait(timeout=60) == 3, (name, p.lines())
            assert not any(ln.startswith(("received", "published")) for ln in p.lines())
        assert own.wait(timeout=60) == 0 and spoof.wait(timeout=60) == 0
        assert watch.wait(timeout=60) == 0
        got = _last_json(watch, "received ")
        print(f"observer received: a0's own plan key {got.get(plan_a0, 0)} of {N}; a1's plan "
              f"key {got.get(plan_a1, 0)} of {4 * N} (N from a0, N from each of 3 strangers)")
        assert got.get(plan_a0, 0) == N and got.get(plan_a1, 0) == 0
        assert set(got) == {plan_a0}

        recv = probe("watch", "dgrecv", f"{rip}:7449", plan_a0, N, 5)
        recv.wait_for_line("hello sent", timeout=30)
        time.sleep(0.5)
        send = probe("agent", "dgsend", f"{rip}:7449", plan_a0, N,
                     bundle.member_plan_key(agent_user("a1")), user=agent_user("a0"))
        assert send.wait(timeout=60) == 0 and recv.wait(timeout=60) == 0
        got_dg = _last_json(recv, "datagrams ")
        print(f"plan relay delivered: signed {got_dg.get('signed', 0)} of {N}, forged "
              f"{got_dg.get('forged', 0)} of {N}, unsigned {got_dg.get('unsigned', 0)} of {N}, "
              f"a1's on a0's key {got_dg.get('foreign', 0)} of {N}, a0's datagram sent again "
              f"from another address {got_dg.get('replay', 0) - 1} of 1")
        assert got_dg == {"signed": N, "replay": 1}
        assert router.stop() == 0
        stats = next(ln for ln in router.lines() if ln.startswith("plan relay stopped"))
        # the unsigned ones are too short to be frames; the forged ones fail their tag
        assert (f"forwarded={N + 1} dropped={3 * N + 1} unverified={N} foreign={N} replayed=1"
                in stats), stats


def test_swarm_router_admits_its_users_and_a_claim_finds_the_id_of_its_credentials(
        tmp_path: Path) -> None:
    """A Swarm's router with credentials for a0..a2: agent-a2's credentials name id a2,
    which `--id auto` then claims; a Swarm on that router as an external one (--router,
    --credentials) logs its children in with the same files."""
    from coordinator.swarm import Swarm
    from protocol.auth import credential_agent_id
    from protocol.claim import claim_agent_id
    from protocol.session import open_session

    with Swarm(f"c{time.time_ns() % 10**8}", log_dir=tmp_path / "logs") as swarm:
        swarm.start_router(agent_ids=IDS)
        assert swarm.auth is not None
        assert stat.S_IMODE(swarm.auth.folder.stat().st_mode) == 0o700
        assert credential_agent_id(swarm.client_config(agent_user("a2"))) == "a2"
        assert credential_agent_id(swarm.client_config("sim")) is None
        with open_session(swarm.client_config(agent_user("a2"))) as s:
            t0 = time.monotonic()
            claim = claim_agent_id(s, swarm.swarm_id, ["a2"], timeout_s=20)
            print(f"agent-a2 claimed {claim.agent_id} in {time.monotonic() - t0:.1f} s")
            assert claim.agent_id == "a2"
            claim.release()
        outside = Swarm(swarm.swarm_id, connect=swarm.endpoint, log_dir=tmp_path / "o",
                        credentials=swarm.auth.folder)
        assert outside.client_config("sim").config_file == str(swarm.auth.folder /
                                                                "client-sim.json5")
        assert outside.open_session() is not None  # the observer logs in
        outside.close()
        with pytest.raises(ConfigError):
            swarm.client_config("agent-a7")


def test_swarm_router_drops_a_message_over_its_limit_and_keeps_the_link(
        tmp_path: Path) -> None:
    """An agent's payloads one byte under and one kilobyte over the router's limit on its
    own plan key: the observer gets the small ones before and after, never the large one;
    the generated configs carry the same limit for zenohd."""
    from coordinator.swarm import Swarm
    from protocol.auth import ROUTER_MAX_MESSAGE_BYTES, router_config
    from protocol.session import open_session

    conf = router_config(Credentials.generate(SW, IDS), "d.txt", ["tcp/127.0.0.1:1"])
    assert conf["transport"]["link"]["rx"]["max_message_size"] == ROUTER_MAX_MESSAGE_BYTES
    got: list[int] = []
    with Swarm(f"m{time.time_ns() % 10**8}", log_dir=tmp_path / "logs") as swarm:
        swarm.start_router(agent_ids=IDS)
        key = keys.plan_key(swarm.swarm_id, "a0")
        with open_session(swarm.client_config(OBSERVER)) as obs, \
                open_session(swarm.client_config(agent_user("a0"))) as pub:
            sub = obs.declare_subscriber(key, lambda s: got.append(len(s.payload.to_bytes())))
            time.sleep(0.5)
            sizes = [10, ROUTER_MAX_MESSAGE_BYTES - 1024, ROUTER_MAX_MESSAGE_BYTES + 1024, 20]
            for size in sizes:
                pub.put(key, b"x" * size)
                time.sleep(0.3)
            assert _wait(lambda: len(got) >= 3, 5.0)
            sub.undeclare()
    print(f"sent {sizes}, received {got}")
    assert got == [sizes[0], sizes[1], sizes[3]]


# --------------------------------------------------------------------------- vehicle link

def _wait(pred: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.05)
    return bool(pred())


def test_vehicle_link_lets_each_agent_command_only_its_own_drone(tmp_path: Path) -> None:
    """The sim (SimProcess) with its vehicle link router on the bundle's
    router-vehicle.json5, on loopback: without credentials, with a wrong password or as an
    unknown user no session opens; agent-a0 gets its N setpoints and N trajectories to
    drone a0 and its drone's states, and 0 of its N setpoints and N trajectories on a1's
    keys (sent as a1) reach the sim, nor N states it puts on a0's state key."""
    import numpy as np

    from protocol.auth import vehicle_link_config
    from protocol.codec import encode
    from protocol.messages import Plan, PlanStatus, Setpoint
    from protocol.scenario import resolve_scenario
    from protocol.sequence import seq_origin
    from sim.process import SimConfig, SimProcess

    scenario = resolve_scenario("paper-4")
    ids = [a.id for a in scenario.agents]
    bundle = write_bundle(Credentials.generate(SW, ids), tmp_path / "auth",
                          ["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:1"])
    ep = f"tcp/127.0.0.1:{free_port()}"
    peer = ZenohConfig(mode="peer", config_file=str(bundle.client(OBSERVER)))
    with zenoh.open(vehicle_link_config([ep], str(bundle.vehicle_router))) as link, \
            zenoh.open(peer.to_zenoh()) as main_session:
        sim = SimProcess(SimConfig(scenario="paper-4", swarm=SW), scenario, main_session,
                         vehicle_session=link)
        for user, password in ((None, None), ("agent-a0", "not-it"), ("mallory", "x" * 32)):
            with pytest.raises(zenoh.ZError):
                zenoh.open(zenoh.Config.from_json5(json.dumps(_anonymous(ep, user,
                                                                          password))))
        a0 = zenoh.open(ZenohConfig(mode="client", connect=[ep],
                                    config_file=str(bundle.client(agent_user("a0")))).to_zenoh())
        states: list[bytes] = []
        a0.declare_subscriber(keys.state_key(SW, "a0"),
                              lambda smp: states.append(smp.payload.to_bytes()))
        pubs = {(a, kind): a0.declare_publisher(key(SW, a)) for a in ("a0", "a1")
                for kind, key in (("sp", keys.setpoint_key), ("traj", keys.trajectory_key))}
        assert _wait(lambda: all(p.matching_status.matching for p in pubs.values()), 5.0)
        now_ns = time.time_ns()
        seq0 = seq_origin(now_ns / 1e9)
        for a in ("a0", "a1"):
            start = np.asarray(scenario.agents[ids.index(a)].start, dtype=float)
            for i in range(N):
                pubs[a, "sp"].put(encode(Setpoint(
                    sender=a, seq=seq0 + i, stamp_ns=now_ns, position_m=start,
                    velocity_m_s=np.zeros(3), accel_m_s2=np.zeros(3))))
                time.sleep(0.005)
        assert _wait(lambda: sim.setpoints >= N, 5.0)
        for a in ("a0", "a1"):
            start = np.asarray(scenario.agents[ids.index(a)].start, dtype=float)
            for i in range(N):
                pubs[a, "traj"].put(encode(Plan(
                    sender=a, seq=seq0 + N + i, stamp_ns=time.time_ns(),
                    ctrl_pts_m=np.tile(start, (6, 1)), t0_ns=time.time_ns(), horizon_s=3.0,
                    degree=3, r_safe_m=0.4, v_max_mps=1.7, status=PlanStatus.OK)))
                sim._drain_trajectories()
                time.sleep(0.005)
        a1 = zenoh.open(ZenohConfig(mode="client", connect=[ep],
                                    config_file=str(bundle.client(agent_user("a1")))).to_zenoh())
        for _ in range(N):  # agent a1 fakes a0's drone state and commands it
            a1.put(keys.state_key(SW, "a0"), b"forged state")
            a1.put(keys.setpoint_key(SW, "a0"), b"forged setpoint")
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            sim._drain_trajectories()
            time.sleep(0.05)
        for _ in range(10):
            sim._publish_states(time.time())
        assert _wait(lambda: len(states) >= 5, 5.0)
        flown = dict(zip(ids, sim.flown.tolist(), strict=True))
        forged = states.count(b"forged state")
        print(f"vehicle link: a0's own {sim.setpoints} of {N} setpoints and "
              f"{sim.trajectories} of {N} trajectories delivered, 0 of N each on a1's keys "
              f"(sent as a1); drones flown {flown}; a0 received {len(states) - forged} of its "
              f"drone's states from the sim and {forged} of {N} forged by agent a1; "
              f"{sim.drops.total} samples reached the sim's codec and were dropped")
        assert sim.setpoints == N and sim.trajectories == N
        assert flown == {a: a == "a0" for a in ids}
        assert sim.drops.total == 0  # denied at the router: nothing reached the codec
        assert forged == 0 and len(states) >= 5
        sim.close()
        a0.close()
        a1.close()


def test_swarm_sim_serves_its_vehicle_link_with_the_runs_credentials(tmp_path: Path) -> None:
    """A Swarm's sim with --vehicle-listen takes the vehicle link's config from its bundle
    environment: agent-a0 (its client file) receives its drone's states there, a client
    without credentials cannot connect."""
    from coordinator.swarm import Swarm

    ep = f"tcp/127.0.0.1:{free_port()}"
    with Swarm(f"v{time.time_ns() % 10**8}", log_dir=tmp_path / "logs") as swarm:
        swarm.start_router(agent_ids=["a0", "a1", "a2", "a3"])
        sim = swarm.start_sim("paper-4", ["--vehicle-listen", ep])
        sim.wait_for_line("sim ready", 60)
        assert swarm.auth is not None
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_json5(json.dumps(_anonymous(ep))))
        got: list[str] = []
        conf = ZenohConfig(mode="client", connect=[ep],
                           config_file=str(swarm.auth.client(agent_user("a0"))))
        with zenoh.open(conf.to_zenoh()) as a0:
            a0.declare_subscriber(keys.state_key(swarm.swarm_id, "a0"),
                                  lambda smp: got.append(str(smp.key_expr)))
            assert _wait(lambda: len(got) >= 10, 10.0)
        print(f"agent-a0 on the sim's vehicle link: {len(got)} states of its drone")


def test_sim_refuses_a_vehicle_link_without_access_control(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from protocol.auth import VEHICLE_CONFIG_ENV
    from sim.process import main as sim_main

    monkeypatch.delenv(VEHICLE_CONFIG_ENV, raising=False)
    argv = ["paper-4", "--vehicle-listen", f"tcp/127.0.0.1:{free_port()}",
            "--zenoh-mode", "peer"]
    assert sim_main(argv) == 2
    err = capsys.readouterr().err
    assert f"--vehicle-listen needs the vehicle link's access control: set {VEHICLE_CONFIG_ENV}" \
        in err and err.count("\n") == 1, err
    open_file = tmp_path / "open.json5"
    open_file.write_text(json.dumps({"mode": "router"}))
    monkeypatch.setenv(VEHICLE_CONFIG_ENV, str(open_file))
    assert sim_main(argv) == 2
    assert "no access control" in capsys.readouterr().err
