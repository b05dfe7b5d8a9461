"""The dashboard's web app: the page, a WebSocket stream of snapshots, a JSON API and the
control API (see docs/dashboard.md).

:func:`create_app` takes the settings, the bearer token and optionally a ready bridge (tests
inject one built on a plain :class:`~dashboard.bridge.SwarmStore`); without one, the app's
lifespan starts a :class:`~dashboard.bridge.ZenohBridge` and closes it on shutdown.

WebSocket back-pressure: one broadcaster task builds the snapshot at ``snapshot_hz`` while
any client is connected and offers it to every client's single-slot mailbox; each client's
sender coroutine sends the newest frame when its previous send has finished. A slow browser
therefore gets fewer frames (the skipped ones are counted), and memory never grows.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import secrets
import signal
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib.resources import files
from pathlib import Path
from typing import Any, Literal

import orjson
from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, Field, field_validator
from starlette.websockets import WebSocketDisconnect, WebSocketState

from dashboard.bridge import (
    Bridge,
    GoalError,
    SwarmStore,
    ZenohBridge,
    control_message,
    goal_mission,
)
from dashboard.folders import (
    FileRefused,
    ScenarioListing,
    report_files,
    scenario_request,
    scenarios,
    strip_report,
)
from dashboard.guard import OriginGuard
from dashboard.metrics import DashboardMetrics
from dashboard.replay import ReplaySource, add_replay_routes
from dashboard.settings import DashboardSettings
from protocol import keys
from protocol.errors import ConfigError, SwarmError
from protocol.files import check_writable
from protocol.messages import Command
from protocol.processes import ManagedProcess

__all__ = ["ControlBody", "GoalBody", "ScenarioBody", "SnapshotHub", "create_app"]

STATIC = Path(str(files("dashboard") / "static"))


# --------------------------------------------------------------------------- bodies
class GoalBody(BaseModel):
    goal: tuple[float, float, float] = Field(description="goal x, y, z [m; world frame]")

    @field_validator("goal")
    @classmethod
    def _finite(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("goal coordinates must be finite numbers [m]")
        return v


class ControlBody(BaseModel):
    command: Literal["start", "stop", "land", "hold"]


class ScenarioBody(BaseModel):
    scenario: str = Field(min_length=1, max_length=256,
                          description="preset, antipodal:N, random:N:SEED or a .toml file name "
                                      "in the scenario directory")


# --------------------------------------------------------------------------- websocket hub
class _Client:
    """One WebSocket client's mailbox: the newest frame only."""

    __slots__ = ("closed", "event", "frame", "sent", "skipped")

    def __init__(self) -> None:
        self.frame: str | None = None
        self.event = asyncio.Event()
        self.closed = False
        self.sent = 0
        self.skipped = 0

    def offer(self, frame: str) -> None:
        if self.frame is not None:
            self.skipped += 1  # the previous frame was never sent: drop it
        self.frame = frame
        self.event.set()


class SnapshotHub:
    """Clients and the broadcaster; all methods run on the event loop."""

    def __init__(self, store: SwarmStore, hz: float,
                 on_build: Callable[[float], None] | None = None) -> None:
        self.store = store
        self.period_s = 1.0 / hz
        self.on_build = on_build  # each frame's build time [s] (the metrics' histogram)
        self.latest: tuple[float, dict[str, Any]] | None = None  # (monotonic [s], snapshot)
        self.clients: set[_Client] = set()
        self.frames = 0
        self._wake = asyncio.Event()

    def register(self) -> _Client:
        c = _Client()
        self.clients.add(c)
        self._wake.set()
        return c

    def unregister(self, c: _Client) -> None:
        c.closed = True
        c.event.set()
        self.clients.discard(c)

    @property
    def skipped(self) -> int:
        return sum(c.skipped for c in self.clients)

    def frame(self) -> str:
        """The snapshot as a JSON text frame (runs in a worker thread; orjson: a tenth of
        the standard library's time with hundreds of agents); its build time goes to
        :attr:`on_build`."""
        t0 = time.perf_counter()
        snap = self.store.snapshot()
        text = orjson.dumps(snap, option=orjson.OPT_SERIALIZE_NUMPY).decode()
        self.latest = (time.monotonic(), snap)
        if self.on_build is not None:
            self.on_build(time.perf_counter() - t0)
        return text

    def fresh_snapshot(self) -> dict[str, Any] | None:
        """The last frame's snapshot if it is at most two periods old, else None."""
        latest = self.latest
        if latest is None or time.monotonic() - latest[0] > 2.0 * self.period_s:
            return None
        return latest[1]

    async def broadcast(self) -> None:
        """Build and offer a snapshot every period while someone listens, on a fixed
        schedule (a late wake-up does not delay the frames after it; a build longer than a
        period skips ahead instead of bursting)."""
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            if not self.clients:
                self._wake.clear()
                await self._wake.wait()
                due = loop.time()
            try:  # O(n^2) in the agents: built off the event loop
                frame = await asyncio.to_thread(self.frame)
            except Exception as exc:  # a bad picture must not end the stream: counted
                self.store.drops.drop("snapshot_failed", f"{type(exc).__name__}: {exc}")
            else:
                self.frames += 1
                for c in list(self.clients):
                    c.offer(frame)
            due = max(due + self.period_s, loop.time())
            await asyncio.sleep(due - loop.time())

    async def pump(self, ws: WebSocket, c: _Client) -> None:
        """Send the newest frame whenever the previous send has completed."""
        while not c.closed:
            await c.event.wait()
            c.event.clear()
            frame, c.frame = c.frame, None
            if frame is None or c.closed:
                continue
            await ws.send_text(frame)
            c.sent += 1


# --------------------------------------------------------------------------- app
class _BridgeSlot:
    """The app's bridge: the injected one, or the Zenoh bridge its lifespan starts."""

    def __init__(self, bridge: Bridge | None) -> None:
        self.bridge = bridge

    def get(self) -> Bridge:
        """The bridge; HTTP 503 while the dashboard is starting."""
        if self.bridge is None:
            raise HTTPException(503, "the dashboard is starting")
        return self.bridge

    def publish(self, key: str, msg: Any) -> None:
        """Publish ``msg`` on ``key``; HTTP 503 when the bridge cannot."""
        try:
            self.get().publish(key, msg)
        except ConfigError as exc:
            raise HTTPException(503, str(exc)) from None


def _lifespan(store: SwarmStore, slot: _BridgeSlot, settings: DashboardSettings) -> Any:
    """The app's lifespan: the Zenoh bridge (unless one was injected) and the snapshot
    broadcaster run while the app does; the run launcher is stopped at the end."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        own: ZenohBridge | None = None
        if slot.bridge is None:
            own = ZenohBridge(store, settings.zenoh(), 1.0 / settings.snapshot_hz)
            own.start()
            slot.bridge = own
            app.state.intake = own.intake
        if isinstance(slot.bridge, ReplaySource):
            slot.bridge.start()
        hub = SnapshotHub(store, settings.snapshot_hz, app.state.metrics.frame_build.observe)
        app.state.hub = hub
        task = asyncio.create_task(hub.broadcast(), name="snapshot-broadcast")
        try:
            yield
        finally:
            app.state.runner.stop()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if own is not None:
                await asyncio.to_thread(own.close)
            if isinstance(slot.bridge, ReplaySource):
                await asyncio.to_thread(slot.bridge.close)

    return lifespan


def _token_check(token: str) -> Callable[[Request], None]:
    """The dependency that guards the control API: ``Authorization: Bearer <token>``."""

    def require_token(request: Request) -> None:
        header = request.headers.get("authorization", "")
        scheme, _, given = header.partition(" ")
        if scheme.lower() != "bearer" or not secrets.compare_digest(
                given.strip().encode(), token.encode()):
            raise HTTPException(401, "missing or wrong token: send 'Authorization: Bearer "
                                     "<token>' (the token is in the file the dashboard "
                                     "names when it starts)",
                                headers={"WWW-Authenticate": "Bearer"})

    return require_token


def create_app(settings: DashboardSettings, token: str, bridge: Bridge | None = None) -> FastAPI:
    """The FastAPI app. ``bridge=None``: connect to the swarm over Zenoh in the lifespan; a
    :class:`~dashboard.replay.ReplaySource`: serve its recording (and ``/api/replay``)."""
    store = bridge.store if bridge is not None else SwarmStore(
        settings.swarm_id, stale_after_s=settings.stale_after_s,
        forget_after_s=settings.forget_after_s)
    slot = _BridgeSlot(bridge)
    app = FastAPI(title="swarm dashboard", version="1",
                  lifespan=_lifespan(store, slot, settings),
                  description="Watch and steer a live drone swarm (see docs/dashboard.md).")
    app.state.runner = RunLauncher(settings)
    app.add_middleware(OriginGuard, host=settings.host, extra_origins=settings.extra_origins(),
                       drops=store.drops)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    _add_page_routes(app, store)
    _add_read_routes(app, store, settings)
    _add_control_routes(app, store, settings, slot, _token_check(token))
    add_replay_routes(app, bridge if isinstance(bridge, ReplaySource) else None,
                      _token_check(token))
    _add_websocket(app)
    return app


def _add_page_routes(app: FastAPI, store: SwarmStore) -> None:
    """The page, its favicon, the health check and the Prometheus metrics."""

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> HTMLResponse:
        return HTMLResponse((STATIC / "index.html").read_text(encoding="utf-8"))

    @app.get("/healthz")
    def healthz(request: Request) -> dict[str, Any]:
        out = {"ok": True, "swarm": store.swarm, "connected": store.connected,
               "agents": len(store.agent_ids())}
        intake = getattr(request.app.state, "intake", None)
        if intake is not None:  # the Zenoh bridge's: samples drained, and replaced unread
            out["intake"] = {"taken": intake.taken, "superseded": intake.superseded}
        return out

    metrics = app.state.metrics = DashboardMetrics(store, lambda: getattr(app.state, "hub", None))

    @app.get("/metrics")
    def metrics_page() -> Response:
        return Response(metrics.text(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response(status_code=204)


def _add_read_routes(app: FastAPI, store: SwarmStore, settings: DashboardSettings) -> None:
    """The read-only JSON API: snapshot, one agent, reports, scenarios."""

    @app.get("/api/snapshot")
    def snapshot() -> dict[str, Any]:
        return store.snapshot()

    @app.get("/api/agents/{agent_id}")
    def agent(agent_id: str) -> dict[str, Any]:
        for a in store.snapshot()["agents"]:
            if a["id"] == agent_id:
                return a  # type: ignore[no-any-return]
        raise HTTPException(404, f"unknown agent {agent_id!r}")

    @app.get("/api/reports")
    def reports() -> dict[str, Any]:
        live = [{"source": r["source"], "received_at": r["received_at"],
                 "report": strip_report(r["report"])} for r in store.reports()]
        files, more = report_files(settings.report_dir)
        return {"live": live, "files": files, "files_truncated": more}

    listing = ScenarioListing()  # each file parsed again only once it changed

    @app.get("/api/scenarios")
    def list_scenarios() -> dict[str, Any]:
        return scenarios(settings.scenario_dir, listing)


def _add_control_routes(app: FastAPI, store: SwarmStore, settings: DashboardSettings,
                        slot: _BridgeSlot, require_token: Callable[[Request], None]) -> None:
    """The control API (bearer token): an agent's goal, swarm commands, starting a run."""
    guarded = [Depends(require_token)]

    @app.post("/api/agents/{agent_id}/goal", dependencies=guarded)
    def set_goal(agent_id: str, body: GoalBody) -> dict[str, Any]:
        b = slot.get()
        try:
            msg = goal_mission(store, agent_id, body.goal, b.next_seq(f"mission/{agent_id}"),
                               time.time())
        except GoalError as exc:
            raise HTTPException(exc.status, str(exc)) from None
        slot.publish(keys.mission_key(store.swarm, agent_id), msg)
        return {"ok": True, "agent": agent_id, "goal_m": [float(x) for x in msg.goal_m],
                "key": keys.mission_key(store.swarm, agent_id)}

    @app.post("/api/control", dependencies=guarded)
    def control(body: ControlBody) -> dict[str, Any]:
        b = slot.get()
        msg = control_message(Command(body.command), b.next_seq("control"), time.time())
        slot.publish(keys.control_key(store.swarm), msg)
        return {"ok": True, "command": body.command, "key": keys.control_key(store.swarm)}

    @app.post("/api/scenario", dependencies=guarded)
    def start_scenario(body: ScenarioBody) -> JSONResponse:
        try:
            spec = scenario_request(body.scenario, settings.scenario_dir)
        except FileRefused as exc:
            raise HTTPException(422, str(exc)) from None
        if isinstance(slot.bridge, ReplaySource):
            raise HTTPException(409, "this dashboard replays a recording: it starts no run")
        runner: RunLauncher = app.state.runner
        if runner.running():
            raise HTTPException(409, f"a run started from here is still flying ({runner.spec})")
        if store.alive_count("sim") or store.alive_count(keys.Role.AGENT):
            raise HTTPException(409, "a swarm is already flying on this router and swarm id "
                                "(a sim or agents are alive): stop it first")
        try:
            pid = runner.start(spec)
        except (SwarmError, OSError) as exc:
            raise HTTPException(503, f"cannot start the run: {exc}") from None
        return JSONResponse(status_code=202, content={
            "started": body.scenario.strip(), "pid": pid, "log": str(runner.log_path),
            "report": str(runner.report_path)})


def _add_websocket(app: FastAPI) -> None:
    """``/ws``: the snapshot stream (see :class:`SnapshotHub`)."""

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        hub: SnapshotHub = websocket.app.state.hub
        client = hub.register()
        sender = asyncio.create_task(hub.pump(websocket, client))
        try:
            while True:  # read until the browser goes away (it sends nothing we need)
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    break
        except WebSocketDisconnect:
            pass
        finally:
            hub.unregister(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect,
                                     RuntimeError, OSError):
                await sender
            if websocket.client_state == WebSocketState.CONNECTED:
                with contextlib.suppress(RuntimeError, OSError):
                    await websocket.close()


# --------------------------------------------------------------------------- runs
class RunLauncher:
    """Starts a scenario run (``swarm up SCENARIO`` on the dashboard's own router and swarm
    id: sim, coordinator and one process per agent) for ``POST /api/scenario``; at most one
    at a time. The run is a :class:`~protocol.processes.ManagedProcess` in a session of its
    own, its output in ``run-<stamp>.log`` beside its report; stopped (SIGINT, then SIGKILL)
    when the dashboard stops."""

    def __init__(self, settings: DashboardSettings) -> None:
        self.settings = settings
        self.proc: ManagedProcess | None = None
        self.spec = ""
        self.log_path: Path | None = None
        self.report_path: Path | None = None

    def running(self) -> bool:
        return self.proc is not None and self.proc.alive()

    def start(self, spec: str) -> int:
        """Launch ``swarm up spec``; returns its pid."""
        out = self.settings.report_dir or Path(tempfile.mkdtemp(prefix="swarm-dashboard-runs-"))
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.report_path = check_writable(out / f"run-{stamp}.json")  # SwarmError if not
        self.log_path = out / f"run-{stamp}.log"
        connect = self.settings.zenoh_connect.split(",")[0]
        argv = [sys.executable, "-m", "coordinator.launcher", spec, "--router", connect,
                "--swarm-id", self.settings.swarm_id, "--json", str(self.report_path),
                "--quiet"]
        if self.proc is not None:
            self.proc.close()  # the previous run, finished: release its pipe
        self.proc = ManagedProcess(argv, name=f"swarm up {spec}", log_path=self.log_path)
        self.spec = spec
        return self.proc.pid

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGINT the running run's process group, SIGKILL after ``timeout_s``."""
        if not self.running():
            return
        assert self.proc is not None
        self.proc.stop(timeout_s, sig=signal.SIGINT)
        self.proc.close()
