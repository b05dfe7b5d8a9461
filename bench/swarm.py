"""The bench's swarm part, benchmarks of the distributed swarm:

- :func:`bench_latency`: plan-message latency, publish -> decoded at a neighbour, over
  loopback TCP through a router (the deployment layout), with a direct peer-to-peer link
  measured in the same run as the baseline;
- :func:`bench_scale`: `swarm up --agents N` for several N: missed control periods, the
  sim's failsafe brakes of live agents' drones, whether that is real time (< 1 % missed and
  no failsafe brake), memory per agent process, success, min distance; and the headroom
  rows: the same flight with CPU thieves (:mod:`bench.cpu_thief`) taking a fixed
  share of the machine away, as a busy hour on a shared machine does; and the
  constant-density rows (random:N:SEED, plans batched or personal), with the messages and
  plans an agent received and its CPU per period (:func:`density_table`);
- :func:`latency_table`, :func:`scale_table`: both as :class:`bench.tables.Table`;
  :func:`format_tables`: both as fixed-width text.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zenoh

from bench.cpu_thief import Taken, steal_cpu
from bench.tables import Table
from coordinator.swarm import ROOT, Swarm, free_port
from protocol import keys
from protocol.codec import decode_from_key, encode
from protocol.messages import Plan, PlanStatus
from protocol.session import ZenohConfig, declare_stream_publisher

__all__ = ["bench_latency", "bench_scale", "density_table", "format_tables", "latency_table",
           "scale_table"]

#: the real-time criterion: fewer missed periods than this [%] (the bench's real time also
#: wants no failsafe brake)
MISSED_PCT_MAX = 1.0


def _within_missed(missed: float | None) -> bool | None:
    """Whether a flight's missed periods [%] meet :data:`MISSED_PCT_MAX` (None: unknown)."""
    return None if missed is None else missed < MISSED_PCT_MAX


def _is_headroom(row: dict[str, Any]) -> bool:
    """A row flown while CPU thieves took part of the machine."""
    return "cpu_taken_asked" in row


def _measure(pub_cfg: ZenohConfig, sub_cfg: ZenohConfig, n_msgs: int, period_s: float,
             swarm: str) -> list[float]:
    key = keys.plan_key(swarm, "a1")
    lat: list[float] = []
    sent: dict[int, float] = {}
    got = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = decode_from_key(str(sample.key_expr), sample.payload, Plan, swarm)
        t = sent.get(msg.seq)
        if t is not None:
            lat.append((time.perf_counter() - t) * 1e3)
        if msg.seq == -1 or len(lat) >= n_msgs:
            got.set()

    ctrl = np.random.default_rng(0).uniform(-1, 1, (6, 3))
    with zenoh.open(sub_cfg.to_zenoh()) as sub_s, zenoh.open(pub_cfg.to_zenoh()) as pub_s:
        sub = sub_s.declare_subscriber(keys.all_plans_key(swarm), on_sample)
        pub = declare_stream_publisher(pub_s, key)
        deadline = time.monotonic() + 10.0
        warm = 0
        while not lat and time.monotonic() < deadline:  # wait until the route exists
            sent[warm] = time.perf_counter()
            pub.put(encode(_plan(warm, ctrl)))
            warm += 1
            time.sleep(0.01)
        lat.clear()
        base = warm + 10
        for i in range(n_msgs):
            seq = base + i
            t = time.perf_counter()
            sent[seq] = t  # before encoding: the latency includes encode + decode
            pub.put(encode(_plan(seq, ctrl)))
            time.sleep(max(0.0, t + period_s - time.perf_counter()))
        got.wait(2.0)
        sub.undeclare()
        pub.undeclare()
    return lat


def _plan(seq: int, ctrl: np.ndarray) -> Plan:
    now = time.time_ns()
    return Plan(sender="a1", seq=seq, stamp_ns=now, ctrl_pts_m=ctrl, t0_ns=now, horizon_s=3.0,
                degree=3, r_safe_m=0.4, v_max_mps=1.732, status=PlanStatus.OK)


def _summary(name: str, lat: list[float], n_msgs: int) -> dict[str, Any]:
    a = np.asarray(lat) if lat else np.array([np.nan])
    return {"path": name, "sent": n_msgs, "received": len(lat),
            "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(np.max(a))}


def bench_latency(n_msgs: int = 1000, period_s: float = 0.005) -> dict[str, Any]:
    """Plan latency [ms] publish -> decoded at the subscriber: through a router process
    (both ends Zenoh clients over tcp/127.0.0.1), and, as the baseline, peer to peer."""
    rows = []
    with Swarm("benchlat") as swarm:
        swarm.start_router()
        rows.append(_summary("client -> router -> client",
                             _measure(swarm.client_config("agent-a1"), swarm.client_config(),
                                      n_msgs, period_s, "benchlat"), n_msgs))
    ep = f"tcp/127.0.0.1:{free_port()}"
    listener = ZenohConfig(mode="peer", listen=[ep])
    dialer = ZenohConfig(mode="peer", connect=[ep])
    rows.append(_summary("peer -> peer (baseline)",
                         _measure(dialer, listener, n_msgs, period_s, "benchlat"), n_msgs))
    out = dict(rows[0])
    out["rows"] = rows
    return out


class _Run(NamedTuple):
    """One `swarm up` flight of the bench: ``mode`` is its ``--plan-batches``."""

    agents: int
    mode: str = "off"
    sched: str = "batch"
    steal: float = 0.0
    scenario: str | None = None  # None: antipodal:N (paper-8 for 8)
    record: bool = True  # False: --no-record

    @property
    def name(self) -> str:
        return (f"{self.agents}" + {"off": "", "on": "-batches", "near": "-near"}[self.mode]
                + ("-normal" if self.sched == "normal" else "")
                + (f"-taken-{self.steal:g}" if self.steal else "")
                + ("" if self.record else "-unrecorded")
                + (f"-{self.scenario.replace(':', '_')}" if self.scenario else ""))


def bench_scale(ns: Sequence[int] = (8, 16, 32, 64), duration_s: float | None = None,
                timeout_s: float = 600.0, log_dir: str | Path | None = None,
                batched: Sequence[int] = (),
                batched_normal: Sequence[int] = (),
                headroom: Sequence[tuple[int, float]] = (),
                unrecorded: Sequence[int] = (),
                density: Sequence[int] = (), density_modes: Sequence[str] = ("near",),
                density_seed: int = 1) -> list[dict[str, Any]]:
    """`swarm up --agents N` for each N (antipodal:N, paper-8 for 8): missed periods
    during the flight, failsafe brakes, real time (< 1 % missed, no failsafe brake), agent
    RSS, success, min distance,
    termination time; then for each N in ``batched`` the same with ``--plan-batches on``
    (the router batches the plans), and for each N in ``batched_normal`` batched with
    ``--agent-sched normal`` (the baseline of the agents' SCHED_BATCH policy, in the same
    run), and for each ``(N, cores)`` in ``headroom`` N batched while two CPU thieves take
    ``cores`` of the machine (row key ``cpu_taken_cores``: what they measured taking), and
    for each N in ``unrecorded`` N direct with ``--no-record`` (the cost of the flight
    recording, which every other run makes: row keys ``recorded``, ``recorder_cores``);
    then the constant-density rows: ``random:N:density_seed`` (its box grows as sqrt(N)) for
    each N in ``density`` and each ``--plan-batches`` mode in ``density_modes``, with what
    an agent received (:func:`density_table`).
    ``log_dir``: keep each run's logs and report under ``log_dir/<row>`` (default:
    discarded)."""
    runs = [*(_Run(n) for n in ns), *(_Run(n, "on") for n in batched),
            *(_Run(n, "on", "normal") for n in batched_normal),
            *(_Run(n, "on", steal=float(c)) for n, c in headroom),
            *(_Run(n, record=False) for n in unrecorded),
            *(_Run(n, m, scenario=f"random:{n}:{density_seed}")
              for n in density for m in density_modes)]
    return [_flight(run, duration_s, timeout_s, log_dir) for run in runs]


def _flight(run: _Run, duration_s: float | None, timeout_s: float,
            log_dir: str | Path | None) -> dict[str, Any]:
    """Fly ``run`` with `swarm up` and return its row."""
    n = run.agents
    with tempfile.TemporaryDirectory(prefix=f"bench-scale-{n}-") as tmp_dir:
        tmp = Path(log_dir) / run.name if log_dir is not None else Path(tmp_dir)
        tmp.mkdir(parents=True, exist_ok=True)
        path = Path(tmp) / "report.json"
        argv = [sys.executable, "-m", "coordinator.cli", "up",
                *([run.scenario] if run.scenario else ["--agents", str(n)]),
                "--json", str(path), "--quiet", "--swarm-id", f"bench{n}",
                "--logs", str(Path(tmp) / "logs"),
                "--plan-batches", run.mode, "--agent-sched", run.sched]
        if duration_s is not None:
            argv += ["--duration", str(duration_s)]
        if not run.record:
            argv.append("--no-record")
        t0 = time.monotonic()
        with (steal_cpu(run.steal) if run.steal else contextlib.nullcontext()) as taken:
            try:
                proc = subprocess.run(argv, capture_output=True, text=True,
                                      timeout=timeout_s, cwd=ROOT)
                rc: int | None = proc.returncode
            except subprocess.TimeoutExpired:
                rc = None
        row: dict[str, Any] = {"agents": n, "plan_batches": run.mode != "off",
                               "plan_mode": run.mode, "agent_sched": run.sched,
                               "exit_code": rc, "wall_s": time.monotonic() - t0,
                               "recorded": run.record}
        if run.scenario:
            row["density"] = True
        if isinstance(taken, Taken):
            row.update({"cpu_taken_asked": taken.asked_cores,
                        "cpu_taken_cores": taken.cores, "thief_nice": taken.nice,
                        "cpu_count": os.cpu_count()})
        if rc == 2:
            row["error"] = proc.stderr.strip()[-500:]
        if path.exists():
            row.update(_report_row(json.loads(path.read_text())))
        else:
            row.update({"success": False, "real_time_ok": False})
        return row


def _mean(values: list[Any]) -> float | None:
    got = [float(v) for v in values if v is not None]
    return sum(got) / len(got) if got else None


def _report_row(r: dict[str, Any]) -> dict[str, Any]:
    """A row's figures from its run report."""
    missed = r.get("missed_periods_pct")
    cpu = r.get("launcher", {}).get("cpu_in_flight", {})
    per = r.get("per_agent", [])
    return {
        "scenario": r["scenario"], "success": r["success"], "arrived": r["arrived"],
        "missed_periods_pct": missed,
        "failsafe_brakes": r.get("failsafe_brakes"),
        # real time: the agents kept their period and no drone's commands stalled
        "real_time_ok": (_within_missed(missed) is True and r.get("failsafe_brakes") == 0),
        "agent_rss_mb": r.get("launcher", {}).get("agent_rss_mb_mean"),
        # what the flight cost: an agent's CPU per period, all processes' cores
        "agent_ms_per_period": cpu.get("agent_ms_per_period"),
        "cpu_cores": cpu.get("total_cores"),
        "recorder_cores": cpu.get("recorder_cores"),
        "min_distance_m": r["min_distance_m"], "violations": r["violations"],
        "termination_time_s": r["termination_time_s"],
        "qp_ms_p99": r["qp_ms_p99"],
        # what an agent received (the agents' mean): messages and plans a second, the
        # neighbours it predicted for its planner a period, and how often it braked
        "messages_per_s": _mean([a.get("messages_per_s") for a in per]),
        "plans_received_per_s": _mean([a.get("plans_received_per_s") for a in per]),
        "plans_used_per_period": _mean([a.get("plans_used_per_period") for a in per]),
        "brakes": sum(int(a.get("brakes", 0)) for a in per),
    }


def _fmt(v: Any, spec: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, spec)


def _taken(row: dict[str, Any]) -> float | None:
    """The cores CPU thieves took during a row's flight: 0 for an ordinary row, None if the
    thieves' measurement was lost."""
    return row.get("cpu_taken_cores") if _is_headroom(row) else 0.0


def _headroom_line(r: dict[str, Any]) -> str:
    took = _taken(r)
    took_s = "an unmeasured share" if took is None else f"{took:.2f}"
    missed = r.get("missed_periods_pct")
    verdict = ("failed" if not r.get("success") else
               "real time" if r.get("real_time_ok") else "not real time")
    return (f"headroom: {r['agents']} agents, plans "
            f"{'batched' if r.get('plan_batches') else 'direct'}, {took_s} of "
            f"{r.get('cpu_count', '?')} cores taken by CPU thieves (asked "
            f"{r['cpu_taken_asked']:g}): {_fmt(missed, '.2f')} % missed periods (< 1 %: "
            f"{_fmt(_within_missed(missed), '')}), "
            f"{_fmt(r.get('failsafe_brakes'), 'd')} failsafe brakes: {verdict}")


def latency_table(latency: dict[str, Any]) -> Table:
    """:func:`bench_latency`'s rows: the path through the router, then the baseline."""
    return Table(
        ("path", "received", "median ms", "p99 ms", "max ms"),
        [(r["path"], f"{r['received']}/{r['sent']}", f"{r['median_ms']:.3f}",
          f"{r['p99_ms']:.3f}", f"{r['max_ms']:.3f}") for r in latency.get("rows", [latency])],
        title="plan latency, publish -> decoded at a neighbour (loopback)", align="l")


def ordinary_rows(scale: list[dict[str, Any]], batched: bool) -> list[dict[str, Any]]:
    """The scale rows of one plan mode (direct or ``batched``) under the batch policy, with
    nothing taken by CPU thieves and recorded: the swarm's size is all that varies."""
    return [r for r in scale if bool(r.get("plan_batches")) == batched and not r.get("density")
            and r.get("agent_sched", "batch") == "batch" and not _is_headroom(r)
            and r.get("recorded", True)]


def _largest(scale: list[dict[str, Any]]) -> list[str]:
    """The largest swarm of the ordinary rows, plans direct and batched: by the < 1 % missed
    criterion alone, and real time (that and no failsafe brake: no drone's commands stalled
    for 0.5 s)."""
    out = []
    for batch in (False, True):
        rows = ordinary_rows(scale, batch)
        if not rows:
            continue
        mode = "batched" if batch else "direct"
        tried = ", ".join(str(r["agents"]) for r in rows)
        within = [r["agents"] for r in rows
                  if r.get("success") and _within_missed(r.get("missed_periods_pct"))]
        ok = [r["agents"] for r in rows if r.get("real_time_ok") and r.get("success")]
        out.append(f"largest swarm that succeeded with < 1 % missed periods, plans {mode}: "
                   f"{max(within) if within else 'none'} (of {tried})")
        out.append(f"largest real-time swarm that succeeded, plans {mode}: "
                   f"{max(ok) if ok else 'none'} (of {tried})")
    return out


def _recording_lines(scale: list[dict[str, Any]]) -> list[str]:
    """What the flight recording cost: each unrecorded row against the recorded direct row
    of the same size."""
    out = []
    for r in scale:
        if r.get("recorded", True):
            continue
        rec = next((x for x in scale if x["agents"] == r["agents"] and x.get("recorded", True)
                    and not x.get("plan_batches") and not _is_headroom(x)
                    and x.get("agent_sched", "batch") == "batch"), None)
        if rec is not None:
            out.append(f"recording: {r['agents']} agents in flight used "
                       f"{_fmt(rec.get('cpu_cores'), '.2f')} cores recorded (the recorder "
                       f"{_fmt(rec.get('recorder_cores'), '.3f')}, an agent "
                       f"{_fmt(rec.get('agent_ms_per_period'), '.2f')} ms per period), "
                       f"{_fmt(r.get('cpu_cores'), '.2f')} unrecorded "
                       f"({_fmt(r.get('agent_ms_per_period'), '.2f')} ms per period)")
    return out


def scale_table(scale: list[dict[str, Any]]) -> Table:
    """:func:`bench_scale`'s rows (but the constant-density ones: :func:`density_table`),
    then the largest swarms and the headroom verdicts."""
    scale = [r for r in scale if not r.get("density")]
    head = ("N", "plans", "sched", "taken", "rec", "scenario", "success", "arrived", "missed %",
            "failsafe", "real time", "RSS MB/agent", "CPU ms/period", "cores", "min dist m",
            "violations", "T s")
    rows = [(str(r["agents"]), "batched" if r.get("plan_batches") else "direct",
             r.get("agent_sched", "batch"), _fmt(_taken(r), ".2f"),
             "yes" if r.get("recorded", True) else "no", r.get("scenario", "-"),
             _fmt(r.get("success"), ""), _fmt(r.get("arrived"), "d"),
             _fmt(r.get("missed_periods_pct"), ".2f"), _fmt(r.get("failsafe_brakes"), "d"),
             _fmt(r.get("real_time_ok"), ""), _fmt(r.get("agent_rss_mb"), ".1f"),
             _fmt(r.get("agent_ms_per_period"), ".2f"), _fmt(r.get("cpu_cores"), ".2f"),
             _fmt(r.get("min_distance_m"), ".3f"), _fmt(r.get("violations"), "d"),
             _fmt(r.get("termination_time_s"), ".2f"))
            for r in scale]
    return Table(head, rows, align="rllrll",
                 title="swarm up: one process per agent, real time (< 1 % missed periods and "
                 "no failsafe brake: every drone's commands kept coming); taken: cores that "
                 "CPU thieves took during the flight",
                 notes=(*_largest(scale), *(_headroom_line(r) for r in scale if _is_headroom(r)),
                        *_recording_lines(scale)))


FLAT_PCT = 25.0  # constant density: an agent's cost "flat in N" within this [%]


def _spread(rows: list[dict[str, Any]], key: str) -> str:
    """The largest over the smallest swarm's ``key`` of ``rows``, and whether that stays
    within :data:`FLAT_PCT` (either way)."""
    ends = [r.get(key) for r in (rows[0], rows[-1])]
    if None in ends or not ends[0]:
        return f"{key}: -"
    ratio = ends[1] / ends[0]
    flat = abs(ratio - 1.0) * 100.0 <= FLAT_PCT
    return (f"{key}: {ends[0]:.2f} at {rows[0]['agents']} agents, {ends[1]:.2f} at "
            f"{rows[-1]['agents']} ({ratio:.2f}x; within {FLAT_PCT:g} %: "
            f"{'yes' if flat else 'no'})")


def density_table(scale: list[dict[str, Any]]) -> Table:
    """The constant-density rows of :func:`bench_scale` (random:N:SEED, whose box grows as
    sqrt(N)): what one agent received (the agents' mean) against (N - 1) x 5 plans a second
    without any filter, and its CPU; then, per mode, the largest swarm's figures over the
    smallest's."""
    rows = [r for r in scale if r.get("density")]
    head = ("N", "plans", "scenario", "success", "arrived", "violations", "brakes", "missed %",
            "messages/s", "plans/s", "of (N-1)x5", "used/period", "CPU ms/period")
    body = [(str(r["agents"]), r.get("plan_mode", "-"), r.get("scenario", "-"),
             _fmt(r.get("success"), ""), _fmt(r.get("arrived"), "d"),
             _fmt(r.get("violations"), "d"), _fmt(r.get("brakes"), "d"),
             _fmt(r.get("missed_periods_pct"), ".2f"), _fmt(r.get("messages_per_s"), ".1f"),
             _fmt(r.get("plans_received_per_s"), ".1f"), str(5 * (r["agents"] - 1)),
             _fmt(r.get("plans_used_per_period"), ".1f"),
             _fmt(r.get("agent_ms_per_period"), ".2f")) for r in rows]
    notes = []
    for mode in dict.fromkeys(r.get("plan_mode") for r in rows):
        mine = sorted((r for r in rows if r.get("plan_mode") == mode), key=lambda r: r["agents"])
        if len(mine) > 1:
            notes += [f"plans {mode}: " + _spread(mine, k)
                      for k in ("messages_per_s", "agent_ms_per_period", "plans_received_per_s")]
    return Table(head, body, align="rll",
                 title="swarm up at constant density: what one agent receives (messages and "
                 "plans a second, neighbours predicted a period) and its CPU a period",
                 notes=tuple(notes))


def format_tables(latency: dict[str, Any] | None = None,
                  scale: list[dict[str, Any]] | None = None) -> str:
    """Fixed-width text tables of :func:`bench_latency` and :func:`bench_scale` results."""
    tables = ([] if latency is None else [latency_table(latency)]) + \
        ([] if scale is None else [scale_table(scale)])
    return "\n\n".join(t.text() for t in tables)


if __name__ == "__main__":
    lat = bench_latency(500)
    print(format_tables(lat, None))
