"""The agent's failsafe ladder: what a drone does as it hears less of the swarm.

Rungs, by how long nothing was heard from the swarm (no neighbour plan, mission or control;
:meth:`agent.transport.Transport.last_heard`), on the agent's clock [s]:

- :attr:`Rung.PLAN`: heard within ``hover_after_s``; a neighbour whose plan is too old is
  braked for by the planner (status ``brake``).
- :attr:`Rung.HOVER`: nothing heard for more than ``hover_after_s``: brake to a hover where it
  is, and plan again once the swarm is heard again.
- :attr:`Rung.LAND`: nothing heard for more than ``land_after_s``, or a ``land`` command:
  descend where it is and stay landed. Landing is final: hearing the swarm again, or a
  ``start``, does not take the drone up again (its agent must be restarted).

An agent that never heard anyone (``last_heard`` None) stays on :attr:`Rung.PLAN`.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from protocol.messages import Command

__all__ = ["FailsafeLadder", "Rung", "touched_down"]


class Rung(StrEnum):
    PLAN = "plan"
    HOVER = "hover"
    LAND = "land"


class FailsafeLadder:
    """The rung for each period (see the module's description); ``landing_since`` [s] and
    ``land_reason`` say when and why landing began."""

    def __init__(self, hover_after_s: float, land_after_s: float) -> None:
        if not 0 < hover_after_s < land_after_s:
            raise ValueError(f"need 0 < hover after ({hover_after_s} s) < land after "
                             f"({land_after_s} s)")
        self.hover_after_s = hover_after_s
        self.land_after_s = land_after_s
        self.landing_since: float | None = None
        self.land_reason = ""

    def rung(self, now: float, last_heard: float | None, command: Command | None) -> Rung:
        """The rung at ``now`` [s], nothing heard since ``last_heard`` [s] (None: never),
        with the newest swarm ``command``."""
        if self.landing_since is not None:
            return Rung.LAND
        silent = None if last_heard is None else now - last_heard
        if command == Command.LAND:
            self._land(now, "land command")
        elif silent is not None and silent > self.land_after_s:
            self._land(now, f"nothing heard from the swarm for {silent:.1f} s")
        elif silent is not None and silent > self.hover_after_s:
            return Rung.HOVER
        else:
            return Rung.PLAN
        return Rung.LAND

    def _land(self, now: float, why: str) -> None:
        self.landing_since = now
        self.land_reason = why


def touched_down(position: np.ndarray, velocity: np.ndarray, floor_z: float,
                 height_m: float = 0.15, speed_mps: float = 0.2) -> bool:
    """Whether a descending drone at ``position`` [m] moving at ``velocity`` [m/s] is down:
    within ``height_m`` of ``floor_z`` [m] and slower than ``speed_mps``."""
    return (float(position[2]) - floor_z <= height_m
            and float(np.linalg.norm(velocity)) < speed_mps)
