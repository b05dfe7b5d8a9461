"""Helpers shared by the multi-process swarm tests."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

from faults.harness import UserSessions


def free_port_range(n: int, kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1",
                    lo: int = 30000, span: int = 8000) -> int:
    """A port p in lo..lo+span-1 with p..p+n-1 all free on ``host`` for ``kind``
    (SOCK_STREAM or SOCK_DGRAM) right now."""
    for _ in range(200):
        base = lo + random.randrange(span - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind((host, base + k))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return base
    raise RuntimeError(f"no {n} free ports from {lo}")


def leftover_pids(swarm_id: str) -> list[int]:
    """Processes (other than this one) still running with ``--swarm-id swarm_id``."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if f"--swarm-id\x00{swarm_id}".encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


class Publishers(UserSessions):
    """Client sessions on a :class:`~coordinator.swarm.Swarm`'s router, one per user
    (:class:`faults.harness.UserSessions`): :meth:`put` sends on a key as the user the
    router's ACL lets publish there, as a process holding that user's credentials would
    (the hostile-insider tests)."""

    def __init__(self, swarm: Any) -> None:
        super().__init__(swarm.client_config)
        self.swarm = swarm


def swarm_command(args: list[str]) -> subprocess.Popen[str]:
    """``swarm ARGS`` from the checkout in a process group of its own, its output (stderr
    with it) on a pipe."""
    from coordinator.swarm import ROOT

    return subprocess.Popen([sys.executable, "-m", "coordinator.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, start_new_session=True)


def finish(proc: subprocess.Popen[str], timeout: float) -> str:
    """Its output once it ended (at most ``timeout`` [s]); a process group still running
    then is killed."""
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    return out
