"""An emulated vehicle's battery: a LiPo pack drained by the thrust the drone flies with.

Current [A]: ``idle_a`` disarmed, ``spin_a`` armed on the ground; in the air, ``hover_a`` scaled by the thrust the achieved
acceleration needs relative to hover (|a + g| / g, at most 4: a climb or a hard turn draws
more). The
charge drawn integrates it; the voltage falls linearly per cell from ``cell_full_v`` to
``cell_empty_v`` with the charge left, minus the sag of ``resistance_ohm`` at that current.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Battery", "BatteryConfig"]

_G = 9.80665


@dataclass(frozen=True)
class BatteryConfig:
    """The pack: capacity [mAh], cells in series, current drawn [A], cell voltages [V]."""

    capacity_mah: float = 5000.0
    cells: int = 4
    hover_a: float = 14.0
    idle_a: float = 0.4
    spin_a: float = 1.5
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.5
    resistance_ohm: float = 0.02


class Battery:
    """The charge left in one vehicle's pack; :meth:`update` it as the vehicle flies."""

    def __init__(self, config: BatteryConfig) -> None:
        self.config = config
        self.consumed_mah = 0.0
        self.energy_j = 0.0
        self.current_a = config.idle_a
        self._last_t: float | None = None
        self._last_v: np.ndarray | None = None

    @property
    def remaining(self) -> float:
        """Charge left, 0..1."""
        return max(0.0, 1.0 - self.consumed_mah / self.config.capacity_mah)

    @property
    def cell_v(self) -> float:
        """Voltage of one cell under the present load [V]."""
        c = self.config
        v = c.cell_empty_v + (c.cell_full_v - c.cell_empty_v) * self.remaining
        return max(0.0, v - self.current_a * c.resistance_ohm / c.cells)

    @property
    def voltage_v(self) -> float:
        return self.cell_v * self.config.cells

    def update(self, now: float, armed: bool, flying: bool, velocity_enu: np.ndarray) -> None:
        """Draw the current of the time since the last update; ``velocity_enu`` [m/s] is the
        drone's true velocity at ``now`` [s] (its change gives the acceleration flown)."""
        c = self.config
        v = np.asarray(velocity_enu, dtype=float)
        if self._last_t is None or self._last_v is None or now <= self._last_t:
            self._last_t, self._last_v = now, v.copy()
            return
        dt = now - self._last_t
        if armed and flying:
            a = (v - self._last_v) / dt + np.array([0.0, 0.0, _G])
            self.current_a = min(4.0, float(np.linalg.norm(a)) / _G) * c.hover_a
        else:
            self.current_a = c.spin_a if armed else c.idle_a
        self.consumed_mah += self.current_a * dt / 3.6
        self.energy_j += self.current_a * self.voltage_v * dt
        self._last_t, self._last_v = now, v.copy()
