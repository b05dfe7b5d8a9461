"""The PX4 parameters an emulated vehicle has: PX4's names for what it models.

Each :class:`ParamSpec` says PX4's type (REAL32 or INT32), its value and what may be set.
Values that the plant fixes for the whole swarm (the position controller's gains and its
acceleration authority, :class:`sim.plant.PlantConfig`) are read-only: a PARAM_SET of one is
answered with the value it keeps. An action parameter takes only the actions the emulator
flies (its ``choices``); any other value is refused the same way.

The plant's controller as PX4's cascade: a velocity setpoint v_sp + MPC_XY_P (p_sp - p), and
on its error an acceleration MPC_XY_VEL_P_ACC e + MPC_XY_VEL_I_ACC integral(e), so
MPC_XY_P = kp / kd, MPC_XY_VEL_P_ACC = kd and MPC_XY_VEL_I_ACC = ki (the same on z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.plant import PlantConfig

__all__ = [
    "DLL_DISABLED", "DLL_HOLD", "DLL_LAND", "GF_HOLD", "GF_LAND", "GF_NONE", "GF_WARN",
    "OBL_HOLD", "OBL_LAND", "OBL_POSITION", "ParamSpec", "ParamTable", "px4_params",
]

# COM_OBL_RC_ACT: what offboard loss switches to. Position, Altitude and Manual need RC,
# which an emulated vehicle has none of: PX4 then holds.
OBL_POSITION, OBL_ALTITUDE, OBL_MANUAL, OBL_LAND, OBL_HOLD = 0, 1, 2, 4, 5
# NAV_DLL_ACT: data link (ground station heartbeat) loss.
DLL_DISABLED, DLL_HOLD, DLL_LAND = 0, 1, 3
# GF_ACTION: geofence breach.
GF_NONE, GF_WARN, GF_HOLD, GF_LAND = 0, 1, 2, 5


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``integer`` (INT32) or REAL32, its default, whether it may be set, and
    for an INT32 action the values allowed (None: any in ``lo..hi``)."""

    default: float
    integer: bool = False
    writable: bool = True
    choices: tuple[int, ...] | None = None
    lo: float = -math.inf
    hi: float = math.inf

    def accepts(self, value: float) -> bool:
        if not self.writable or not math.isfinite(value) or not self.lo <= value <= self.hi:
            return False
        if self.integer and value != int(value):
            return False
        return self.choices is None or int(value) in self.choices


def px4_params(plant: PlantConfig, takeoff_alt_m: float, climb_m_s: float,
               descend_m_s: float, offboard_loss_s: float, capacity_mah: float,
               cells: int, sysid: int) -> dict[str, ParamSpec]:
    """The parameter set of one emulated vehicle, in the order a GCS lists it."""
    p_gain = plant.kp / plant.kd
    return {
        "MAV_SYS_ID": ParamSpec(sysid, integer=True, writable=False),
        "MPC_XY_P": ParamSpec(p_gain, writable=False),
        "MPC_XY_VEL_P_ACC": ParamSpec(plant.kd, writable=False),
        "MPC_XY_VEL_I_ACC": ParamSpec(plant.ki, writable=False),
        "MPC_Z_P": ParamSpec(p_gain, writable=False),
        "MPC_Z_VEL_P_ACC": ParamSpec(plant.kd, writable=False),
        "MPC_Z_VEL_I_ACC": ParamSpec(plant.ki, writable=False),
        "MPC_ACC_HOR_MAX": ParamSpec(plant.accel_max_mps2, writable=False),
        "MPC_ACC_UP_MAX": ParamSpec(plant.accel_max_mps2, writable=False),
        "MPC_ACC_DOWN_MAX": ParamSpec(plant.accel_max_mps2, writable=False),
        "MIS_TAKEOFF_ALT": ParamSpec(takeoff_alt_m, lo=0.0, hi=80.0),
        "MPC_TKO_SPEED": ParamSpec(climb_m_s, lo=0.1, hi=5.0),
        "MPC_LAND_SPEED": ParamSpec(descend_m_s, lo=0.1, hi=5.0),
        "COM_OF_LOSS_T": ParamSpec(offboard_loss_s, lo=0.0, hi=60.0),
        "COM_OBL_RC_ACT": ParamSpec(OBL_POSITION, integer=True,
                                    choices=(OBL_POSITION, OBL_ALTITUDE, OBL_MANUAL, OBL_LAND,
                                             OBL_HOLD)),
        "COM_DL_LOSS_T": ParamSpec(10, integer=True, lo=5, hi=300),
        "NAV_DLL_ACT": ParamSpec(DLL_DISABLED, integer=True,
                                 choices=(DLL_DISABLED, DLL_HOLD, DLL_LAND)),
        "GF_ACTION": ParamSpec(GF_HOLD, integer=True, choices=(GF_NONE, GF_WARN, GF_HOLD,
                                                                GF_LAND)),
        "GF_MAX_HOR_DIST": ParamSpec(0.0, lo=0.0, hi=10000.0),
        "GF_MAX_VER_DIST": ParamSpec(0.0, lo=0.0, hi=10000.0),
        "BAT1_CAPACITY": ParamSpec(capacity_mah, writable=False),
        "BAT1_N_CELLS": ParamSpec(cells, integer=True, writable=False),
    }


class ParamTable:
    """Live values of ``specs``: what the vehicle reads (``table["GF_ACTION"]``) and the
    parameter protocol lists and sets."""

    def __init__(self, specs: dict[str, ParamSpec]) -> None:
        self.specs = specs
        self.names = list(specs)
        self._values = {k: float(s.default) for k, s in specs.items()}

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __len__(self) -> int:
        return len(self._values)

    def set(self, name: str, value: float) -> bool:
        """Set ``name`` if it exists and its spec accepts ``value``; whether it was set."""
        spec = self.specs.get(name)
        if spec is None or not spec.accepts(value):
            return False
        self._values[name] = float(value)
        return True
