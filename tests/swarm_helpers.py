"""Helpers shared by the multi-process swarm tests."""

from __future__ import annotations

import os
from pathlib import Path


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
