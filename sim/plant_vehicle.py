"""The fast simulator's vehicles: each agent's :class:`agent.vehicles.base.Vehicle` is a drone
of the shared :class:`sim.plant.Plant`, on the simulator's virtual clock.

:class:`PlanTracker` holds the plan every drone tracks and gives the plant its setpoints at
every plant step; :class:`PlantVehicle` is one drone's view: its state from the plant, and
the plans its agent sends it.
"""

from __future__ import annotations

import numpy as np

from agent.bspline import SplineBasis
from agent.vehicles.base import BatteryReading, TrajectoryFn, VehicleState
from protocol.clock import from_ns
from protocol.messages import Plan
from sim.plant import Plant

__all__ = ["PlanTracker", "PlantVehicle", "VirtualClock"]


class VirtualClock:
    """The simulator's time [s]: whatever :attr:`now` was set to (the plant loop sets it)."""

    def __init__(self, now: float = 0.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


class PlanTracker:
    """The plans of the plant's ``n`` drones, sampled at every plant step of ``plant_dt`` [s].

    ``ctrl`` (n, n_ctrl, 3) [m]: each drone's plan, a spline of ``basis``; each is sampled
    at the plant steps since it started, clamped at its horizon's end (a drone whose agent
    stalls flies its last plan to the end). ``commanded`` (n,) [s]: when each drone got its
    last plan (the plant's failsafe timer)."""

    def __init__(self, basis: SplineBasis, plant_dt: float, ctrl: np.ndarray) -> None:
        offsets = np.arange(round(basis.horizon_s / plant_dt)) * plant_dt
        # (steps, 3, n_ctrl): position, velocity and acceleration basis at each plant step
        self._b = np.stack([basis.basis(offsets, d) for d in (0, 1, 2)], axis=1)
        self.plant_dt = plant_dt
        self.ctrl = np.array(ctrl, dtype=float)
        n = len(self.ctrl)
        self.since = np.zeros(n, dtype=int)  # plant steps since each plan started
        self.commanded = np.zeros(n)

    def take(self, i: int, ctrl: np.ndarray, t0: float, now: float) -> None:
        """Drone ``i`` tracks ``ctrl`` [m] (n_ctrl, 3), a plan starting at ``t0`` [s], from
        ``now`` [s] on."""
        self.ctrl[i] = ctrl
        self.since[i] = max(0, round((now - t0) / self.plant_dt))
        self.commanded[i] = now

    def setpoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every drone's setpoint at this plant step: position [m], velocity [m/s],
        acceleration [m/s^2], each (n, 3)."""
        pva = self.pva()
        return pva[:, 0], pva[:, 1], pva[:, 2]

    def pva(self) -> np.ndarray:
        """:meth:`setpoints` as one new array (n, 3, 3): position, velocity, acceleration
        rows per drone."""
        return np.matmul(self._b.take(np.minimum(self.since, len(self._b) - 1), axis=0),
                         self.ctrl)

    def advance(self) -> None:
        """One plant step went by."""
        self.since += 1


class PlantVehicle:
    """Drone ``index`` of ``plant``, tracking what its agent sends through ``tracker``; the
    state is the plant's estimate at the ``clock``'s time (no latency beyond the estimate's
    own age) and the vehicle is always healthy."""

    def __init__(self, index: int, plant: Plant, tracker: PlanTracker,
                 clock: VirtualClock) -> None:
        self.index = index
        self.plant = plant
        self.tracker = tracker
        self.clock = clock

    async def start(self) -> None:
        """Nothing to start: the plant's drone hovers at its start."""

    def latest_state(self) -> VehicleState | None:
        """The drone's estimated position and velocity (rows of the plant's estimate arrays,
        which each plant step replaces rather than changes: the state stays as measured),
        stamped when they were measured (a dropout repeats an older one)."""
        i, plant = self.index, self.plant
        return VehicleState(plant.est_positions[i], plant.est_velocities[i],
                            self.clock.now - float(plant.est_age_s[i]))

    def follow(self, trajectory: TrajectoryFn, plan: Plan | None = None) -> None:
        """Track ``plan``'s spline; without a plan, hold where ``trajectory`` is now."""
        now = self.clock.now
        if plan is not None:
            self.tracker.take(self.index, plan.ctrl_pts_m, from_ns(plan.t0_ns), now)
            return
        p, _, _ = trajectory(now)
        self.tracker.take(self.index, np.repeat(np.asarray(p, float)[None, :],
                                                self.tracker.ctrl.shape[1], 0), now, now)

    def healthy(self) -> bool:
        return True

    def land(self) -> None:
        """No land mode: the plant holds the drone where its plans say."""

    def battery(self) -> BatteryReading | None:
        """The plant models no battery."""
        return None

    async def stop(self) -> None:
        """Nothing to release."""
