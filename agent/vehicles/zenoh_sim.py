"""The sim process over Zenoh as a :class:`~agent.vehicles.base.Vehicle`.

State: the sim publishes ``agent/<id>/state`` at >= 50 Hz into a small ring buffer held by
zenoh (no Python callback per sample); :meth:`ZenohSimVehicle.latest_state` drains it and
the newest valid one wins (bounded by meaning: a position within 10 km, a speed within
50 m/s, :mod:`protocol.messages`; one stamped more than ``MAX_STATE_LEAD_S`` ahead of the
agent's clock is dropped as ``future``, since it would hide every true state after it). A
reading the runtime finds implausible for its flight volume makes it brake from the last
good state (:mod:`agent.runtime`).

Commands, two ways:

- :meth:`ZenohSimVehicle.follow` with the plan as a wire ``Plan`` (what the runtime does
  every period): the plan goes once to ``agent/<id>/trajectory`` and the sim samples the
  spline itself at its plant rate (like a trajectory setpoint on an autopilot). This costs
  one message per period instead of 50 setpoints a second, on both sides.
- ``follow`` with a bare trajectory function (e.g. "hold here"): a thread samples it on the
  injected clock at ``setpoint_hz`` (>= 50 Hz, absolute deadlines) and publishes position,
  velocity and acceleration on ``agent/<id>/setpoint``.

Both use DROP congestion control (a slow router never blocks them). If the commands stop
(the agent died or froze), the sim's failsafe brakes the drone to a hover ~0.5 s after the
last one.

Frames: world ENU [m]; clock: the shared wall clock [s] (the sim stamps states on it).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from agent.vehicles.base import BatteryReading, TrajectoryFn, VehicleError, VehicleState
from protocol import keys
from protocol.clock import from_ns, to_ns
from protocol.codec import DropCounter, decode_from_key, encode
from protocol.errors import ProtocolError
from protocol.messages import Plan, Setpoint, State
from protocol.session import declare_stream_publisher, drain

__all__ = ["ZenohSimVehicle"]

MAX_STATE_LEAD_S = 1.0  # a state may be stamped at most this far ahead of our clock [s]


class ZenohSimVehicle:
    """Drone ``agent_id`` of the sim process reachable through ``session``."""

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        agent_id: str,
        clock: Callable[[], float] = time.time,
        setpoint_hz: float = 50.0,
        state_timeout_s: float = 0.5,
        start_timeout_s: float = 30.0,
        drops: DropCounter | None = None,
    ) -> None:
        if setpoint_hz < 50.0:
            raise ValueError(f"setpoint_hz must be >= 50, got {setpoint_hz}")
        self.session = session
        self.swarm = keys.validate_id(swarm, "swarm id")
        self.agent_id = keys.validate_id(agent_id, "agent id")
        self.clock = clock
        self.setpoint_hz = setpoint_hz
        self.state_timeout_s = state_timeout_s
        self.start_timeout_s = start_timeout_s
        self.drops = drops if drops is not None else DropCounter(f"{agent_id} vehicle")
        self._state: VehicleState | None = None
        self._traj: TrajectoryFn | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sub: zenoh.Subscriber | None = None
        self._pub: zenoh.Publisher | None = None
        self._traj_pub: zenoh.Publisher | None = None
        self.setpoints_sent = 0
        self.trajectories_sent = 0
        self._sp_seq = 0

    async def start(self) -> None:
        """Subscribe to the state, wait for the first one (bounded), start the setpoint
        stream. Raises :class:`VehicleError` if the sim never answers."""
        if self._sub is None:
            self._pub = declare_stream_publisher(
                self.session, keys.setpoint_key(self.swarm, self.agent_id))
            self._traj_pub = declare_stream_publisher(
                self.session, keys.trajectory_key(self.swarm, self.agent_id))
            self._sub = self.session.declare_subscriber(
                keys.state_key(self.swarm, self.agent_id), zenoh.handlers.RingChannel(8))
        deadline = time.monotonic() + self.start_timeout_s
        while self.latest_state() is None:
            if time.monotonic() > deadline:
                raise VehicleError(
                    f"no state for {self.agent_id!r} from the sim within "
                    f"{self.start_timeout_s:.0f} s (is `swarm sim` running with this drone?)")
            await asyncio.sleep(0.02)

    def _drain(self) -> None:
        """Take every state sample zenoh holds for us (at most the ring's size) and decode
        them newest first, stopping at the first valid one: the loop needs only the newest
        state, and the sim sends ten per period."""
        for sample in reversed(list(drain(self._sub))):
            if self._on_state(sample):
                return

    def _on_state(self, sample: zenoh.Sample) -> bool:
        """Decode one state sample; True if it is valid (whether or not it was newer)."""
        try:
            msg = decode_from_key(str(sample.key_expr), sample.payload, State, self.swarm)
        except ProtocolError as exc:
            self.drops.drop("spoofed" if "spoofed" in str(exc) else "invalid", str(exc))
            return False
        if not isinstance(msg, State):  # decode_from_key guarantees it; for the type checker
            return False
        stamp = from_ns(msg.stamp_ns)
        if stamp > self.clock() + MAX_STATE_LEAD_S:  # it would hide every true state after it
            self.drops.drop("future", f"state stamped {stamp - self.clock():.1f} s ahead")
            return False
        cur = self._state
        if cur is not None and stamp <= cur.stamp:
            return True  # older or repeated (the sim stamps states on the shared wall clock)
        self._state = VehicleState(np.array(msg.position_m), np.array(msg.velocity_m_s), stamp)
        return True

    def latest_state(self) -> VehicleState | None:
        self._drain()
        return self._state

    def follow(self, trajectory: TrajectoryFn, plan: Plan | None = None) -> None:
        if plan is not None and self._traj_pub is not None:
            self._traj = None  # the setpoint thread (if any) goes quiet
            try:
                self._traj_pub.put(encode(plan))
                self.trajectories_sent += 1
            except zenoh.ZError:
                pass  # session closed
            return
        self._traj = trajectory
        if self._thread is None and self._pub is not None:
            self._thread = threading.Thread(target=self._stream, name=f"setpoints-{self.agent_id}",
                                            daemon=True)
            self._thread.start()

    def land(self) -> None:
        """The sim has no land mode: the drone stays where the plans it is sent hold it."""

    def battery(self) -> BatteryReading | None:
        """The sim's plant models no battery."""
        return None

    def healthy(self) -> bool:
        self._drain()
        s = self._state
        return s is not None and self.clock() - s.stamp < self.state_timeout_s

    def _stream(self) -> None:
        period = 1.0 / self.setpoint_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            traj = self._traj
            if traj is not None and self._pub is not None:
                now = self.clock()
                p, v, a = traj(now)
                try:  # a setpoint beyond the bounds of meaning is not sent (counted)
                    msg = Setpoint(sender=self.agent_id, seq=self._sp_seq,
                                   stamp_ns=to_ns(now), position_m=p,
                                   velocity_m_s=v, accel_m_s2=a)
                except ProtocolError as exc:
                    self.drops.drop("setpoint", f"setpoint not sent: {exc}")
                    msg = None
                if msg is not None:
                    self._sp_seq += 1
                    try:
                        self._pub.put(encode(msg))
                        self.setpoints_sent += 1
                    except zenoh.ZError:
                        return  # session closed
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:  # fell behind: skip, do not burst
                deadline = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    async def stop(self) -> None:
        """Stop streaming (the sim then holds the drone where it is) and undeclare."""
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 1.0)
            self._thread = None
        for d in (self._sub, self._pub, self._traj_pub):
            if d is not None:
                try:
                    d.undeclare()
                except zenoh.ZError:
                    pass
        self._sub = self._pub = self._traj_pub = None
