"""A flood of fake senders at a dashboard, and a watch on its frames.

``python -m faults.flood --zenoh-connect tcp/IP:7447 --swarm-id S --dashboard
http://IP:PORT [--seconds 10] [--hz 10] [--senders 400]`` runs as a zenoh client, logged in
as the sim (``$SWARM_ZENOH_CONFIG`` of :meth:`protocol.auth.Bundle.env`: the one user the
router's ACL lets publish every agent's state), prints ``flood ready``, floods for ``--seconds`` and prints
``flood result {json}`` (:meth:`DashboardFlood.result`). :mod:`faults.rogue` runs the same
flood with ``--dashboard`` once the swarm flies.

Each round (``--hz`` a second) publishes a :class:`~protocol.messages.State` of every fake
id of :func:`flood_ids`: ``--senders`` ids ``f000`` .. (a 0.25 m grid 1 km from any
scenario's volume: crowded, so the dashboard's pairwise alerts are at their largest),
:data:`FLOOD_OVERFLOW` ids ``x000`` .. that with the senders and the swarm's own overflow
the dashboard's 512-agent table, and :data:`FLOOD_LIARS` ids ``l000`` .. stamped 2 min ago
(implausible). States only: the ACL lets a sim publish any agent's state, while a plan or
telemetry needs that agent's own credentials (and a plan reaches every agent: the rogue's
``layouts`` covers that).

A WebSocket client on the dashboard's ``/ws`` (:class:`FrameWatch`) records when each frame
was made (its ``now_ns``, the dashboard's clock) from :data:`BEFORE_S` before the first
round to a second after the last.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from types import FrameType
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import encode_states
from protocol.sequence import seq_origin
from protocol.session import add_zenoh_arguments, zenoh_config_from_args

__all__ = ["FLOOD_LIARS", "FLOOD_OVERFLOW", "DashboardFlood", "FrameWatch", "dashboard_state",
           "flood_ids", "flood_round", "frame_builds", "main"]

FLOOD_SENDERS = 400  # fake senders by default
FLOOD_OVERFLOW = 120  # more fake ids: with the senders and the swarm's own (8 or more) they
# overflow the dashboard's 512-agent table
FLOOD_LIARS = 20  # fake ids whose states are stamped LIAR_LAG_NS ago (implausible)
LIAR_LAG_NS = 120_000_000_000  # twice the plausible clock skew (protocol.plausible)
FLOOD_HZ = 10.0  # rounds per second by default: a state of every fake id each round
FLOOD_AT = np.array([1000.0, 0.0, 1.0])  # the fakes' corner, 1 km from any scenario [m]
FRAME_PERIOD_S = 0.100  # the dashboard's frame period (10 Hz) and the flood's criterion
BEFORE_S = 2.0  # frames watched before the flood [s]
FRAME_SLACK_S = 0.010  # scheduling jitter an interval may add to the period (see result)
#: frame builds over their period a flooded dashboard may have and still be ok: one, a
#: process preempted on a loaded machine; a slowing flood makes many
MAX_SLOW_BUILDS = 1


def flood_ids(senders: int = FLOOD_SENDERS) -> list[str]:
    """The fake ids: ``senders`` ``f`` ids, :data:`FLOOD_OVERFLOW` ``x`` ids and
    :data:`FLOOD_LIARS` ``l`` ids."""
    return ([f"f{i:03d}" for i in range(senders)] + [f"x{i:03d}" for i in range(FLOOD_OVERFLOW)]
            + [f"l{i:03d}" for i in range(FLOOD_LIARS)])


def _fake_at(n: int) -> np.ndarray:
    """Where the ``n`` fakes hover, shape (n, 3): a 0.25 m grid 1 km from any scenario's
    volume [m]."""
    i = np.arange(n)
    return FLOOD_AT + np.stack([0.25 * (i % 24), 0.25 * (i // 24), np.zeros(n)], axis=1)


def flood_round(swarm: str, ids: Sequence[str], k: int,
                now_ns: int) -> Iterator[tuple[str, str, bytes]]:
    """Round ``k`` of the flood, ``(kind, key, payload)``: a state of every id of ``ids``
    (kind ``flood_state``; the liars' ``flood_implausible``, stamped 2 min ago), encoded
    as the sim encodes its states (:func:`protocol.codec.encode_states`)."""
    seq = seq_origin(now_ns / 1e9) + k
    pos = _fake_at(len(ids))
    vel = np.tile([0.1, 0.0, 0.0], (len(ids), 1))
    liar = np.array([a.startswith("l") for a in ids])
    for mask, kind, stamp in ((~liar, "flood_state", now_ns),
                              (liar, "flood_implausible", now_ns - LIAR_LAG_NS)):
        senders = [a for a, m in zip(ids, mask, strict=True) if m]
        payloads = encode_states(senders, seq, stamp, pos[mask], vel[mask],
                                 np.zeros(len(senders), dtype=bool))
        for aid, payload in zip(senders, payloads, strict=True):
            yield kind, keys.state_key(swarm, aid), payload


_MADE = re.compile(r'"now_ns":(\d+)')


class FrameWatch:
    """A WebSocket client of the dashboard's ``/ws`` (its own thread): when each frame was
    made (the frame's ``now_ns``), how many agents it shows and how many of ``ids`` (the
    swarm's own) among them. Frames are not parsed (the client stays cheap)."""

    def __init__(self, url: str, ids: Sequence[str]) -> None:
        self.url = url
        self.ids = list(ids)
        self.frames: list[tuple[float, int, int]] = []  # (made [s, the dashboard's clock],
        # agents, of them in ``ids``)
        self.error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-watch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10.0)

    def _run(self) -> None:
        from websockets.sync.client import connect

        try:
            with connect(self.url, max_size=None, open_timeout=10) as ws:
                while not self._stop.is_set():
                    frame = ws.recv(timeout=5)
                    if not isinstance(frame, str) or (m := _MADE.search(frame[:300])) is None:
                        continue
                    self.frames.append((int(m.group(1)) / 1e9,
                                        frame.count('"position_source":'),
                                        sum(f'"id":"{a}"' in frame for a in self.ids)))
        except Exception as exc:  # the dashboard gone or silent: said in the result
            self.error = f"{type(exc).__name__}: {exc}"[:300]

    def window(self, t_from: float, t_to: float) -> dict[str, Any]:
        """The frames made in ``[t_from, t_to]`` [s, wall clock]: how many, their intervals
        (median, 90th percentile, largest) [ms], the most agents one showed and the fewest
        of ``ids``."""
        made = [f for f in self.frames if t_from <= f[0] <= t_to]
        gaps = np.diff([f[0] for f in made]) * 1e3 if len(made) > 1 else np.zeros(0)

        def ms(q: float) -> float | None:
            return round(float(np.percentile(gaps, q)), 1) if len(gaps) else None

        return {"frames": len(made), "window_s": round(t_to - t_from, 2),
                "interval_p50_ms": ms(50), "interval_p90_ms": ms(90), "interval_max_ms": ms(100),
                "agents_max": max((f[1] for f in made), default=0),
                "ids_shown": min((f[2] for f in made), default=0), "ids": len(self.ids),
                "ws_error": self.error}


def _get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def dashboard_state(base: str) -> dict[str, Any]:
    """The dashboard's health and refusals now: ``alive`` (``/healthz`` answered), its
    ``agents``, ``intake`` (samples taken and superseded), ``dropped`` (``/api/snapshot``'s
    counts per reason) and ``ws_skipped`` (frames made but skipped because a WebSocket
    client had not taken the one before: a slow client, ``/metrics``) and the frames' build
    times (:func:`frame_builds`)."""
    try:
        health = _get_json(f"{base}/healthz")
        snap = _get_json(f"{base}/api/snapshot")
        with urllib.request.urlopen(f"{base}/metrics", timeout=5) as r:
            samples = _samples(r.read().decode())
    except (OSError, ValueError) as exc:
        return {"alive": False, "error": f"{type(exc).__name__}: {exc}"[:300]}
    skipped = samples.get(("swarm_dashboard_ws_frames_skipped_total", ""))
    return {"alive": bool(health.get("ok")), "agents": int(health.get("agents", 0)),
            "intake": health.get("intake", {}), "dropped": snap.get("dropped", {}),
            "ws_skipped": int(skipped) if skipped is not None else None,
            **frame_builds(samples)}


def _samples(text: str) -> dict[tuple[str, str], float]:
    """A Prometheus exposition's samples by (name, ``le`` label or "").

    :raises ValueError: the text is not an exposition."""
    from prometheus_client.parser import text_string_to_metric_families

    return {(smp.name, smp.labels.get("le", "")): smp.value
            for fam in text_string_to_metric_families(text) for smp in fam.samples}


def frame_builds(samples: dict[tuple[str, str], float]) -> dict[str, Any]:
    """From the dashboard's ``swarm_dashboard_frame_build_seconds`` histogram: how many
    frames it built (``builds``), how many took longer than the frame period
    (``builds_over_period``) and the bucket bound under which 99 % of them were built
    (``build_p99_le_ms``); empty without that histogram."""
    name = "swarm_dashboard_frame_build_seconds_bucket"
    buckets = sorted((float(le), n) for (nm, le), n in samples.items() if nm == name)
    if not buckets or buckets[-1][1] == 0:
        return {}
    total = buckets[-1][1]
    within = next((n for le, n in buckets if abs(le - FRAME_PERIOD_S) < 1e-9), 0.0)
    p99 = next(le for le, n in buckets if n >= 0.99 * total)
    return {"builds": int(total), "builds_over_period": int(total - within),
            "build_p99_le_ms": round(1e3 * p99, 1) if p99 != float("inf") else None}


class DashboardFlood:
    """The flood at a dashboard (its own thread): once ``ready()`` (the rogue: a plan of
    every real agent was seen), :func:`flood_round` at ``hz`` for ``seconds``, each message
    through ``put(key, payload)``, with a :class:`FrameWatch` on the dashboard's ``/ws``;
    :meth:`result` then has the window's frames and the dashboard's state. ``ids``: the
    swarm's own agents, whose presence in the frames is counted."""

    def __init__(self, put: Callable[[str, bytes], None], swarm: str, ids: Sequence[str],
                 base: str, seconds: float, stop: threading.Event,
                 ready: Callable[[], bool] = lambda: True, hz: float = FLOOD_HZ,
                 senders: int = FLOOD_SENDERS) -> None:
        self.put, self.swarm, self.base, self.seconds = put, swarm, base, seconds
        self.stop, self.ready, self.hz = stop, ready, hz
        self.fakes = flood_ids(senders)
        self.sent: dict[str, int] = {}
        self.rounds = 0
        self.window: tuple[float, float] | None = None  # [s, wall clock]
        self.watch = FrameWatch(base.replace("http", "ws", 1) + "/ws", ids)
        self._thread = threading.Thread(target=self._run, name="dashboard-flood", daemon=True)

    def start(self) -> None:
        self.watch.start()
        self._thread.start()

    def _run(self) -> None:
        while not self.stop.is_set() and not self.ready():
            self.stop.wait(0.2)
        self.stop.wait(BEFORE_S)  # frames without the flood, to compare with
        t_start = t_next = time.monotonic()
        w_start, k = time.time(), 0
        while not self.stop.is_set() and time.monotonic() < t_start + self.seconds:
            try:
                for kind, key, payload in flood_round(self.swarm, self.fakes, k,
                                                      time.time_ns()):
                    self.put(key, payload)
                    self.sent[kind] = self.sent.get(kind, 0) + 1
            except Exception:  # the session is closing: the flood is ending
                break
            k = self.rounds = k + 1
            t_next += 1.0 / self.hz
            self.stop.wait(max(0.0, t_next - time.monotonic()))
        if k:
            self.window = (w_start, time.time())
            self.stop.wait(1.0)  # a second of frames after it

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def result(self) -> dict[str, Any]:
        """The flood's window (frames, intervals), the same of the :data:`BEFORE_S` before it
        (``before``), the dashboard's state now (:func:`dashboard_state`), and what was
        sent; ``ok``: it is alive, no frame took longer than :data:`FRAME_PERIOD_S` to build
        and its frames kept the 10 Hz period: at least 90 % of the frames made, and the 90th
        percentile of their intervals within :data:`FRAME_PERIOD_S` plus
        :data:`FRAME_SLACK_S` (an idle dashboard's intervals scatter a few ms either side of
        the period: a late frame, then one on time)."""
        self.join(5.0)
        state = dashboard_state(self.base)  # while the watch is a client (ws_skipped)
        self.watch.stop()
        out: dict[str, Any] = {"rounds": self.rounds, "senders": len(self.fakes),
                               "hz": self.hz, "sent": dict(self.sent)}
        if self.window is not None:
            out.update(self.watch.window(*self.window))
            before = self.watch.window(self.window[0] - BEFORE_S, self.window[0])
            out["before"] = {k: before[k] for k in ("frames", "interval_p50_ms",
                                                   "interval_p90_ms")}
        out.update(state)
        p90, frames = out.get("interval_p90_ms"), out.get("frames", 0)
        want = 0.9 * out.get("window_s", 0.0) / FRAME_PERIOD_S
        out["ok"] = bool(out["alive"] and p90 is not None and frames >= want
                         and p90 <= 1e3 * (FRAME_PERIOD_S + FRAME_SLACK_S)
                         and out.get("builds_over_period", 0) <= MAX_SLOW_BUILDS)
        return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m faults.flood",
        description="Flood a dashboard with fake senders' states and time its frames. Prints "
        "'flood ready', then 'flood result {json}'.")
    add_zenoh_arguments(p)
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--dashboard", required=True, metavar="URL", help="http://IP:PORT")
    p.add_argument("--seconds", type=float, default=10.0, help="how long the flood lasts [s]")
    p.add_argument("--hz", type=float, default=FLOOD_HZ, help="rounds per second")
    p.add_argument("--senders", type=int, default=FLOOD_SENDERS, help="fake senders")
    args = p.parse_args(argv)
    if not 0 < args.hz <= 100 or not 0 < args.senders <= 1000:
        p.error("need 0 < --hz <= 100 and 0 < --senders <= 1000")
    import zenoh

    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    with zenoh.open(zenoh_config_from_args(args).to_zenoh()) as session:
        def put(key: str, payload: bytes) -> None:
            session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)

        flood = DashboardFlood(put, args.swarm_id, [], args.dashboard.rstrip("/"),
                               args.seconds, stop, hz=args.hz, senders=args.senders)
        flood.start()
        print("flood ready", flush=True)
        flood.join(args.seconds + 10.0)
        print(f"flood result {json.dumps(flood.result(), sort_keys=True)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
