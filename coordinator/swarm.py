"""The swarm's processes on this machine: :class:`Swarm` starts a Zenoh router, the sim, the
coordinator, agents and the dashboard as child processes (each a
:class:`protocol.processes.ManagedProcess` in its own process group), waits for them on real
signals (ready lines, liveliness tokens) and stops every one of them on exit. ``swarm up``
(:mod:`coordinator.launcher`), the multi-process tests and the benches use it.

The router runs with authentication and an access control list made for the run
(:mod:`protocol.auth`): each child logs in as its own user with the files of a 0700 folder
``auth/`` in the log folder, named in its environment, never on its command line.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from protocol import keys
from protocol.auth import (
    CREDENTIALS_ENV,
    OBSERVER,
    Bundle,
    Credentials,
    agent_user,
    write_bundle,
)
from protocol.errors import SwarmError
from protocol.processes import ManagedProcess
from protocol.session import ZenohConfig

__all__ = ["AGENT_NICE", "AGENT_SCHED", "ROOT", "Swarm", "batch_prefix", "free_port",
           "mavsdk_agent_args"]

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def mavsdk_agent_args(scenario: Any, agent_id: str, base_port: int = 14540,
                      end_action: str = "land", origin_by_hand: bool = False) -> list[str]:
    """The agent flags that fly drone ``agent_id`` of ``scenario`` (a
    :class:`protocol.scenario.Scenario`) through MAVSDK against ``swarm sim --mavlink``: its
    endpoint (UDP ``base_port + i``) and the takeoff that lifts it from the bounds' floor to
    its start's height. The agent finds its vehicle's NED origin from GPS;
    ``origin_by_hand`` sets it instead to the sim's default (under its start, on the floor)."""
    ids = [a.id for a in scenario.agents]
    i = ids.index(agent_id)
    x, y, z = (float(v) for v in scenario.agents[i].start)
    floor = float(scenario.bounds_min[2])
    origin = [f"--origin={x:g},{y:g},{floor:g}"] if origin_by_hand else []
    return ["--vehicle", "mavsdk", "--mavlink", f"udpin://127.0.0.1:{base_port + i}", *origin,
            "--takeoff-alt", f"{max(0.0, z - floor):g}", "--end-action", end_action]


NICE = shutil.which("nice")
#: ``swarm up`` runs agents this much nicer than the router, sim and coordinator: on one
#: machine the plant and the network must not slow down when the agents need more CPU than
#: there is (on real drones they run on other computers). Overloaded, the agents then fall
#: behind, which their periods, their plans' ages and the sim's failsafe brakes show, while
#: the world keeps real time.
AGENT_NICE = 10
#: ``swarm up`` runs agents under this Linux scheduling policy: ``batch`` (SCHED_BATCH) marks
#: them as throughput work, so an agent that wakes does not preempt the agent running, which
#: then finishes its period instead of being cut into slices between 60 others (each slice
#: starting on cold caches): far fewer preemptions and less agent CPU in a large swarm
#: (docs/architecture.md, 'Scale'). The router, sim and coordinator stay normal and preempt
#: them.
AGENT_SCHED = "batch"


@functools.cache
def batch_prefix() -> tuple[str, ...]:
    """``chrt --batch 0`` if it works here (checked once), else nothing and a warning: the
    agents then run under the normal policy (a kernel or sandbox may refuse SCHED_BATCH)."""
    chrt = shutil.which("chrt")
    if chrt is not None:
        argv = [chrt, "--batch", "0", sys.executable, "-S", "-c", ""]
        try:
            if subprocess.run(argv, capture_output=True, timeout=30).returncode == 0:
                return (chrt, "--batch", "0")
        except (OSError, subprocess.SubprocessError):
            pass
    print("swarm up: SCHED_BATCH is not available here (chrt missing or refused): the agents "
          "run under the normal policy", file=sys.stderr, flush=True)
    return ()





#: the agent ids a :class:`Swarm` router admits when it is not told its swarm's
DEFAULT_AGENT_IDS = tuple(f"a{i}" for i in range(256))


class Swarm:
    """Starts and stops the swarm's processes; a context manager that always cleans up.

    ``connect``: an existing router's endpoint; None starts one on ``port`` (default a
    free port), with credentials made for the run. ``credentials``: with ``connect``, the
    folder of that router's client files (``swarm credentials``; default
    ``$SWARM_CREDENTIALS_DIR``); without one the children use what the environment gives.
    """

    def __init__(self, swarm_id: str = "default", port: int | None = None,
                 connect: str | None = None, log_dir: str | Path | None = None,
                 echo: Callable[[str], None] | None = None,
                 credentials: str | Path | None = None) -> None:
        self.swarm_id = keys.validate_id(swarm_id, "swarm id")
        self.port = port
        self.endpoint = connect or f"tcp/127.0.0.1:{port or free_port()}"
        self._external_router = connect is not None
        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="swarm-up-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, ManagedProcess] = {}
        self.echo = echo
        self.env = dict(os.environ)
        self.env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(ROOT), self.env.get("PYTHONPATH")) if p)
        self.env["PYTHONUNBUFFERED"] = "1"
        self._session: zenoh.Session | None = None
        self._alive: dict[str, set[str]] = {}
        self._alive_cv = threading.Condition()
        self._decl: list[Any] = []
        credentials = credentials or (os.environ.get(CREDENTIALS_ENV) if connect else None)
        self.auth: Bundle | None = None if not credentials else Bundle(Path(credentials))

    # ------------------------------------------------------------------ processes
    def spawn(self, name: str, module_args: list[str],
              echo: Callable[[str], None] | None = None, nice: int = 0,
              batch: bool = False, user: str | None = None) -> ManagedProcess:
        """``python <module_args>``; ``nice`` > 0 runs it at that lower CPU priority (through
        ``nice(1)``, so every thread it starts has it too); ``batch`` under the SCHED_BATCH
        policy (through ``chrt(1)``; see :data:`AGENT_SCHED`). The child leads its own
        process group in the launcher's session (``new_session=False``: nice values only
        share the CPU within one session's autogroup); its output goes to
        ``<log_dir>/<name>.log``. ``user``: it logs in to the router as that user
        (:meth:`Bundle.env`), when the swarm has credentials."""
        env = self.env if user is None or self.auth is None else {**self.env,
                                                                  **self.auth.env(user)}
        if name == "dashboard" and self.auth is not None:  # the runs it starts log in too
            env = {**env, CREDENTIALS_ENV: str(self.auth.folder)}
        argv = [sys.executable, *module_args]
        if nice > 0 and NICE is not None:
            argv = [NICE, "-n", str(int(nice)), *argv]
        if batch:
            argv = [*batch_prefix(), *argv]
        child = ManagedProcess(argv, name=name, env=env, cwd=ROOT, new_session=False,
                               log_path=self.log_dir / f"{name}.log", echo=echo)
        self.children[name] = child
        return child

    def zenoh_args(self) -> list[str]:
        return ["--swarm-id", self.swarm_id, "--zenoh-connect", self.endpoint]

    def start_router(self, timeout: float = 20.0, batch_plans_s: float | None = None,
                     downsample: dict[str, float] | None = None,
                     agent_ids: Sequence[str] = DEFAULT_AGENT_IDS,
                     vehicle_state: Sequence[str] = (), near_plans: bool = False,
                     extra_args: Sequence[str] = ()) -> None:
        """Start the router (not for an external one) with fresh credentials for the sim,
        the coordinator, the dashboard, the launcher (observer) and ``agent_ids``, each
        agent allowed only its own keys (and its drone's state if in ``vehicle_state``:
        agents that relay a MAVLink vehicle); ``batch_plans_s``: it also publishes plan
        batches at that interval (agents then need ``--plan-batches on``); ``downsample``:
        key -> Hz it forwards at most per link (``swarm router --downsample``); ``near_plans``:
        with batches, each agent's personal batch too (``swarm router --plan-batches near``);
        ``extra_args``: more of its flags (``--metrics-port``)."""
        if self._external_router:
            return
        creds = Credentials.generate(self.swarm_id, agent_ids, vehicle_state)
        self.auth = write_bundle(creds, self.log_dir / "auth", [self.endpoint], [self.endpoint])
        extra = [] if batch_plans_s is None else [
            "--plan-batches", "near" if near_plans else "on", "--batch-interval",
            str(batch_plans_s)]
        for key, hz in (downsample or {}).items():
            extra += ["--downsample", f"{key}={hz:g}"]
        r = self.spawn("router", ["-m", "protocol.router", "--config", str(self.auth.router),
                                  "--listen", self.endpoint, *extra, *extra_args])
        r.wait_for_line("router listening", timeout)

    def client_config(self, user: str = OBSERVER) -> ZenohConfig:
        """A client session's settings for this swarm's router, logged in as ``user``
        (``observer``: watch only; ``sim``, ``coordinator``, ``dashboard`` or
        ``agent-<id>`` to publish what that one may)."""
        base = None if self.auth is None else str(self.auth.client(user))
        return ZenohConfig(mode="client", connect=[self.endpoint], config_file=base)

    def start_sim(self, scenario: str, extra: Sequence[str] = ()) -> ManagedProcess:
        return self.spawn("sim", ["-m", "sim", scenario, *self.zenoh_args(), *extra],
                          user="sim")

    def start_coordinator(self, scenario: str, json_path: str | Path,
                          extra: Sequence[str] = (),
                          echo: Callable[[str], None] | None = None) -> ManagedProcess:
        return self.spawn("coordinator", ["-m", "coordinator", scenario, *self.zenoh_args(),
                                          "--json", str(json_path), *extra], echo=echo,
                          user="coordinator")

    def start_agent(self, agent_id: str, scenario: str, extra: Sequence[str] = (),
                    nice: int = 0, batch: bool = False) -> ManagedProcess:
        """One agent process; ``nice``: its CPU priority below the router's, sim's and
        coordinator's (see :data:`AGENT_NICE`); ``batch``: SCHED_BATCH (:data:`AGENT_SCHED`)."""
        return self.spawn(f"agent-{agent_id}", ["-m", "agent", "--id", agent_id,
                                                "--scenario", scenario, *self.zenoh_args(),
                                                *extra], nice=nice, batch=batch,
                          user=agent_user(agent_id))

    def start_dashboard(self, port: int, report_dir: str | Path | None = None,
                        timeout: float = 30.0) -> list[str]:
        """Start ``python -m dashboard`` on ``port`` (0: a free one), wait for its
        "dashboard listening" line; returns its token and URL lines, to show the user. The
        token is in ``<log_dir>/dashboard.token`` (mode 0600), never in a log or an argv."""
        argv = ["-m", "dashboard", "--swarm-id", self.swarm_id, "--zenoh-connect",
                self.endpoint, "--port", str(port), "--token-file",
                str(self.log_dir / "dashboard.token")]
        if report_dir is not None:
            argv += ["--report-dir", str(report_dir)]
        child = self.spawn("dashboard", argv, user="dashboard")
        token = child.wait_for_line("dashboard token", timeout)
        url = child.wait_for_line("dashboard listening", timeout)
        return [token, url]

    def agent_pids(self) -> dict[str, int]:
        return {n[len("agent-"):]: c.pid for n, c in self.children.items()
                if n.startswith("agent-") and c.alive()}

    # ------------------------------------------------------------------ liveliness
    def open_session(self) -> zenoh.Session:
        """The launcher's own client session (liveliness watching)."""
        if self._session is None:
            self._session = zenoh.open(self.client_config().to_zenoh())
            self._decl.append(self._session.liveliness().declare_subscriber(
                keys.all_alive_key(self.swarm_id), self._on_alive, history=True))
        return self._session

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 5:
            return
        role, node = parts[3], parts[4]
        with self._alive_cv:
            s = self._alive.setdefault(role, set())
            if sample.kind == zenoh.SampleKind.DELETE:
                s.discard(node)
            else:
                s.add(node)
            self._alive_cv.notify_all()

    def alive(self, role: str) -> set[str]:
        with self._alive_cv:
            return set(self._alive.get(role, set()))

    def wait_alive(self, role: str, ids: Sequence[str] | int, timeout: float,
                   stop: threading.Event | None = None) -> None:
        """Wait until the liveliness tokens of ``ids`` (or of any ``ids`` nodes, if an int)
        of ``role`` are seen; raises SwarmError on timeout."""
        self.open_session()
        deadline = time.monotonic() + timeout

        def ok() -> bool:
            have = self._alive.get(role, set())
            return len(have) >= ids if isinstance(ids, int) else set(ids) <= have

        with self._alive_cv:
            while not ok():
                self._check_children(role)
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    raise SwarmError(f"waited {timeout:.0f} s for {role} liveliness "
                                     f"{ids}: have {sorted(self._alive.get(role, set()))} "
                                     f"(logs: {self.log_dir})")
                self._alive_cv.wait(min(left, 0.2))

    def _check_children(self, role: str) -> None:
        """Raise SwarmError if a child of ``role`` exited while we wait for it."""
        for c in self.children.values():
            if (c.name == role or c.name.startswith(f"{role}-")) and not c.alive():
                tail = "\n".join(c.lines()[-5:])
                raise SwarmError(f"{c.name} exited with {c.returncode} before its "
                                 f"liveliness token appeared; log {c.log_path}:\n{tail}")

    def wait_gone(self, role: str, node: str, timeout: float) -> float:
        """Wait until ``role``/``node``'s token vanished; returns the time it took [s]."""
        t0 = time.monotonic()
        with self._alive_cv:
            while node in self._alive.get(role, set()):
                left = t0 + timeout - time.monotonic()
                if left <= 0:
                    raise SwarmError(f"{role}/{node} still alive after {timeout:.0f} s")
                self._alive_cv.wait(min(left, 0.2))
        return time.monotonic() - t0

    # ------------------------------------------------------------------ shutdown
    def stop(self, name: str, timeout: float = 5.0) -> int | None:
        """SIGTERM child ``name``'s group, SIGKILL after ``timeout`` s; its exit code (None:
        no such child)."""
        c = self.children.get(name)
        return None if c is None else c.stop(timeout)

    def stop_group(self, names: Sequence[str], timeout: float = 5.0) -> None:
        """SIGTERM children ``names`` all at once (in that order), SIGKILL those still
        running ``timeout`` s later; unknown names are ignored."""
        group = [self.children[n] for n in names if n in self.children]
        for c in group:
            if c.alive():
                c.send_signal(signal.SIGCONT)  # a stopped process cannot handle the signal
                c.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for c in group:
            try:
                c.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.kill()

    def flight_names(self) -> list[str]:
        """The children that fly: the agents, then the sim."""
        return sorted(n for n in self.children if n.startswith("agent-")) + \
            (["sim"] if "sim" in self.children else [])

    def close(self, timeout: float = 5.0) -> None:
        """SIGTERM every child (agents first, router last), bounded waits, SIGKILL."""
        for d in self._decl:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decl.clear()
        if self._session is not None:
            self._session.close()
            self._session = None
        self.stop_group([n for n in sorted(self.children, key=lambda n: (n == "sim", n))
                         if n != "router"], timeout)
        if "router" in self.children:
            self.stop("router", timeout)
        for c in self.children.values():
            c.close()

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- swarm up
