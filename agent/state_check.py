"""Whether a vehicle's reading is one to plan from: finite, inside the flight volume (grown
by the runtime's ``volume_margin_m``), no faster than the wire's speed bound."""

from __future__ import annotations

import math

import numpy as np

from protocol.messages import MAX_COORD_M, MAX_SPEED_MPS


def state_refusal(position: object, velocity: object, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """The reading as arrays (3,) and ``""`` when it is plausible, else None and why not
    (the volume is ``lo``..``hi`` [m]). Checked on Python floats: six numbers cost less so
    than as arrays."""
    try:
        pos = np.asarray(position, dtype=float).reshape(3)
        vel = np.asarray(velocity, dtype=float).reshape(3)
    except (TypeError, ValueError) as exc:
        return None, str(exc)
    p, v = pos.tolist(), vel.tolist()
    if not all(map(math.isfinite, p + v)):
        why = "non-finite"
    elif any(not (a <= x <= b and abs(x) <= MAX_COORD_M)
             for x, a, b in zip(p, lo.tolist(), hi.tolist(), strict=True)):
        why = "position outside the flight volume"
    elif math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) > MAX_SPEED_MPS:
        why = f"speed over {MAX_SPEED_MPS:g} m/s"
    else:
        return (pos, vel), ""
    return None, (f"{why}: position {p} m, velocity {v} m/s")
