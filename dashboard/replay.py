"""The dashboard serving a flight recording instead of a live swarm (``swarm replay FILE``).

- :class:`ReplayClock` (pure, injected wall clock): the recording's time [s from its start]
  as it plays at ``speed`` times real time, pauses, or is set to any time of the recording;
  it stops at the end.
- :class:`ReplaySource` is the dashboard's bridge in a replay: a thread that, every
  ``period_s``, feeds the store the recorded messages up to the clock's time through the
  same decoding and checks as live samples (:class:`dashboard.feed.StoreFeed`), and as the
  live intake takes them (of each key the newest since the last period), so the
  page, the snapshot and the API show the recording as they show a live swarm. Going back,
  or more than :data:`JUMP_S` ahead, empties the store and feeds each key's newest message
  at the new time. The store's clock is the recording's (the log time of what it was last
  fed), so plan ages and the plans' evaluation on the page are those of the flight.
  Nothing is published: the steering endpoints answer 503.
- ``GET /api/replay``: the replay's state and the closest approach from the recorded ground
  truth (now, so far, and over the whole recording, each with its pair; ``null`` on a live
  dashboard); ``POST
  /api/replay`` (bearer token) sets the time ``t`` [s], ``playing`` and ``speed``.
"""

from __future__ import annotations

import bisect
import json
import threading
import time
from collections.abc import Callable
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from dashboard.bridge import StoreFeed, SwarmStore
from dashboard.recording import Message as Recorded
from dashboard.recording import ReplayData
from protocol.clock import to_ns
from protocol.errors import ConfigError
from protocol.messages import Message

__all__ = ["MAX_SPEED", "MIN_SPEED", "ReplayBody", "ReplayClock", "ReplaySource",
           "add_replay_routes"]

MIN_SPEED = 0.05
MAX_SPEED = 100.0
JUMP_S = 5.0
"""A step of the clock longer than this [s of the recording] is fed as a seek (each key's
newest message only), not message by message."""


class ReplayClock:
    """The time [s from the recording's start, 0..``duration_s``] a replay shows.

    :param wall: a monotonic clock [s] (``time.monotonic``; tests inject their own).
    """

    def __init__(self, duration_s: float, speed: float = 1.0, playing: bool = True,
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.duration_s = max(0.0, float(duration_s))
        self.wall = wall
        self._lock = threading.Lock()
        self._speed = self._valid_speed(speed)
        self._playing = playing
        self._t_s = 0.0  # the time at the wall clock's _since
        self._since = wall()
        self.seeks = 0  # how often the time was set (a change of course for the feed)

    @staticmethod
    def _valid_speed(speed: float) -> float:
        if not MIN_SPEED <= speed <= MAX_SPEED:
            raise ValueError(f"speed {speed:g} is outside {MIN_SPEED:g}..{MAX_SPEED:g}")
        return float(speed)

    def _advance(self) -> float:
        """Bring the anchor to now (caller holds the lock); the time."""
        w = self.wall()
        if self._playing:
            self._t_s += (w - self._since) * self._speed
            if self._t_s >= self.duration_s:
                self._t_s, self._playing = self.duration_s, False
        self._since = w
        return self._t_s

    def now(self) -> float:
        """The recording's time now [s]."""
        with self._lock:
            return self._advance()

    @property
    def playing(self) -> bool:
        with self._lock:
            self._advance()
            return self._playing

    @property
    def speed(self) -> float:
        return self._speed

    def seek(self, t_s: float) -> None:
        """Show time ``t_s`` [s], clamped to the recording."""
        with self._lock:
            self._advance()
            self._t_s = min(max(0.0, float(t_s)), self.duration_s)
            self.seeks += 1

    def play(self, playing: bool) -> None:
        """Play (from the start again once at the end) or pause."""
        with self._lock:
            t = self._advance()
            if playing and t >= self.duration_s:
                self._t_s = 0.0
                self.seeks += 1
            self._playing = bool(playing)

    def set_speed(self, speed: float) -> None:
        """Play at ``speed`` times real time, :data:`MIN_SPEED`..:data:`MAX_SPEED`.

        :raises ValueError: outside that range.
        """
        with self._lock:
            self._advance()
            self._speed = self._valid_speed(speed)


class ReplaySource(StoreFeed):
    """Feeds a fresh :class:`SwarmStore` from ``data`` as ``clock`` moves; :meth:`start`
    the thread, :meth:`close` it. :meth:`sync` is also called by the API after a change, so
    a reply (and every frame after it) shows the new time."""

    def __init__(self, data: ReplayData, clock: ReplayClock, period_s: float = 0.05,
                 stale_after_s: float = 0.5, forget_after_s: float = 30.0) -> None:
        self.data = data
        self.clock = clock
        self.period_s = float(period_s)
        self._t_ns = data.start_ns  # the recording time the store was fed up to
        super().__init__(SwarmStore(data.swarm, clock=self.time_s,
                                    stale_after_s=stale_after_s, forget_after_s=forget_after_s))
        self.store.connected = True
        self._next = 0  # the next message to feed
        self._seeks = -1  # the clock's seek count when last fed
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.fed = 0

    def time_s(self) -> float:
        """The store's clock: the recording's wall time [s] it was fed up to."""
        return self._t_ns / 1e9

    def _feed(self, i: int) -> None:
        m = self.data.messages[i]
        self._t_ns = m.log_ns
        handler = {"mission": self._on_mission, "truth": self._on_truth,
                   "status": self._on_status, "report": self._on_report,
                   "alive": self._on_alive}.get(
                       m.kind, self._on_agent_msg)
        try:
            handler(m)
        except Exception as exc:  # no recorded message may stop the replay: counted
            self.store.drops.drop("invalid", f"{m.key_expr}: {type(exc).__name__}: {exc}")
        self.fed += 1

    def _on_alive(self, m: Recorded) -> None:
        """A recorded liveliness change (JSON ``{"alive": bool}``)."""
        alive = json.loads(m.payload)["alive"]
        if not isinstance(alive, bool):
            raise ValueError(f"alive is {alive!r}, not true or false")
        self._set_alive(m.key_expr, alive)

    def _jump(self, target_ns: int) -> None:
        """An empty store, then each key's newest message at ``target_ns`` (missions
        first: the other messages are checked against their volumes)."""
        self.store.reset()
        newest = self.data.newest_at(target_ns)
        for i in sorted(newest, key=lambda i: self.data.messages[i].kind != "mission"):
            self._feed(i)
        self._next = max(newest, default=-1) + 1

    def sync(self) -> float:
        """Feed the store up to the clock's time; that time [s from the start]."""
        with self._lock:
            t_s = self.clock.now()
            seeks = self.clock.seeks
            target = self.data.start_ns + to_ns(t_s)
            if seeks != self._seeks or target < self._t_ns or \
                    target - self._t_ns > to_ns(JUMP_S):
                self._jump(target)
                self._seeks = seeks
            self._advance(bisect.bisect_right(self.data.times, target, lo=self._next))
            self._t_ns = target
            return t_s

    def _advance(self, end: int) -> None:
        """Feed the messages from the next one up to ``end`` (excluded) as the live intake
        takes a period's samples: the newest of each key (every telemetry, whose QP times
        are counted), in log order."""
        msgs = self.data.messages
        newest: dict[object, int] = {}
        for i in range(self._next, end):
            key = msgs[i].key_expr
            newest[i if key.endswith("/telemetry") else key] = i
        for i in sorted(newest.values()):
            self._feed(i)
        self._next = max(self._next, end)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="dashboard-replay",
                                            daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sync()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def publish(self, key: str, msg: Message) -> None:
        """Nothing is published in a replay.

        :raises ConfigError: always (the API answers 503).
        """
        raise ConfigError("this dashboard replays a recording: there is no swarm to steer")

    def status(self) -> dict[str, Any]:
        """The replay's state and the closest approach (JSON types; docs/dashboard.md)."""
        t_s = self.sync()
        a = self.data.approach
        return {"file": str(self.data.path), "swarm": self.data.swarm,
                "t_s": round(t_s, 3), "duration_s": round(self.data.duration_s, 3),
                "playing": self.clock.playing, "speed": self.clock.speed,
                "now": a.now(t_s), "so_far": a.so_far(t_s), "closest": a.closest(),
                "truth_samples": len(a.d_m), "messages": len(self.data.messages),
                "fed": self.fed}


class ReplayBody(BaseModel):
    """``POST /api/replay``: any of the time, playing and speed (at least one)."""

    model_config = ConfigDict(extra="forbid")
    t: float | None = Field(None, description="time to show [s from the recording's start]")
    playing: bool | None = Field(None, description="play (true) or pause (false)")
    speed: float | None = Field(None, description=f"times real time, {MIN_SPEED:g}.."
                                f"{MAX_SPEED:g}")

    def refusal(self, duration_s: float) -> str | None:
        """Why the request cannot be done (its values checked here, not by pydantic,
        whose error would echo a NaN that JSON cannot carry); None: it can."""
        if self.t is None and self.playing is None and self.speed is None:
            return "send at least one of t [s], playing, speed"
        if self.t is not None and not 0.0 <= self.t <= duration_s:
            return f"t must be a time of the recording, 0..{duration_s:.3f} s"
        if self.speed is not None and not MIN_SPEED <= self.speed <= MAX_SPEED:
            return f"speed must be {MIN_SPEED:g}..{MAX_SPEED:g} (times real time)"
        return None


def add_replay_routes(app: FastAPI, source: ReplaySource | None,
                      require_token: Callable[[Request], None]) -> None:
    """``GET /api/replay`` (``null`` on a live dashboard, ``source`` None) and, in a
    replay, the guarded ``POST /api/replay``."""

    @app.get("/api/replay")
    def replay_status() -> dict[str, Any] | None:
        return None if source is None else source.status()

    if source is None:
        return

    @app.post("/api/replay", dependencies=[Depends(require_token)])
    def replay_set(body: ReplayBody) -> dict[str, Any]:
        why = body.refusal(source.clock.duration_s)
        if why is not None:
            raise HTTPException(422, why)
        if body.speed is not None:
            source.clock.set_speed(body.speed)
        if body.playing is not None:  # first: a pause then holds exactly the time set
            source.clock.play(body.playing)
        if body.t is not None:
            source.clock.seek(body.t)
        return source.status()
