"""The launcher starts the dashboard and shows its URL and token file; a base zenoh config file
(``--zenoh-config`` / ``$SWARM_ZENOH_CONFIG``) applies to a service's session (here
user/password authentication against a router that requires it), flags override it."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import pytest
import zenoh

from coordinator.swarm import AGENT_NICE, ROOT, Swarm, batch_prefix, free_port
from protocol.errors import ConfigError
from protocol.session import CONFIG_ENV, ZenohConfig, open_session


def test_launcher_starts_the_dashboard_and_prints_token_and_url(tmp_path: Path) -> None:
    """The token is generated into a file only its owner may read, whose path is shown;
    the token itself is in no log and on no command line."""
    with Swarm(f"d{uuid.uuid4().hex[:8]}", log_dir=tmp_path / "logs") as swarm:
        swarm.start_router()
        token_line, url = swarm.start_dashboard(0, timeout=60.0)
        token_file = swarm.log_dir / "dashboard.token"
        assert token_line == f"dashboard token (generated) in {token_file}"
        assert token_file.stat().st_mode & 0o777 == 0o600
        token = token_file.read_text().strip()
        assert len(token) >= 16
        assert url.startswith("dashboard listening on http://127.0.0.1:")
        argv = swarm.children["dashboard"].argv
        assert argv[:8] == [sys.executable, "-m", "dashboard", "--swarm-id", swarm.swarm_id,
                            "--zenoh-connect", swarm.endpoint, "--port"]
        assert token not in " ".join(argv)
        assert token not in (swarm.log_dir / "dashboard.log").read_text()
        address = url.split()[3]
        deadline = time.monotonic() + 20.0  # the socket is bound before uvicorn serves it
        while True:
            try:
                with urllib.request.urlopen(address, timeout=5) as page:
                    assert page.status == 200
                    break
            except urllib.error.URLError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)


@pytest.fixture
def auth_router(tmp_path: Path):
    """A router that requires user/password authentication (user agent, agent-secret)."""
    port = free_port()
    creds = tmp_path / "credentials.txt"
    creds.write_text("agent:agent-secret\n")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(creds)))
    with zenoh.open(conf):
        yield f"tcp/127.0.0.1:{port}"


def _client_file(tmp_path: Path, password: str, connect: str = "tcp/127.0.0.1:1") -> Path:
    path = tmp_path / "client.json5"
    path.write_text(
        "// client settings the flags do not carry\n"
        "{ mode: 'peer', connect: { endpoints: ['" + connect + "'] },\n"
        "  transport: { auth: { usrpwd: { user: 'agent', password: '" + password + "' } } } }\n")
    return path


def _roundtrip(session: zenoh.Session, key: str) -> bool:
    got = threading.Event()
    sub = session.declare_subscriber(key, lambda _s: got.set())
    try:
        for _ in range(20):
            session.put(key, b"x")
            if got.wait(0.1):
                return True
        return False
    finally:
        sub.undeclare()


# The autogroup of the calling process, or "-" where the kernel has none (no file, or an
# empty one, as in some sandboxes): the test and its probe child read it by the same code.
_AUTOGROUP_SRC = (
    "def autogroup():\n"
    "    try:\n"
    "        with open('/proc/self/autogroup', encoding='ascii') as f:\n"
    "            return (f.read().split() or ['-'])[0]\n"
    "    except OSError:\n"
    "        return '-'\n")
_scope: dict[str, object] = {}
exec(_AUTOGROUP_SRC, _scope)
_autogroup = _scope["autogroup"]


def test_agents_run_nicer_than_the_world_and_every_thread_has_it(tmp_path: Path) -> None:
    """swarm up's agents run at a lower CPU priority than the router and sim (AGENT_NICE),
    under SCHED_BATCH (AGENT_SCHED): both are set before the interpreter starts, so threads
    started later have them.
    Every child is in the launcher's session (and so its autogroup, where Linux has them):
    the kernel shares the CPU equally between sessions' groups whatever the niceness, so a
    session per child made the nice value meaningless. Each has its own process group."""
    probe = (_AUTOGROUP_SRC + "import os, threading; out = []; t = threading.Thread("
             "target=lambda: out.extend((os.getpriority(os.PRIO_PROCESS, "
             "threading.get_native_id()), os.sched_getscheduler(threading.get_native_id()))))"
             "; t.start(); t.join()\n"
             "print('nice', os.nice(0), out[0], 'policy', os.sched_getscheduler(0), out[1], "
             "'sid', os.getsid(0), 'own-group', "
             "os.getpgid(0) == os.getpid(), 'autogroup', autogroup(), flush=True)")
    with Swarm(f"n{uuid.uuid4().hex[:8]}", log_dir=tmp_path / "logs") as swarm:
        base = os.nice(0)
        niced = swarm.spawn("niced", ["-c", probe], nice=AGENT_NICE, batch=True)
        plain = swarm.spawn("plain", ["-c", probe])
        want = min(19, base + AGENT_NICE)
        same = f"sid {os.getsid(0)} own-group True autogroup {_autogroup()}"
        normal = os.sched_getscheduler(0)
        # SCHED_BATCH where this kernel grants it (a sandbox may refuse: then normal, warned)
        batch = os.SCHED_BATCH if batch_prefix() else normal
        assert niced.wait_for_line(re.compile("^nice"), 30.0) == f"nice {want} {want} policy {batch} {batch} {same}"
        assert plain.wait_for_line(re.compile("^nice"), 30.0) == \
            f"nice {base} {base} policy {normal} {normal} {same}"


_SLOW_EXIT = ("import signal, sys, time\n"
              "signal.signal(signal.SIGTERM, lambda *_: (time.sleep(1.0), sys.exit(3)))\n"
              "print('up', flush=True)\n"
              "while True: time.sleep(0.1)\n")
_DEAF = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
         "print('up', flush=True)\nwhile True: time.sleep(0.1)\n")


def test_a_group_stops_at_once_and_the_deaf_are_killed(tmp_path: Path) -> None:
    """Swarm.stop_group signals every child before waiting for any (four that each take 1 s
    to exit take about 1 s, not 4), and kills one that ignores SIGTERM at the timeout."""
    with Swarm(f"g{uuid.uuid4().hex[:8]}", log_dir=tmp_path / "logs") as swarm:
        slow = [swarm.spawn(f"agent-s{i}", ["-c", _SLOW_EXIT]) for i in range(4)]
        deaf = swarm.spawn("sim", ["-c", _DEAF])
        for c in [*slow, deaf]:
            c.wait_for_line("up", 30.0)
        assert swarm.flight_names() == ["agent-s0", "agent-s1", "agent-s2", "agent-s3", "sim"]
        t0 = time.monotonic()
        swarm.stop_group(["agent-s0", "agent-s1", "agent-s2", "agent-s3", "nobody"], 5.0)
        took = time.monotonic() - t0
        assert [c.wait(1.0) for c in slow] == [3, 3, 3, 3]
        assert took < 3.0, took
        t0 = time.monotonic()
        swarm.stop_group(["sim"], 1.0)
        assert deaf.wait(1.0) == -9 and 0.9 < time.monotonic() - t0 < 5.0


def test_agents_run_normal_with_a_warning_where_sched_batch_is_refused(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import coordinator.swarm as swarm_mod

    false = shutil.which("false")
    assert false is not None
    monkeypatch.setattr(swarm_mod.shutil, "which", lambda name: false)  # "chrt" that refuses
    assert swarm_mod.batch_prefix.__wrapped__() == ()
    assert "SCHED_BATCH is not available here" in capsys.readouterr().err


def test_swarm_up_rejects_a_bad_agent_nice(capsys: pytest.CaptureFixture[str]) -> None:
    from coordinator.launcher import main as up_main

    assert up_main(["paper-4", "--agent-nice", "25"]) == 2
    assert "--agent-nice: 25 outside 0..19" in capsys.readouterr().err


def test_client_with_a_config_file_connects_and_flags_override_it(
        tmp_path: Path, auth_router: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(CONFIG_ENV, raising=False)
    # The file's mode and (wrong) endpoint are overridden by the flags; its auth applies.
    good = _client_file(tmp_path, "agent-secret")
    cfg = ZenohConfig.from_cli("client", None, auth_router, config_file=str(good))
    with open_session(cfg) as session:
        assert list(session.info.routers_zid())
        assert _roundtrip(session, "swarm/cfg/test")
    # Without the file (no credentials) the router refuses the client.
    with pytest.raises(ConfigError):
        with open_session(ZenohConfig(mode="client", connect=[auth_router])):
            pass
    # $SWARM_ZENOH_CONFIG is the default file.
    monkeypatch.setenv(CONFIG_ENV, str(good))
    with open_session(ZenohConfig(mode="client", connect=[auth_router])) as session:
        assert list(session.info.routers_zid())
    # A missing file is a clear error.
    with pytest.raises(ConfigError, match="no such file"):
        ZenohConfig(mode="client", connect=[auth_router],
                    config_file=str(tmp_path / "nope.json5")).to_zenoh()


def test_services_accept_zenoh_config(tmp_path: Path, auth_router: str) -> None:
    """`swarm agent --zenoh-config FILE` reaches the authenticating router: it claims an id
    there, which needs a working session."""
    good = _client_file(tmp_path, "agent-secret")
    env = {k: v for k, v in os.environ.items() if k != CONFIG_ENV}
    env["PYTHONPATH"] = str(ROOT)
    base = [sys.executable, "-m", "agent", "--id", "auto", "--scenario", "paper-4",
            "--swarm-id", f"c{uuid.uuid4().hex[:8]}", "--zenoh-connect", auth_router,
            "--claim-timeout", "5", "--no-wait"]
    proc = subprocess.Popen([*base, "--zenoh-config", str(good)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("claimed agent id a0"), first
    finally:
        proc.terminate()
        proc.wait(20)


def test_flight_cpu_is_what_each_role_used_between_two_snapshots() -> None:
    from coordinator.launcher import cpu_s, flight_cpu

    first = {"agent-a0": 1.0, "agent-a1": 2.0, "sim": 5.0, "router": 1.0, "coordinator": 0.5}
    last = {"agent-a0": 1.4, "agent-a1": 2.2, "sim": 6.0, "router": 1.5, "coordinator": 0.6,
            "agent-late": 9.0}  # not in the first snapshot: not counted
    cpu = flight_cpu(first, last, 10.0, 0.2)
    # agents: 0.6 s of CPU in 10 s; each used 0.3 s over 50 periods: 6 ms a period
    assert cpu["agents_cores"] == pytest.approx(0.06)
    assert cpu["agent_ms_per_period"] == pytest.approx(6.0)
    assert cpu["sim_cores"] == pytest.approx(0.1) and cpu["router_cores"] == pytest.approx(0.05)
    assert cpu["total_cores"] == pytest.approx(0.22)
    assert flight_cpu(first, last, 0.0, 0.2) == {"window_s": 0.0}
    # this process's own CPU, as /proc counts it, grows as it works
    before = cpu_s(os.getpid())
    end = time.process_time() + 0.1
    while time.process_time() < end:
        pass
    after = cpu_s(os.getpid())
    assert before is not None and after is not None and after - before >= 0.05
    assert cpu_s(2 ** 22 + 12345) is None  # no such process
