"""`python -m dashboard` / `swarm dashboard`: parse the arguments, call :func:`run`."""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from protocol.commandline import EXIT_INTERRUPTED, EXIT_REFUSED, setup_logging
from protocol.commandline import parser as commandline_parser
from protocol.errors import SwarmError

if TYPE_CHECKING:
    from dashboard.settings import DashboardSettings

__all__ = ["build_parser", "main", "run"]


def build_parser() -> argparse.ArgumentParser:
    p = commandline_parser(
        prog="swarm dashboard",
        description="Serve the web dashboard: watch the live swarm (top and side views, "
        "planned B-splines, agent table, minimum distance, alerts) and steer it (goals, "
        "start/stop/land) from a browser. Options override the SWARM_DASHBOARD_* "
        "environment variables. Control endpoints need the bearer token: "
        "$SWARM_DASHBOARD_TOKEN, or the contents of --token-file; when neither is "
        "configured one is generated into a file only you may read, whose path is printed "
        "(the token itself never is).")
    p.add_argument("--host", help="interface to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000; 0: a free one)")
    p.add_argument("--token", help=argparse.SUPPRESS)  # refused: see main()
    p.add_argument("--token-file", help="file holding the control API's bearer token; if it "
                   "does not exist, a generated token is written there (mode 0600)")
    p.add_argument("--allowed-origins", metavar="ORIGINS", help="extra origins "
                   "(comma-separated, e.g. https://ops.example) whose pages may use the "
                   "dashboard besides its own")
    p.add_argument("--swarm-id", help="swarm to watch (default 'default')")
    p.add_argument("--zenoh-mode", choices=["client", "peer"])
    p.add_argument("--zenoh-connect", help="router endpoint(s), comma-separated "
                   "(default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-listen", help="endpoints to listen on (peer mode)")
    p.add_argument("--scenario-dir", help="folder of *.toml scenarios for /api/scenarios")
    p.add_argument("--report-dir", help="folder of *.json run reports for /api/reports")
    p.add_argument("--snapshot-hz", type=float, help="WebSocket snapshot rate (default 10)")
    p.add_argument("--replay", metavar="FILE.mcap", help="serve this flight recording "
                   "instead of a live swarm (no Zenoh; swarm replay FILE does this)")
    p.add_argument("--speed", type=float, default=None, help="--replay: times real time, "
                   "0.05 to 100 (default 1)")
    return p


def _replay_source(path: str | None, speed: float | None,
                   settings: DashboardSettings) -> Any:
    """The :class:`~dashboard.replay.ReplaySource` of recording ``path`` (None: none).

    :raises SwarmError: the file cannot be replayed, or the speed is out of range.
    """
    if path is None:
        if speed is not None:
            raise SwarmError("--speed: only with --replay")
        return None
    from dashboard.recording import load
    from dashboard.replay import ReplayClock, ReplaySource

    data = load(path)
    try:
        clock = ReplayClock(data.duration_s, 1.0 if speed is None else speed)
    except ValueError as exc:
        raise SwarmError(f"--speed: {exc}") from None
    return ReplaySource(data, clock, stale_after_s=settings.stale_after_s,
                        forget_after_s=settings.forget_after_s)


def run(settings: object, replay: str | None = None, speed: float | None = None) -> int:
    """Serve until SIGINT/SIGTERM (uvicorn handles the signals); ``replay``: the recording
    to serve instead of the live swarm, played at ``speed``."""
    import socket

    import uvicorn

    from dashboard.app import create_app
    from dashboard.settings import DashboardSettings, resolve_token

    assert isinstance(settings, DashboardSettings)
    source = _replay_source(replay, speed, settings)
    if source is None:
        settings.zenoh()  # fail fast on a bad endpoint
    if settings.token is None and settings.token_file is None:
        settings.token_file = Path(tempfile.mkdtemp(prefix="swarm-dashboard-")) / "token"
    token, generated = resolve_token(settings)
    sock = socket.socket(socket.AF_INET6 if ":" in settings.host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((settings.host, settings.port))
    except OSError as exc:
        sock.close()
        raise SwarmError(f"--port {settings.port}: cannot listen on {settings.host} "
                         f"({exc})") from None
    port = sock.getsockname()[1]
    app = create_app(settings, token, source)
    where = ("from $SWARM_DASHBOARD_TOKEN" if settings.token is not None
             else f"{'(generated) ' if generated else ''}in {settings.token_file}")
    print(f"dashboard token {where}", flush=True)  # never the token: output may be a log
    what = (f"swarm {settings.swarm_id!r} via zenoh {settings.zenoh_mode} "
            f"{settings.zenoh_connect}") if source is None else (
        f"replay of {source.data.path}: swarm {source.data.swarm!r}, "
        f"{source.data.duration_s:.1f} s at {source.clock.speed:g}x")
    print(f"dashboard listening on http://{settings.host}:{port}/ ({what})", flush=True)
    config = uvicorn.Config(app, log_level="warning", ws="websockets-sansio",
                            lifespan="on", timeout_graceful_shutdown=3)
    return _serve(uvicorn.Server(config), sock)


def _serve(server: Any, sock: Any) -> int:
    """Run ``server`` on ``sock`` until SIGINT or SIGTERM: 130 after a SIGINT (Ctrl-C), else
    0. uvicorn handles the signals while it serves and raises the one that stopped it again
    once it has shut down; the handler set here takes that SIGINT whatever this process
    inherited (a shell's background job starts with SIGINT ignored)."""
    interrupted: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: interrupted.append(signum))
    try:
        server.run(sockets=[sock])
    finally:
        signal.signal(signal.SIGINT, previous)
    return EXIT_INTERRUPTED if interrupted else 0


def main(argv: Sequence[str] | None = None, prog: str = "swarm dashboard") -> int:
    """Parse ``argv`` and serve; errors are one line starting with ``prog``."""
    args = build_parser().parse_args(argv)
    setup_logging(args)
    from dashboard.settings import DashboardSettings

    overrides = {k: v for k, v in vars(args).items() if v is not None}
    replay, speed = overrides.pop("replay", None), overrides.pop("speed", None)
    if overrides.pop("token", None) is not None:
        print(f"{prog}: error: --token: a token on the command line is visible to "
              "every user of this machine (ps); set SWARM_DASHBOARD_TOKEN or use --token-file",
              file=sys.stderr, flush=True)
        return EXIT_REFUSED
    try:
        settings = DashboardSettings(**overrides)
        return run(settings, replay, speed)
    except ValidationError as exc:
        errors = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
                           for e in exc.errors())
        print(f"{prog}: error: {errors}", file=sys.stderr, flush=True)
        return EXIT_REFUSED
    except SwarmError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main())
