"""A run's events, derived from its messages as they arrive (pure: no I/O, no clock).

:class:`RunEvents` takes every decoded message of a swarm with the time it was received
and returns the events it marks, each a JSON-able map ``{"kind", "t_ns", "agent",
"detail"}`` (``agent`` empty for the swarm's own):

============== ===========================================================================
kind           when
============== ===========================================================================
``start``      the first ``Control`` start; ``stop``, ``land``, ``hold``: those commands
``arrival``    in flight, a drone's true position (``Truth``) comes within the goal
               tolerance of its goal, as the coordinator counts it (once per goal: a
               ``Mission`` with another goal starts over)
``failsafe``   in flight, the sim's failsafe brakes a drone: its flag in ``Truth.failsafe``
               turns true
``deadlock``   an agent's ``Telemetry.deadlocks`` grows: a deadlock escape begins
``lost``       an agent's plan says ``lost`` for the first time
``violation``  ``Truth.violations`` grows: a pair closer than r_min (the pair and distance)
``end``        ``RunStatus.phase`` turns done or failed (its message)
============== ===========================================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol.messages import (
    Control,
    Message,
    Mission,
    Phase,
    Plan,
    PlanStatus,
    RunStatus,
    Telemetry,
    Truth,
)
from protocol.separation import min_pair_distance

__all__ = ["EVENT_KINDS", "EVENT_SCHEMA", "RunEvents"]

EVENT_KINDS = ("start", "stop", "land", "hold", "arrival", "failsafe", "deadlock", "lost",
               "violation", "end")

EVENT_SCHEMA: dict[str, Any] = {
    "title": "bvc_swarm.Event",
    "description": "An event of the run, derived from its messages (coordinator.run_events)",
    "type": "object",
    "properties": {
        "kind": {"type": "string", "enum": list(EVENT_KINDS)},
        "t_ns": {"type": "integer", "description": "when it was received [ns, wall clock]"},
        "agent": {"type": "string", "description": "the agent it concerns, or empty"},
        "detail": {"type": "string"},
    },
    "required": ["kind", "t_ns", "agent", "detail"],
}


def _closest_pair(truth: Truth) -> tuple[str, str, float]:
    """The closest pair of ``truth`` and its distance [m]."""
    dist, i, j = min_pair_distance(np.asarray(truth.positions_m))
    return truth.ids[i], truth.ids[j], dist


class RunEvents:
    """The state the events are edges of; :meth:`feed` one message at a time. ``goals``:
    agent id -> goal [m] (3,), the scenario's; ``tolerance`` [m]: the arrival radius."""

    def __init__(self, goals: dict[str, np.ndarray] | None = None,
                 tolerance: float = 0.1) -> None:
        self._goals = {a: np.asarray(g, dtype=float) for a, g in (goals or {}).items()}
        self._tolerance = tolerance
        self._arrived: set[str] = set()
        self._failsafe: dict[str, bool] = {}
        self._deadlocks: dict[str, int] = {}
        self._lost: set[str] = set()
        self._violations = 0
        self._started = False
        self._phase: Phase | None = None
        self._command: str | None = None

    def feed(self, msg: Message, t_ns: int, agent: str = "") -> list[dict[str, Any]]:
        """The events ``msg``, received at ``t_ns`` [ns], marks (most often none);
        ``agent``: the id in its key (a mission's agent)."""
        if isinstance(msg, Mission):
            return self._mission(agent, msg)
        if isinstance(msg, Telemetry):
            out = []
            before = self._deadlocks.get(msg.sender, 0)
            self._deadlocks[msg.sender] = msg.deadlocks
            if msg.deadlocks > before:
                out.append(self._event("deadlock", t_ns, msg.sender,
                                       f"deadlock escape {msg.deadlocks}"))
            return out
        if isinstance(msg, Plan):
            if msg.status is PlanStatus.LOST and msg.sender not in self._lost:
                self._lost.add(msg.sender)
                return [self._event("lost", t_ns, msg.sender, "its plan says lost")]
            return []
        if isinstance(msg, Truth):
            return self._truth(msg, t_ns)
        if isinstance(msg, Control):
            return self._control(msg, t_ns)
        if isinstance(msg, RunStatus):
            return self._status(msg, t_ns)
        return []

    @staticmethod
    def _event(kind: str, t_ns: int, agent: str, detail: str) -> dict[str, Any]:
        return {"kind": kind, "t_ns": int(t_ns), "agent": agent, "detail": detail}

    @property
    def flying(self) -> bool:
        """Between the start and the first stop, land or end."""
        return self._started and self._command == "start" and self._phase not in (
            Phase.DONE, Phase.FAILED)

    def _mission(self, agent: str, msg: Mission) -> list[dict[str, Any]]:
        """A goal other than the one held replaces it: its arrival is counted anew."""
        old = self._goals.get(agent)
        if agent and (old is None or not np.array_equal(old, msg.goal_m)):
            self._goals[agent] = np.array(msg.goal_m, dtype=float)
            self._arrived.discard(agent)
        return []

    def _truth(self, msg: Truth, t_ns: int) -> list[dict[str, Any]]:
        out = []
        flying = self.flying
        for aid, p, fs in zip(msg.ids, msg.positions_m, msg.failsafe, strict=True):
            was = self._failsafe.get(aid, True)  # braked until its first command
            self._failsafe[aid] = fs
            if fs and not was and flying:
                out.append(self._event("failsafe", t_ns, aid, "the sim's failsafe brakes the "
                                       "drone (no command for 0.5 s)"))
            goal = self._goals.get(aid)
            if flying and goal is not None and aid not in self._arrived and \
                    float(np.linalg.norm(p - goal)) <= self._tolerance:
                self._arrived.add(aid)
                out.append(self._event("arrival", t_ns, aid, f"within {self._tolerance:g} m "
                                       f"of its goal {np.round(goal, 3).tolist()} m"))
        if msg.violations <= self._violations:
            return out
        self._violations = msg.violations
        if len(msg.ids) < 2:
            return out
        a, b, d = _closest_pair(msg)
        return [*out, self._event("violation", t_ns, a, f"{a} and {b} {d:.3f} m apart (violations "
                            f"{msg.violations}, closest so far {msg.min_distance_m:.3f} m)")]

    def _control(self, msg: Control, t_ns: int) -> list[dict[str, Any]]:
        command = str(msg.command)
        if command == self._command:  # the coordinator repeats its command
            return []
        self._command = command
        if command == "start":
            if self._started:
                return []
            self._started = True
        return [self._event(command, t_ns, "", f"{msg.sender}: {command}")]

    def _status(self, msg: RunStatus, t_ns: int) -> list[dict[str, Any]]:
        before, self._phase = self._phase, msg.phase
        if msg.phase in (Phase.DONE, Phase.FAILED) and before != msg.phase:
            return [self._event("end", t_ns, "", f"{msg.phase}: {msg.message}")]
        return []
