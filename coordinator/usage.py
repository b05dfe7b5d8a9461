"""What a swarm's processes use, read from Linux /proc: memory (RSS) and CPU time."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["cpu_s", "flight_cpu", "rss_mb"]


def rss_mb(pid: int) -> float | None:
    """Resident set size [MB] of process ``pid`` (Linux /proc), None if gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_s(pid: int) -> float | None:
    """CPU time [s] (user + system, all threads) process ``pid`` has used (Linux /proc),
    None if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def flight_cpu(first: dict[str, float], last: dict[str, float], window_s: float,
               period_s: float) -> dict[str, Any]:
    """What the children used between two :func:`cpu_s` snapshots (child name -> s) taken
    ``window_s`` apart in flight: cores per role (``agent-*`` summed), and an agent's CPU
    per planning period [ms] (mean over the agents seen in both)."""
    used = {n: last[n] - first[n] for n in first.keys() & last.keys()}
    agents = [v for n, v in used.items() if n.startswith("agent-")]
    out: dict[str, Any] = {"window_s": round(window_s, 2)}
    if window_s <= 0:
        return out
    out["agents_cores"] = round(sum(agents) / window_s, 3)
    out["agent_ms_per_period"] = (round(1e3 * sum(agents) / len(agents) / (window_s / period_s),
                                        3) if agents else None)
    for role in ("sim", "router", "coordinator", "dashboard", "recorder"):
        if role in used:
            out[f"{role}_cores"] = round(used[role] / window_s, 3)
    out["total_cores"] = round(sum(used.values()) / window_s, 3)
    return out
