"""The scorecard's catalogue: the faults (columns), the scenarios and the case lists.

A case is a (scenario, fault) pair; :func:`matrix` gives the cases of ``swarm faults`` for
its options. The faults are applied by :mod:`faults.case`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from faults.errors import FaultsError

__all__ = [
    "ALL_FAULTS",
    "DEFAULT_SCENARIOS",
    "ENVELOPE_FAULTS",
    "FAULTS",
    "LEASE_S",
    "QUICK_CASES",
    "FaultSpec",
    "matrix",
]

LEASE_S = 2.0  # agents' zenoh lease [s]
DEFAULT_SCENARIOS = ("paper-8", "random:16:1")


@dataclass(frozen=True)
class FaultSpec:
    """One column of the matrix.

    :ivar name: short id used on the command line and in the rows (``"delay200+loss20"``).
    :ivar delay_ms: one-way delay of the proxy between every agent and the router [ms]
        (jitter +-20 % uniform); 0: no proxy.
    :ivar loss_pct: random loss on every agent's switch port [%].
    :ivar loss_direction: ``"to"`` the agents' hosts (frames leaving the switch towards
        them) or ``"both"`` directions (a frame and its acknowledgement can both be lost:
        50 % each way is 75 % loss per round trip).
    :ivar action: timed fault: ``"partition"``, ``"kill"``, ``"stop"``, ``"restart"`` (SIGKILL,
        then the same agent started again under the same id, as systemd would), ``"router"``,
        ``"sim"`` (restart; it resumes from its ``--state-file`` checkpoint) or ``""``.
    :ivar who: ``"one"`` (agent a0) or ``"half"`` (the first half of the agents).
    :ivar length_s: how long a partition or freeze lasts [s].
    :ivar rogue: run the rogue publisher for the whole flight, and the dashboard it floods.
    :ivar transport: the agents' link to the router: ``"tcp"`` or ``"quic"`` (QUIC over
        UDP; no delay proxy for it).
    :ivar lease_s: the agents' zenoh lease [s]; ``keep_alive``: keep-alives per lease
        (None: zenoh's 4).
    :ivar compose: fly the services of deploy/docker-compose.yml with their own commands
        (:mod:`faults.compose_case`) instead of the case's; only loss applies to them.
    """

    name: str
    text: str
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    loss_direction: str = "both"
    action: str = ""
    who: str = "one"
    length_s: float = 3.0
    rogue: bool = False
    transport: str = "tcp"
    lease_s: float = LEASE_S
    keep_alive: int | None = None
    compose: bool = False


FAULTS: dict[str, FaultSpec] = {f.name: f for f in (
    FaultSpec("none", "no fault"),
    FaultSpec("delay100", "100 ms +-20 % each way, every agent <-> router", delay_ms=100),
    FaultSpec("delay200", "200 ms +-20 % each way, every agent <-> router", delay_ms=200),
    FaultSpec("delay300", "300 ms +-20 % each way, every agent <-> router", delay_ms=300),
    FaultSpec("loss20", "20 % random loss on every agent's port, both ways", loss_pct=20),
    FaultSpec("loss50", "50 % random loss on every agent's port, both ways", loss_pct=50),
    FaultSpec("compose-loss50", "the compose services' own commands (router, relay, sim, "
              "coordinator, agents of deploy/docker-compose.yml), 50 % random loss on every "
              "agent's port, both ways", loss_pct=50, compose=True),
    FaultSpec("loss50-to", "50 % random loss towards every agent (their sends pass)",
              loss_pct=50, loss_direction="to"),
    FaultSpec("delay200+loss20", "200 ms +-20 % delay and 20 % loss", delay_ms=200,
              loss_pct=20),
    FaultSpec("loss20-quic", "20 % loss; agents on QUIC/UDP, lease 6 s, 12 keep-alives",
              loss_pct=20, transport="quic", lease_s=6.0, keep_alive=12),
    FaultSpec("loss50-quic", "50 % loss; agents on QUIC/UDP, lease 6 s, 12 keep-alives",
              loss_pct=50, transport="quic", lease_s=6.0, keep_alive=12),
    FaultSpec("partition1", "agent a0 cut off for 3 s", action="partition"),
    FaultSpec("partition-half", "half of the agents cut off for 3 s", action="partition",
              who="half"),
    FaultSpec("kill1", "agent a0 SIGKILLed", action="kill"),
    FaultSpec("stop1", "agent a0 frozen (SIGSTOP) for 3 s", action="stop"),
    FaultSpec("restart1", "agent a0 SIGKILLed and started again under its id 3 s later "
              "(systemd's RestartSec)", action="restart"),
    FaultSpec("router-restart", "router SIGTERMed and restarted", action="router"),
    FaultSpec("sim-restart", "sim SIGTERMed and restarted (it resumes from its checkpoint)",
              action="sim"),
    FaultSpec("rogue", "rogue publisher: garbage, spoofed, replayed messages; a flood of "
              "fake senders at the dashboard", rogue=True),
)}

#: ``--envelope``: the loss sweep that locates where arrival stops holding (not in the
#: default matrix; docs/faults.md, "Loss envelope").
ENVELOPE_FAULTS: dict[str, FaultSpec] = {f.name: f for f in (
    FaultSpec("loss10", "10 % random loss on every agent's port, both ways", loss_pct=10),
    FaultSpec("loss30", "30 % random loss on every agent's port, both ways", loss_pct=30),
    FaultSpec("loss40", "40 % random loss on every agent's port, both ways", loss_pct=40),
    FaultSpec("loss60", "60 % random loss on every agent's port, both ways", loss_pct=60),
    FaultSpec("loss70", "70 % random loss on every agent's port, both ways", loss_pct=70),
)}
ALL_FAULTS: dict[str, FaultSpec] = {**FAULTS, **ENVELOPE_FAULTS}

#: ``--quick``: still covers delay, loss, partition, kill and the rogue publisher (~10 min).
QUICK_CASES: tuple[tuple[str, str], ...] = (
    ("paper-8", "none"), ("paper-8", "delay100"), ("paper-8", "delay200"),
    ("paper-8", "loss20"), ("paper-8", "loss50"), ("paper-8", "compose-loss50"),
    ("paper-8", "partition1"), ("paper-8", "partition-half"),
    ("paper-8", "kill1"), ("paper-8", "stop1"), ("paper-8", "router-restart"),
    ("paper-8", "rogue"),
    ("random:16:1", "none"), ("random:16:1", "delay200"), ("random:16:1", "loss20"),
    ("random:16:1", "partition1"), ("random:16:1", "kill1"), ("random:16:1", "rogue"),
)

# The plan monitor: records the wall-clock arrival of every valid, fresh, in-order plan per


def matrix(scenarios: Sequence[str] | None = None, faults: Sequence[str] | None = None,
           quick: bool = False, envelope: bool = False) -> list[tuple[str, str]]:
    """The (scenario, fault) cases to run, in order (``envelope``: the loss sweep,
    :data:`ENVELOPE_FAULTS` with loss20, loss50-to and loss50, instead of the matrix)."""
    if envelope and faults is None:
        faults = ["loss10", "loss20", "loss30", "loss40", "loss50-to", "loss50", "loss60",
                  "loss70"]
    if quick and faults is None:
        cases = list(QUICK_CASES)
        if scenarios:
            wanted = set(scenarios)
            cases = [c for c in cases if c[0] in wanted] or [
                (s, f) for s in scenarios for f in dict.fromkeys(f for _, f in QUICK_CASES)]
        return cases
    names = list(faults) if faults else list(FAULTS)
    for n in names:
        if n not in ALL_FAULTS:
            raise FaultsError(f"unknown fault {n!r}: one of {', '.join(ALL_FAULTS)}")
    return [(s, f) for s in (scenarios or DEFAULT_SCENARIOS) for f in names]
