"""`swarm replay FILE.mcap`: a flight recording in the dashboard, what it holds, and its
planners run again (:mod:`coordinator.recorder` writes the file).

Without ``--replan`` or ``--list`` it serves the web dashboard playing the recording
(``swarm dashboard --replay FILE``, :mod:`dashboard.replay`: a timeline, play/pause, the
speed, the closest approach) until Ctrl-C; ``--list`` prints the recording's span, its
channels with their message counts and the run's events.

``--replan`` feeds each agent's recorded planner inputs (``/agent/<id>/inputs``,
:mod:`protocol.plan_inputs`: its state, target and the neighbours' predictions each
period, its planner's settings) in order to a fresh :class:`agent.planner.Planner`, and
compares every plan it makes with the plan the agent published (``/agent/<id>/plan``, the
same ``seq``): control points and start time. It prints, per agent and overall, the largest
difference [m]; the planner is deterministic, so a recording replans to 0 m unless an input
was changed. An agent's replay starts at its first planner call and stops at the first one
missing from the file (a record lost on the way), since the planner's state after it is
unknown; such gaps are reported. Exit 0 when every plan replanned within ``--tolerance``,
1 when one did not (or none could be replanned), 2 for a file that cannot be read.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.clock import to_ns
from protocol.codec import decode
from protocol.commandline import EXIT_FAILED, EXIT_OK
from protocol.errors import ProtocolError
from protocol.messages import Plan
from protocol.plan_inputs import PlanInputs
from protocol.plan_inputs import decode as decode_inputs

__all__ = ["AgentReplan", "Recording", "main", "read_recording", "replan_agent"]

_AGENT_TOPIC = re.compile(r"^/agent/([A-Za-z0-9_-]{1,32})/(inputs|plan)$")


@dataclass
class Recording:
    """What :func:`read_recording` takes from a file: each agent's planner inputs (in the
    order recorded) and plans by seq, the events, and the message count per topic."""

    inputs: dict[str, list[PlanInputs]] = field(default_factory=dict)
    plans: dict[str, dict[int, Plan]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)
    invalid: int = 0  # events, inputs or plans that did not decode
    span_ns: tuple[int, int] = (0, 0)


def _messages(path: Path, topics: list[str] | None = None) -> Iterator[tuple[str, Any]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=topics):
            yield channel.topic, message


def _event(data: bytes) -> dict[str, Any] | None:
    """The run event in ``data`` (``coordinator.run_events.EVENT_SCHEMA``'s fields and types),
    or None for anything else."""
    try:
        ev = json.loads(data)
    except ValueError:
        return None
    if not isinstance(ev, dict):
        return None
    ok = (isinstance(ev.get("t_ns"), int) and not isinstance(ev["t_ns"], bool)
          and all(isinstance(ev.get(k), str) for k in ("kind", "agent", "detail")))
    return ev if ok else None


def read_recording(path: str | Path, replan: bool = True) -> Recording:
    """Read ``path`` (an MCAP file of :mod:`coordinator.recorder`); ``replan``: also decode
    the inputs and plans.

    :raises OSError: the file cannot be read; ``mcap``'s errors for one that is not MCAP.
    """
    rec = Recording()
    first = last = None
    for topic, message in _messages(Path(path)):
        rec.counts[topic] += 1
        first = message.log_time if first is None else min(first, message.log_time)
        last = message.log_time if last is None else max(last, message.log_time)
        if topic == "/events":
            event = _event(message.data)
            if event is None:
                rec.invalid += 1
            else:
                rec.events.append(event)
            continue
        m = _AGENT_TOPIC.match(topic) if replan else None
        if m is None:
            continue
        agent, what = m.groups()
        try:
            if what == "inputs":
                inputs = decode_inputs(bytes(message.data))
                if inputs.sender != agent:
                    raise ProtocolError(f"inputs of {inputs.sender} on {topic}")
                rec.inputs.setdefault(agent, []).append(inputs)
            else:
                plan = decode(bytes(message.data), Plan)
                if plan.sender != agent:
                    raise ProtocolError(f"plan of {plan.sender} on {topic}")
                rec.plans.setdefault(agent, {})[plan.seq] = plan  # type: ignore[assignment]
        except ProtocolError:
            rec.invalid += 1
    rec.span_ns = (first or 0, last or 0)
    return rec


@dataclass
class AgentReplan:
    """One agent's replay: planner calls replanned and compared, the largest difference
    [m] (and the seq of its plan), the seq of the first plan that differs at all (a changed
    input shows there; the planner's state carries it into the plans after), and why the
    replay stopped early (``""``: it did not)."""

    agent: str
    calls: int = 0  # planner calls replanned
    compared: int = 0  # of them, with the recorded plan found
    max_diff_m: float = 0.0
    worst_seq: int | None = None
    first_seq: int | None = None  # the first plan with any difference
    t0_mismatches: int = 0  # plans whose start time differs
    recorded: int = 0  # planner calls in the file
    stopped: str = ""


def _planner_config(fields_: dict[str, Any]) -> Any:
    from agent.planner import PlannerConfig

    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                              for k, v in fields_.items()}
    return PlannerConfig(**values)


def _call(planner: Any, rec: PlanInputs) -> np.ndarray:
    """Call ``planner`` as the agent did; the plan's control points (n_ctrl, 3) [m]."""
    from agent.planner import NeighbourSet

    if rec.call == "brake":
        return np.asarray(planner.brake(rec.position, rec.velocity, rec.t_plan).plan.ctrl)
    nbs = NeighbourSet(list(rec.ids), rec.positions, rec.extra, rec.cooperative,
                       rec.escaping, np.full(len(rec.ids), np.nan))
    return np.asarray(planner.plan(rec.position, rec.velocity, rec.target, nbs,
                                   rec.t_plan).plan.ctrl)


def replan_agent(agent: str, inputs: Sequence[PlanInputs],
                 plans: dict[int, Plan]) -> AgentReplan:
    """Feed ``inputs`` (one agent's, any order) to fresh planners, as the agent called
    them, and compare each plan with ``plans`` (seq -> the recorded plan)."""
    from agent.planner import Planner, PlannerError

    out = AgentReplan(agent, recorded=len(inputs))
    planner, which = None, -1
    for expected, rec in enumerate(sorted(inputs, key=lambda r: r.index)):
        if rec.index != expected:
            out.stopped = f"planner call {expected} is missing from the file"
            break
        if rec.planner != which:
            if rec.config is None:
                out.stopped = f"call {rec.index}: no settings for planner {rec.planner}"
                break
            try:
                planner, which = Planner(_planner_config(rec.config)), rec.planner
            except (TypeError, PlannerError) as exc:
                out.stopped = f"call {rec.index}: planner settings refused: {exc}"
                break
        assert planner is not None
        if rec.restart:
            planner.restart_progress()
        try:
            ctrl = _call(planner, rec)
        except Exception as exc:  # a recorded input the planner cannot take: the replay ends
            out.stopped = f"call {rec.index}: the planner refused it: {type(exc).__name__}: {exc}"
            break
        out.calls += 1
        plan = plans.get(rec.seq)
        if plan is None:
            continue
        out.compared += 1
        diff = (float(np.abs(ctrl - plan.ctrl_pts_m).max()) if ctrl.shape == plan.ctrl_pts_m.shape
                else float("inf"))
        if to_ns(rec.t_plan) != plan.t0_ns:
            out.t0_mismatches += 1
        if diff > 0 and out.first_seq is None:
            out.first_seq = rec.seq
        if diff > out.max_diff_m or out.worst_seq is None:
            out.max_diff_m, out.worst_seq = max(diff, out.max_diff_m), rec.seq
    return out


def _print_summary(path: Path, rec: Recording) -> None:
    span = (rec.span_ns[1] - rec.span_ns[0]) / 1e9
    print(f"{path}: {sum(rec.counts.values())} messages on {len(rec.counts)} channels over "
          f"{span:.1f} s")
    for topic, n in sorted(rec.counts.items()):
        print(f"  {topic:<32} {n}")
    t0 = rec.span_ns[0]
    for ev in rec.events:
        print(f"  t={(ev['t_ns'] - t0) / 1e9:7.2f} s  {ev['kind']:<9} {ev['agent'] or '-':<6} "
              f"{ev['detail']}")


def replan(rec: Recording, tolerance: float) -> int:
    """``--replan``: print each agent's replay and the largest difference; the exit code."""
    results = [replan_agent(a, rec.inputs[a], rec.plans.get(a, {})) for a in sorted(rec.inputs)]
    for r in results:
        print(f"  {r.agent}: {r.calls}/{r.recorded} planner calls replanned, {r.compared} "
              f"compared with the recorded plan, largest difference {r.max_diff_m:.3e} m"
              + (f" (plan seq {r.worst_seq}; the first at plan seq {r.first_seq})"
                 if r.max_diff_m > 0 else "")
              + (f", {r.t0_mismatches} start times differ" if r.t0_mismatches else "")
              + (f"; stopped: {r.stopped}" if r.stopped else ""))
    compared = sum(r.compared for r in results)
    worst = max((r.max_diff_m for r in results), default=0.0)
    ok = compared > 0 and worst <= tolerance and not any(r.t0_mismatches for r in results)
    print(f"largest difference from the recorded plans: {worst:.3e} m over {compared} plans "
          f"of {len(results)} agents (tolerance {tolerance:g} m): "
          + ("replanned exactly" if ok else "DIFFERENT" if compared else "nothing to replan"))
    return EXIT_OK if ok else EXIT_FAILED


def build_parser() -> argparse.ArgumentParser:
    from protocol.commandline import parser

    p = parser(
        "swarm replay",
        "Play a flight recording (the run.mcap swarm up writes in its log folder) in the "
        "web dashboard, with a timeline, pause, speed and the closest approach, until "
        "Ctrl-C (the control API's token as for swarm dashboard: $SWARM_DASHBOARD_TOKEN or "
        "--token-file, else a generated one whose file is named); --list: print its "
        "channels, message counts and events; --replan: feed each agent's recorded planner "
        "inputs to a fresh planner and print the largest difference from the plans it "
        "published (0 m for an unaltered recording). Exit 0: done, replanned within the "
        "tolerance; 1: a plan differs or nothing could be replanned; 2: the file cannot be "
        "read or replayed. The file also opens in Foxglove (/foxglove/* channels).")
    p.add_argument("file", metavar="FILE.mcap", help="the recording")
    p.add_argument("--replan", action="store_true",
                   help="replan every agent's flight from its recorded inputs")
    p.add_argument("--list", action="store_true",
                   help="print the channels and events, and exit")
    g = p.add_argument_group("the dashboard (without --replan or --list)")
    g.add_argument("--speed", type=float, default=1.0, help="times real time, 0.05 to 100")
    g.add_argument("--host", default="127.0.0.1", help="interface to serve on")
    g.add_argument("--port", type=int, default=8000, help="HTTP port (0: a free one)")
    g.add_argument("--token-file", help="file holding the control API's bearer token; if it "
                   "does not exist, a generated token is written there (mode 0600)")
    g.add_argument("--token", help=argparse.SUPPRESS)  # refused, as by swarm dashboard
    p.add_argument("--tolerance", type=float, default=1e-9, metavar="M",
                   help="largest difference [m] from a recorded plan that counts as equal")
    p.add_argument("--quiet", action="store_true", help="no channel and event listing")
    return p


def serve(args: argparse.Namespace) -> int:
    """Serve the dashboard playing ``args.file`` in this process (``swarm dashboard
    --replay``, its module loaded by name as ``swarm`` loads its commands)."""
    import importlib

    argv = ["--replay", args.file, "--speed", repr(args.speed), "--host", args.host,
            "--port", str(args.port)]
    if args.token_file:
        argv += ["--token-file", args.token_file]
    if args.token is not None:
        argv += ["--token", args.token]
    return int(importlib.import_module("dashboard.__main__").main(argv, prog="swarm replay"))


def main(argv: Sequence[str] | None = None) -> int:
    from protocol.commandline import EXIT_REFUSED, setup_logging

    args = build_parser().parse_args(argv)
    setup_logging(args)
    if not (args.replan or args.list):
        return serve(args)
    path = Path(args.file)
    try:
        rec = read_recording(path, replan=args.replan)
    except Exception as exc:  # OSError, or mcap's errors for a file that is not one
        print(f"swarm replay: error: {path}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if not args.quiet:
        _print_summary(path, rec)
    if rec.invalid:
        print(f"  ({rec.invalid} inputs or plans did not decode)")
    return replan(rec, args.tolerance) if args.replan else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
