"""A rogue publisher: sprays a swarm's keys with invalid, forged and replayed messages.

``python -m faults.rogue --connect tcp/IP:7447 --swarm-id S --ids a0,a1,... [--rate-hz 25]
[--duration 60] [--seed 1] [--dashboard http://IP:PORT [--flood-s 10] [--flood-hz 5]]``
runs as a zenoh client (in its own testbed host, see :mod:`faults.scorecard`), prints
``rogue ready`` once connected and, on SIGTERM/SIGINT or after ``--duration``, ``rogue
sent {json counts per kind}``.

It attacks as an insider: with a credentials bundle (``$SWARM_CREDENTIALS_DIR``,
:mod:`protocol.auth`) it sends each message as the user the router's ACL lets publish on its
key (:class:`faults.harness.UserSessions`: an agent's keys as that agent, missions as the
coordinator...), so what it sends reaches the receivers' own checks; the scorecard gives it
every user of the swarm and of :data:`GHOST_IDS`. Without one it is a single client without
credentials, which a router with access control does not admit.

Every round (``--rate-hz`` rounds per second) it publishes one message of each kind below.
None of them may change what a receiver does; each must be dropped (and counted) by the
codec or the receiver's own checks (docs/protocol.md, "Validation and drop policy"):

==============  =============================================================================
kind            payload
==============  =============================================================================
random          random bytes on a plan key
version         a valid plan re-packed with the next schema version
nan / inf       a plan whose control points hold NaN / +inf
huge            70 000 random bytes (over the 64 KiB limit) on a plan key
huge_array      a msgpack plan with 5000 control points (135 kB: over the limit, the array cap)
shape           a plan with control points of shape (3, 3)
spoofed         a valid plan with sender ``a<j>`` on ``a<i>``'s plan key
wrong_type      a valid :class:`Telemetry` on a plan key
replay          a plan recorded from the real agent, re-published unchanged later (old seq)
replay_old      a recorded plan with its start moved 60 s back and a higher seq (``stale``)
future          a recorded plan with its start moved 30 s ahead and a higher seq (``future``)
other_keys      random bytes on setpoint, state, mission, control, truth and telemetry keys;
                a spoofed setpoint (sender != key id)
absurd          plans whose r_safe_m, v_max_mps or a coordinate is 1e308 (bounds by meaning)
huge_seq        the victim's newest plan with seq 2**63 - 1, and with a seq 60 s ahead of
                the clock (``seq``: it must not silence the victim)
layouts         a plan of a made-up id (``ghost0`` .. ``ghost7``) 5 km from the flight volume
                with a new spline layout every round (capped by the neighbour table)
oversize        every 250th round, 4.5 MiB of random bytes on a plan key
unflyable       a mission from the coordinator's id with a 2 cm tall flight volume (its
                planner settings are invalid: refused, the current mission kept)
out_of_volume   a mission from the coordinator's id with a flight volume and goal kilometres
                away (refused)
forged_mission  a plausible mission for the victim from sender ``rogue`` (refused: not the
                coordinator)
forged_control  ``land`` from sender ``rogue`` and ``stop`` from the victim's id (refused)
==============  =============================================================================

With ``--dashboard`` it also floods that dashboard (:class:`faults.flood.DashboardFlood`,
as the sim: states of 540 made-up ids, ``--flood-hz`` rounds a second) for ``--flood-s``
seconds once a plan of every agent of ``--ids`` was seen, timing the dashboard's frames on
``/ws``; on exit it prints ``rogue dashboard {json}``
(:meth:`~faults.flood.DashboardFlood.result`).

The missions go out only once the victim's plans were seen (its mission is then the victim's
alone: its neighbours no longer read it) and carry the victim's own position as their start.

What it deliberately does **not** send: well-formed messages with the correct sender on the
correct key and a current timestamp (beyond the made-up ids of ``layouts``, and missions in
the coordinator's name that no planner can fly). The codec and the receivers cannot tell
such a forgery from the real sender; keeping it off the keys is the job of Zenoh's
authentication and access control (deploy/).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from types import FrameType
from typing import Any

import msgpack
import numpy as np
import zenoh

from faults.flood import DashboardFlood
from faults.harness import UserSessions
from protocol import keys
from protocol.auth import CREDENTIALS_ENV, OBSERVER, Bundle
from protocol.clock import from_ns
from protocol.codec import decode_from_key, encode
from protocol.errors import ProtocolError
from protocol.messages import (
    SCHEMA_VERSION,
    Command,
    Control,
    Mission,
    Plan,
    PlanStatus,
    Setpoint,
    Telemetry,
)
from protocol.sequence import seq_origin, seq_plausible
from protocol.session import ZenohConfig

__all__ = ["PlanRecorder", "main", "round_payloads"]

PLAN_KINDS = ("random", "version", "nan", "inf", "huge", "huge_array", "shape", "spoofed",
              "wrong_type", "replay", "replay_old", "future", "absurd", "huge_seq", "layouts",
              "oversize")
INPUT_KINDS = ("unflyable", "out_of_volume", "forged_mission", "forged_control")
OVERSIZE_EVERY = 250  # rounds between two oversize plans (4.5 MiB each)
GHOST_IDS = tuple(f"ghost{i}" for i in range(8))  # the made-up senders of ``layouts``


def _plan_dict(sender: str, now_ns: int, ctrl: Any, shape: Sequence[int]) -> dict[str, Any]:
    return {"v": SCHEMA_VERSION, "type": "Plan", "sender": sender, "seq": 1, "stamp_ns": now_ns,
            "ctrl_pts_m": {"shape": list(shape), "data": ctrl}, "t0_ns": now_ns,
            "horizon_s": 3.0, "degree": 3, "r_safe_m": 0.4, "v_max_mps": 1.7, "status": "ok"}


def _template(sender: str, now_ns: int) -> Plan:
    return Plan(sender=sender, seq=1, stamp_ns=now_ns, ctrl_pts_m=np.zeros((6, 3)),
                t0_ns=now_ns, horizon_s=3.0, degree=3, r_safe_m=0.4, v_max_mps=1.7,
                status=PlanStatus.OK)


class PlanRecorder:
    """Keeps the oldest and newest real plan seen per agent (for replays); thread-safe. A
    plan with a seq no sender can have yet is not a real one (the rogue's own ``huge_seq``
    comes back to it): not kept, so a replay's bumped seq stays in range."""

    def __init__(self, swarm: str) -> None:
        self.swarm = swarm
        self.lock = threading.Lock()
        self.first: dict[str, Plan] = {}
        self.last: dict[str, Plan] = {}

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg: Plan = decode_from_key(str(sample.key_expr), sample.payload, Plan, self.swarm)  # type: ignore[assignment]
        except ProtocolError:
            return  # our own garbage, or someone else's
        if not seq_plausible(msg.seq, time.time()):
            return
        with self.lock:
            self.first.setdefault(msg.sender, msg)
            self.last[msg.sender] = msg

    def get(self, agent: str) -> tuple[Plan | None, Plan | None]:
        with self.lock:
            return self.first.get(agent), self.last.get(agent)


def round_payloads(swarm: str, ids: Sequence[str], k: int, rng: np.random.Generator,
                   recorder: PlanRecorder | None = None) -> Iterator[tuple[str, str, bytes]]:
    """One round of rogue messages: ``(kind, key, payload)``; round ``k`` picks its victims
    from ``ids`` in turn."""
    n = len(ids)
    victim, other = ids[k % n], ids[(k + 1) % n]
    now_ns = time.time_ns()
    pk = keys.plan_key(swarm, victim)
    yield "random", pk, rng.bytes(int(rng.integers(1, 200)))
    d = msgpack.unpackb(encode(_template(victim, now_ns)))
    d["v"] = SCHEMA_VERSION + 1
    yield "version", pk, msgpack.packb(d)
    yield "nan", pk, msgpack.packb(_plan_dict(victim, now_ns, [float("nan")] * 18, (6, 3)))
    yield "inf", pk, msgpack.packb(_plan_dict(victim, now_ns, [float("inf")] * 18, (6, 3)))
    yield "huge", pk, rng.bytes(70_000)
    yield "huge_array", pk, msgpack.packb(_plan_dict(victim, now_ns, [0.0] * 15000, (5000, 3)))
    yield "shape", pk, msgpack.packb(_plan_dict(victim, now_ns, [0.0] * 9, (3, 3)))
    yield "spoofed", pk, encode(_template(other, now_ns))
    yield "wrong_type", pk, encode(Telemetry(
        sender=victim, seq=1, stamp_ns=now_ns, qp_ms=0.0, step_ms=0.0, status="ok",
        slack_max=0.0, conflicts=0, neighbours=0, oldest_plan_age_s=0.0, missed_periods=0,
        invalid_dropped=0, arrived=True, goal_m=np.zeros(3), blocked_by=""))
    first, last = recorder.get(victim) if recorder is not None else (None, None)
    if first is not None and last is not None and last.seq > first.seq:
        yield "replay", pk, encode(first)
        bump = last.seq + 1000
        yield "replay_old", pk, encode(replace(
            last, seq=bump, t0_ns=last.t0_ns - 60_000_000_000,
            stamp_ns=max(0, last.stamp_ns - 60_000_000_000)))
        yield "future", pk, encode(replace(last, seq=bump, t0_ns=now_ns + 30_000_000_000))
    yield from _absurd_payloads(swarm, victim, k, rng, now_ns, last)
    if last is not None:
        yield from _input_payloads(swarm, victim, now_ns, last)
    for key in (keys.setpoint_key(swarm, victim), keys.state_key(swarm, victim),
                keys.mission_key(swarm, victim), keys.control_key(swarm), keys.truth_key(swarm),
                keys.telemetry_key(swarm, victim)):
        yield "other_keys", key, rng.bytes(int(rng.integers(1, 120)))
    yield "other_keys", keys.setpoint_key(swarm, victim), encode(Setpoint(
        sender=other, seq=1, stamp_ns=now_ns, position_m=np.array([0.0, 0.0, 1.0]),
        velocity_m_s=np.zeros(3), accel_m_s2=np.zeros(3)))


def _absurd_payloads(swarm: str, victim: str, k: int, rng: np.random.Generator, now_ns: int,
                     last: Plan | None) -> Iterator[tuple[str, str, bytes]]:
    """Plans with numbers no plan can have, forged seqs, a layout flood, an oversize plan."""
    pk = keys.plan_key(swarm, victim)
    for field, value in (("r_safe_m", 1e308), ("v_max_mps", 1e308)):
        d = _plan_dict(victim, now_ns, [0.0] * 18, (6, 3))
        d[field] = value
        yield "absurd", pk, msgpack.packb(d)
    yield "absurd", pk, msgpack.packb(_plan_dict(victim, now_ns, [0.0] * 17 + [1e308], (6, 3)))
    if last is not None:
        yield "huge_seq", pk, encode(replace(last, seq=2**63 - 1, t0_ns=now_ns, stamp_ns=now_ns))
        yield "huge_seq", pk, encode(replace(last, seq=seq_origin(from_ns(now_ns) + 60.0),
                                             t0_ns=now_ns, stamp_ns=now_ns))
    ghost = GHOST_IDS[k % len(GHOST_IDS)]
    yield "layouts", keys.plan_key(swarm, ghost), encode(Plan(
        sender=ghost, seq=seq_origin(from_ns(now_ns)), stamp_ns=now_ns,
        ctrl_pts_m=np.full((6, 3), 5000.0), t0_ns=now_ns, horizon_s=1.0 + (k % 500) / 100,
        degree=3, r_safe_m=0.4, v_max_mps=1.7, status=PlanStatus.OK))
    if k % OVERSIZE_EVERY == 0:
        yield "oversize", pk, rng.bytes(4_500_000)


def _input_payloads(swarm: str, victim: str, now_ns: int,
                    last: Plan) -> Iterator[tuple[str, str, bytes]]:
    """Missions and controls the agents must refuse (see the module doc)."""
    here = np.asarray(last.ctrl_pts_m[0], dtype=float)
    mk = keys.mission_key(swarm, victim)

    def mission(sender: str, lo: np.ndarray, hi: np.ndarray, goal: np.ndarray) -> bytes:
        return encode(Mission(sender=sender, seq=seq_origin(from_ns(now_ns)), stamp_ns=now_ns,
                              goal_m=goal, start_m=np.clip(here, lo, hi), r_min_m=0.3,
                              bounds_min_m=lo, bounds_max_m=hi))

    z = here[2]
    flat_lo, flat_hi = here - [0.5, 0.5, 0.01], here + [0.5, 0.5, 0.01]
    yield "unflyable", mk, mission(keys.COORDINATOR_ID, flat_lo, flat_hi, here.copy())
    far = np.array([4000.0, 4000.0, z])
    yield "out_of_volume", mk, mission(keys.COORDINATOR_ID, here - 5000.0, here + 5000.0, far)
    near_lo, near_hi = here - 1.0, here + 1.0
    yield "forged_mission", mk, mission("rogue", near_lo, near_hi, here + [0.5, 0.0, 0.0])
    ck = keys.control_key(swarm)
    for sender, cmd in (("rogue", Command.LAND), (victim, Command.STOP)):
        yield "forged_control", ck, encode(Control(sender=sender, seq=seq_origin(from_ns(now_ns)),
                                                   stamp_ns=now_ns, command=cmd))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m faults.rogue",
        description="Spray a swarm's keys with invalid, spoofed and replayed messages (a "
        "rogue publisher for fault tests). Prints 'rogue ready', then on exit "
        "'rogue sent {counts}'.")
    p.add_argument("--connect", required=True, help="router endpoint, tcp/IP:PORT")
    p.add_argument("--swarm-id", default="default")
    p.add_argument("--ids", required=True, help="agent ids to target, comma-separated")
    p.add_argument("--rate-hz", type=float, default=25.0, help="rounds per second")
    p.add_argument("--duration", type=float, default=120.0, help="stop after this [s]")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--dashboard", metavar="URL", help="also flood this dashboard "
                   "(http://IP:PORT) with fake senders and time its frames; prints "
                   "'rogue dashboard {json}' on exit")
    p.add_argument("--flood-s", type=float, default=10.0, help="how long the flood lasts [s]")
    p.add_argument("--flood-hz", type=float, default=5.0, help="flood rounds per second (a "
                   "state of each fake id a round; default 5: the agents share the cores)")
    args = p.parse_args(argv)
    ids = [keys.validate_id(a, "agent id") for a in args.ids.split(",") if a]
    if not ids or not 0 < args.rate_hz <= 200:
        p.error("need --ids and 0 < --rate-hz <= 200")
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    rng = np.random.default_rng(args.seed)
    sent: dict[str, int] = {}
    recorder = PlanRecorder(args.swarm_id)
    creds = os.environ.get(CREDENTIALS_ENV)

    def config_of(user: str) -> ZenohConfig:
        base = None if creds is None else str(Bundle(Path(creds)).client(user))
        return ZenohConfig(mode="client", connect=[args.connect], config_file=base)

    with UserSessions(config_of) as sessions:
        sub = sessions.session(OBSERVER).declare_subscriber(keys.all_plans_key(args.swarm_id),
                                                            recorder.on_sample)
        flood = None
        if args.dashboard:
            sessions.for_key(keys.state_key(args.swarm_id, ids[0]))  # opened here, not
            # by two threads at once
            flood = DashboardFlood(sessions.put, args.swarm_id, ids, args.dashboard.rstrip("/"),
                                   args.flood_s, stop, hz=args.flood_hz,
                                   ready=lambda: all(recorder.get(a)[1] for a in ids))
            flood.start()
        print("rogue ready", flush=True)
        t_end = time.monotonic() + args.duration
        t_next = time.monotonic()
        k = 0
        while not stop.is_set() and time.monotonic() < t_end:
            for kind, key, payload in round_payloads(args.swarm_id, ids, k, rng, recorder):
                sessions.put(key, payload)
                sent[kind] = sent.get(kind, 0) + 1
            k += 1
            t_next += 1.0 / args.rate_hz
            stop.wait(max(0.0, t_next - time.monotonic()))
        sub.undeclare()
        if flood is not None:
            print(f"rogue dashboard {json.dumps(flood.result(), sort_keys=True)}", flush=True)
            sent.update(flood.sent)
    print(f"rogue sent {json.dumps(sent, sort_keys=True)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
