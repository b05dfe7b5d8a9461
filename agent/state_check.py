"""Whether a vehicle's reading is one to plan from: finite, inside the flight volume (grown
by the runtime's ``volume_margin_m``), no faster than the wire's speed bound."""

from __future__ import annotations

import numpy as np

from protocol.messages import MAX_COORD_M, MAX_SPEED_MPS


def state_refusal(position: object, velocity: object, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """The reading as arrays (3,) and ``""`` when it is plausible, else None and why not
    (the volume is ``lo``..``hi`` [m])."""
    try:
        pos = np.asarray(position, dtype=float).reshape(3)
        vel = np.asarray(velocity, dtype=float).reshape(3)
    except (TypeError, ValueError) as exc:
        return None, str(exc)
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        why = "non-finite"
    elif (pos < lo).any() or (pos > hi).any() or (np.abs(pos) > MAX_COORD_M).any():
        why = "position outside the flight volume"
    elif float(np.linalg.norm(vel)) > MAX_SPEED_MPS:
        why = f"speed over {MAX_SPEED_MPS:g} m/s"
    else:
        return (pos, vel), ""
    return None, (f"{why}: position {pos.tolist()} m, velocity {vel.tolist()} m/s")
