"""The battery figures an agent reports in its telemetry: its vehicle's newest plausible
reading (:meth:`protocol.plausible.Plausible.battery`: the charge left in [0, 1], the voltage
in [0, 100] V, both finite). A figure that is not is refused once, counted in the agent's
drop counter (reason ``battery``), and the last good one stays."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypedDict

from agent.vehicles.base import BatteryReading
from protocol.codec import DropCounter
from protocol.plausible import Plausible

__all__ = ["BatteryCheck", "BatteryFields"]


class BatteryFields(TypedDict):
    """:class:`~protocol.messages.Telemetry`'s battery fields (None: none reported)."""

    battery_remaining: float | None
    battery_voltage_v: float | None


def _number(value: object) -> float | None:
    """``value`` as a float; None stays None, anything not a number becomes NaN (refused)."""
    if value is None:
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return math.nan


class BatteryCheck:
    """Checks each new reading ``read()`` gives (the vehicle's
    :meth:`~agent.vehicles.base.Vehicle.battery`) once; :meth:`fields` every period."""

    def __init__(self, refused: DropCounter,
                 read: Callable[[], BatteryReading | None] = lambda: None) -> None:
        self.refused = refused
        self.read = read
        self._seen: BatteryReading | None = None
        self.remaining: float | None = None
        self.voltage_v: float | None = None

    def take(self, reading: BatteryReading | None) -> None:
        """Keep ``reading``'s figures if it is new, each one that is plausible; count each
        one that is not."""
        if reading is None or reading is self._seen:
            return
        self._seen = reading
        remaining, voltage = _number(reading.remaining), _number(reading.voltage_v)
        why_remaining = Plausible.battery(remaining, None)
        why_voltage = Plausible.battery(None, voltage)
        for why in (why_remaining, why_voltage):
            if why is not None:
                self.refused.drop("battery", f"battery reading refused ({why}): the last "
                                  "good one kept")
        if remaining is not None and why_remaining is None:
            self.remaining = remaining
        if voltage is not None and why_voltage is None:
            self.voltage_v = voltage

    def fields(self) -> BatteryFields:
        """:meth:`take` the newest reading, then the figures to report."""
        self.take(self.read())
        return {"battery_remaining": self.remaining, "battery_voltage_v": self.voltage_v}
