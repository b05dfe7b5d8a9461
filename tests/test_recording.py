"""Flight recordings: `swarm up paper-4` (real processes over Zenoh) writes run.mcap with every
channel, plausible message counts, Foxglove scenes that decode with the schemas stored in the
file, and an arrival event per drone; `swarm replay --replan` replans it to 0 m and sees a
changed input; Ctrl-C leaves a complete file; the recorder's router user publishes nothing;
the planner-input codec and the event rules as pure units."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer
from swarm_helpers import finish, leftover_pids, swarm_command

from coordinator.run_events import RunEvents
from coordinator.swarm import ROOT, Swarm
from protocol import keys
from protocol.auth import RECORDER
from protocol.codec import decode
from protocol.errors import ProtocolError
from protocol.messages import Command, Control, Mission, Phase, Plan, RunStatus, Truth
from protocol.plan_inputs import InputsLog, PlanInputs
from protocol.plan_inputs import decode as decode_inputs
from protocol.plan_inputs import encode as encode_inputs
from protocol.session import open_session

IDS = ("a0", "a1", "a2", "a3")
R_MIN = 0.3
AGENT_TOPICS = ("plan", "trajectory", "state", "setpoint", "telemetry", "inputs")


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One `swarm up paper-4` with its recording read back."""
    tmp = tmp_path_factory.mktemp("rec")
    swarm_id = f"r{uuid.uuid4().hex[:8]}"
    out = finish(swarm_command(["up", "paper-4", "--swarm-id", swarm_id, "--logs",
                          str(tmp / "logs")]), 150)
    assert leftover_pids(swarm_id) == []
    report = json.loads((tmp / "logs" / "report.json").read_text())
    return {"out": out, "report": report, "mcap": tmp / "logs" / "run.mcap", "tmp": tmp}


def _read(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        return summary, list(reader.iter_messages(log_time_order=True))


def _proto_class(schema: Any) -> Any:
    """The message class of an MCAP protobuf schema, from the descriptors in the file."""
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def test_swarm_up_records_every_channel_with_plausible_counts(flight: dict[str, Any]) -> None:
    assert flight["report"]["success"], flight["out"][-2000:]
    path = flight["mcap"]
    assert path.is_file() and not path.with_name("run.mcap.part").exists()
    assert f"recording written to {path}" in flight["out"]
    assert flight["report"]["launcher"]["recording"] == str(path)
    summary, messages = _read(path)
    assert summary.statistics.message_count == len(messages)  # footer and summary written
    said = re.search(rf"recording written to {re.escape(str(path))}: (\d+) messages, "
                     r"0 dropped \(the recorder fell behind\), (\d+) plans and telemetry missing",
                     flight["out"])
    assert said and int(said[1]) == len(messages), flight["out"][-3000:]
    assert int(said[2]) <= 5  # a paper-4 swarm on one machine: its link keeps up
    topics = {ch.topic: ch for ch in summary.channels.values()}
    expected = {f"/agent/{a}/{t}" for a in IDS for t in AGENT_TOPICS} | {
        f"/mission/{a}" for a in IDS} | {"/control", "/truth", "/status", "/report",
                                         "/scenario", "/events", "/foxglove/drones",
                                         "/foxglove/poses", "/foxglove/plans"}
    assert expected <= set(topics), sorted(expected - set(topics))
    for t in expected:  # every channel has a schema (the empty setpoint channels too)
        assert topics[t].schema_id != 0, t
    schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in topics.values()}
    assert schemas["/agent/a0/plan"] == "bvc_swarm.Plan" and \
        schemas["/agent/a0/inputs"] == "bvc_swarm.PlanInputs"
    assert schemas["/foxglove/drones"] == "foxglove.SceneUpdate"
    assert schemas["/foxglove/poses"] == "foxglove.PosesInFrame"
    count = Counter(ch.topic for _s, ch, _m in messages)
    times: dict[str, list[int]] = defaultdict(list)
    for _s, ch, m in messages:
        times[ch.topic].append(m.log_time)
    for a in IDS:  # one plan (and its trajectory, telemetry and inputs) per 0.2 s period
        span = (times[f"/agent/{a}/plan"][-1] - times[f"/agent/{a}/plan"][0]) / 1e9
        assert span > 5.0
        assert count[f"/agent/{a}/plan"] == pytest.approx(span / 0.2 + 1, rel=0.2)
        for t in ("trajectory", "telemetry", "inputs"):
            assert abs(count[f"/agent/{a}/{t}"] - count[f"/agent/{a}/plan"]) <= 2, (a, t)
        state_span = (times[f"/agent/{a}/state"][-1] - times[f"/agent/{a}/state"][0]) / 1e9
        assert count[f"/agent/{a}/state"] == pytest.approx(50.0 * state_span, rel=0.2)
        assert count[f"/agent/{a}/setpoint"] == 0  # the sim vehicle takes trajectories
        assert count[f"/mission/{a}"] >= 2
    truth_span = (times["/truth"][-1] - times["/truth"][0]) / 1e9
    assert count["/truth"] == pytest.approx(20.0 * truth_span, rel=0.2)
    assert count["/foxglove/drones"] == count["/foxglove/poses"] == count["/truth"]
    assert count["/foxglove/plans"] == sum(count[f"/agent/{a}/plan"] for a in IDS)
    assert count["/report"] == 1 and count["/scenario"] == 1 and count["/control"] >= 2
    # raw channels hold the wire bytes: they decode with the project's codec
    plans = [decode(m.data, Plan) for _s, ch, m in messages if ch.topic == "/agent/a1/plan"]
    assert all(p.sender == "a1" for p in plans)
    assert [p.seq for p in plans] == sorted(p.seq for p in plans)
    scen = next(m for _s, ch, m in messages if ch.topic == "/scenario")
    assert 'name = "paper-4"' in json.loads(scen.data)["toml"]
    for a in IDS:  # each agent's token was recorded appearing, before its first plan
        alive = [(m.log_time, json.loads(m.data)["alive"]) for _s, ch, m in messages
                 if ch.topic == f"/alive/agent/{a}"]
        assert alive and alive[0][1] is True, (a, alive)
        assert alive[0][0] <= times[f"/agent/{a}/plan"][0], a
        # the agents stop before the recorder, which records them going
        assert alive[-1][1] is False and alive[-1][0] > times[f"/agent/{a}/plan"][-1], a
    assert schemas["/alive/agent/a0"] == "bvc_swarm.Liveliness"


def test_foxglove_channels_decode_with_the_protobuf_schemas(flight: dict[str, Any]) -> None:
    _summary, messages = _read(flight["mcap"])
    by_topic: dict[str, list[Any]] = defaultdict(list)
    for schema, ch, m in messages:
        by_topic[ch.topic].append((schema, m))
    truths = [decode(m.data, Truth) for _s, m in by_topic["/truth"]]
    scene_schema = by_topic["/foxglove/drones"][0][0]
    from_file = _proto_class(scene_schema)  # as a viewer decodes it: the file's descriptors
    for (_s, m), truth in zip(by_topic["/foxglove/drones"], truths, strict=True):
        scene = SceneUpdate.FromString(m.data)
        assert from_file.FromString(m.data).SerializeToString() == m.data
        assert sorted(e.id for e in scene.entities) == [f"drone/{a}" for a in IDS]
        for e in scene.entities:
            (sphere,) = e.spheres
            assert sphere.size.x == sphere.size.y == sphere.size.z == pytest.approx(R_MIN)
            row = truth.ids.index(e.id.split("/")[1])
            pos = [sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z]
            assert pos == pytest.approx(truth.positions_m[row].tolist(), abs=1e-12)
            assert e.frame_id == "world" and e.texts[0].text == e.id.split("/")[1]
    poses_cls = _proto_class(by_topic["/foxglove/poses"][0][0])
    for (_s, m), truth in zip(by_topic["/foxglove/poses"], truths, strict=True):
        poses = PosesInFrame.FromString(m.data)
        assert poses_cls.FromString(m.data).frame_id == poses.frame_id == "world"
        got = np.array([[p.position.x, p.position.y, p.position.z] for p in poses.poses])
        assert np.allclose(got, truth.positions_m, atol=1e-12)
    plan_msgs = [decode(m.data, Plan) for _s, m in by_topic["/agent/a2/plan"]]
    lines = [SceneUpdate.FromString(m.data) for _s, m in by_topic["/foxglove/plans"]]
    a2 = [u.entities[0] for u in lines if u.entities[0].id == "plan/a2"]
    assert len(a2) == len(plan_msgs)
    for ent, plan in zip(a2, plan_msgs, strict=True):
        (line,) = ent.lines
        assert line.type == line.LINE_STRIP and len(line.points) == 31
        first, last = line.points[0], line.points[-1]  # a clamped spline: its end points
        assert [first.x, first.y, first.z] == pytest.approx(plan.ctrl_pts_m[0].tolist())
        assert [last.x, last.y, last.z] == pytest.approx(plan.ctrl_pts_m[-1].tolist())
        assert ent.timestamp.seconds * 10**9 + ent.timestamp.nanos == plan.t0_ns


def test_events_include_the_start_and_an_arrival_per_drone(flight: dict[str, Any]) -> None:
    _summary, messages = _read(flight["mcap"])
    events = [json.loads(m.data) for _s, ch, m in messages if ch.topic == "/events"]
    kinds = [e["kind"] for e in events]
    assert kinds.count("start") == 1 and kinds.count("end") == 1
    start = next(e["t_ns"] for e in events if e["kind"] == "start")
    arrivals = {e["agent"]: e["t_ns"] for e in events if e["kind"] == "arrival"}
    assert sorted(arrivals) == list(IDS)
    report = flight["report"]
    for a in report["per_agent"]:  # arrival times as the coordinator counted them
        assert (arrivals[a["id"]] - start) / 1e9 == pytest.approx(a["arrival_time_s"], abs=0.3)
    assert "violation" not in kinds and "failsafe" not in kinds  # a clean flight
    assert f"arrival {IDS[0]}" in " ".join(f"{e['kind']} {e['agent']}" for e in events)


def _replay(path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "coordinator.cli", "replay", str(path),
                           "--replan", "--quiet", *extra], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def _largest(out: str) -> float:
    m = re.search(r"largest difference from the recorded plans: (\S+) m over (\d+) plans", out)
    assert m, out
    return float(m.group(1))


def test_replay_replans_the_flight_exactly(flight: dict[str, Any]) -> None:
    done = _replay(flight["mcap"])
    assert done.returncode == 0, done.stdout + done.stderr
    assert _largest(done.stdout) < 1e-9
    n = int(re.search(r"over (\d+) plans", done.stdout).group(1))  # type: ignore[union-attr]
    plans = sum(c for t, c in Counter(ch.topic for _s, ch, _m in _read(flight["mcap"])[1])
                .items() if t.endswith("/plan"))
    assert n >= 0.95 * plans  # (almost) every plan was compared
    for a in IDS:
        line = next(ln for ln in done.stdout.splitlines() if ln.strip().startswith(f"{a}:"))
        assert "stopped" not in line


@pytest.mark.slow
def test_a_paper8_flight_replans_exactly(tmp_path: Path) -> None:
    swarm_id = f"r{uuid.uuid4().hex[:8]}"
    out = finish(swarm_command(["up", "paper-8", "--swarm-id", swarm_id, "--logs",
                          str(tmp_path / "logs")]), 180)
    assert leftover_pids(swarm_id) == []
    assert "SUCCESS" in out, out[-2000:]
    done = _replay(tmp_path / "logs" / "run.mcap")
    assert done.returncode == 0, done.stdout + done.stderr
    assert _largest(done.stdout) < 1e-9
    n = int(re.search(r"over (\d+) plans of 8 agents", done.stdout).group(1))  # type: ignore[union-attr]
    assert n > 8 * 30  # every agent's whole flight (paper-8: about 10 s, 5 plans a second)


def _rewrite(src: Path, dst: Path, change: Any) -> None:
    """Copy recording ``src`` to ``dst`` with ``change(inputs) -> inputs | None`` applied to
    each planner-input record (None: unchanged)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g)
        writer.start()
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, ch, m in reader.iter_messages(log_time_order=True):
            if ch.id not in channel_ids:
                sid = 0
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(
                            schema.name, schema.encoding, schema.data)
                    sid = schema_ids[schema.id]
                channel_ids[ch.id] = writer.register_channel(ch.topic, ch.message_encoding, sid)
            data = m.data
            if ch.topic.endswith("/inputs"):
                new = change(decode_inputs(m.data))
                data = m.data if new is None else encode_inputs(new)
            writer.add_message(channel_ids[ch.id], m.log_time, data, m.publish_time)
        writer.finish()


def _moved(rec: PlanInputs, **arrays: np.ndarray) -> PlanInputs:
    from dataclasses import replace

    return replace(rec, **arrays)


@pytest.mark.parametrize("what", ["own position", "a neighbour's prediction"])
def test_replay_sees_one_altered_input(flight: dict[str, Any], tmp_path: Path,
                                       what: str) -> None:
    from coordinator.replay import read_recording

    # the period in which a flying agent had a neighbour closest (at the plan's start)
    agent, seq, j, gap = min(((rec.sender, rec.seq, int(np.argmin(g)), float(g.min()))
                              for recs in read_recording(flight["mcap"]).inputs.values()
                              for rec in recs if rec.call == "plan" and len(rec.ids)
                              and float(np.linalg.norm(rec.velocity)) > 0.3
                              for g in [np.linalg.norm(rec.positions[:, 0] - rec.position,
                                                       axis=1)]), key=lambda x: x[3])
    assert gap < 1.0  # paper-4's pairs pass within 0.5 m
    picked: dict[str, int] = {}

    def change(rec: PlanInputs) -> PlanInputs | None:
        if rec.sender != agent or rec.seq != seq:
            return None
        picked["seq"] = rec.seq
        if what == "own position":
            return _moved(rec, position=rec.position + np.array([0.01, 0.0, 0.0]))
        # that neighbour predicted to hover 0.5 m ahead of the agent, in its way
        positions = np.array(rec.positions)
        positions[j] = rec.position + 0.5 * rec.velocity / np.linalg.norm(rec.velocity)
        return _moved(rec, positions=positions)

    altered = tmp_path / "altered.mcap"
    _rewrite(flight["mcap"], altered, change)
    assert picked == {"seq": seq}
    done = _replay(altered)
    assert done.returncode == 1, done.stdout + done.stderr
    assert _largest(done.stdout) > 1e-3  # [m]
    assert "DIFFERENT" in done.stdout
    lines = {ln.split(":")[0].strip(): ln for ln in done.stdout.splitlines()
             if re.match(r"^  a\d:", ln)}
    assert f"the first at plan seq {seq})" in lines[agent]  # where the input changed
    for a in set(IDS) - {agent}:  # the others' replays are untouched
        assert "largest difference 0.000e+00 m" in lines[a], lines[a]


def test_ctrl_c_leaves_a_complete_recording(tmp_path: Path) -> None:
    swarm_id = f"r{uuid.uuid4().hex[:8]}"
    record = tmp_path / "stopped.mcap"
    proc = swarm_command(["up", "paper-4", "--swarm-id", swarm_id, "--logs", str(tmp_path / "logs"),
                   "--record", str(record)])
    assert proc.stdout is not None
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if line.startswith("  t=  1") or not line:
            break
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the launcher's process group
    out = "".join(lines) + finish(proc, 60)
    assert leftover_pids(swarm_id) == []
    assert record.is_file() and not record.with_name("stopped.mcap.part").exists(), out
    summary, messages = _read(record)
    assert summary.statistics.message_count == len(messages) > 100
    kinds = [json.loads(m.data)["kind"] for _s, ch, m in messages if ch.topic == "/events"]
    assert "start" in kinds and "arrival" not in kinds  # stopped in flight


def test_the_recorder_user_reads_everything_and_publishes_nothing(tmp_path: Path) -> None:
    swarm_id = f"r{uuid.uuid4().hex[:8]}"
    with Swarm(swarm_id, log_dir=tmp_path / "logs") as swarm:
        swarm.start_router(agent_ids=IDS)
        seen: dict[str, list[str]] = {"recorder": [], "observer": []}
        with open_session(swarm.client_config(RECORDER)) as rec, \
                open_session(swarm.client_config()) as obs, \
                open_session(swarm.client_config("coordinator")) as coord:
            prefix = keys.swarm_prefix(swarm_id)
            subs = [s.declare_subscriber(f"{prefix}/**", lambda smp, n=name:
                                         seen[n].append(str(smp.key_expr)))
                    for name, s in (("recorder", rec), ("observer", obs))]
            time.sleep(0.5)  # declarations reach the router
            for key in (keys.control_key(swarm_id), keys.truth_key(swarm_id),
                        keys.plan_key(swarm_id, "a0"), keys.inputs_key(swarm_id, "a0")):
                rec.put(key, b"x")
            coord.put(keys.status_key(swarm_id), b"y")
            deadline = time.monotonic() + 5.0
            while len(seen["recorder"]) < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            for s in subs:
                s.undeclare()
    status = keys.status_key(swarm_id)
    assert status in seen["recorder"]  # it reads what others publish (and, within its own
    # session, its own puts)
    assert seen["observer"] == [status]  # its puts were dropped at the router


# --------------------------------------------------------------------------- pure units


def _inputs(n: int = 2) -> PlanInputs:
    rng = np.random.default_rng(3)
    return PlanInputs(sender="a1", seq=2**40 + 7, stamp_ns=1_700_000_000_123_456_789,
                      index=5, planner=1, call="plan", restart=True, t_plan=1.7e9 + 0.1,
                      position=rng.normal(size=3), velocity=rng.normal(size=3),
                      target=rng.normal(size=3), ids=tuple(f"a{i + 2}" for i in range(n)),
                      positions=rng.normal(size=(n, 16, 3)), extra=rng.random(n),
                      cooperative=np.array([True, False][:n]), escaping=np.zeros(n, bool),
                      config={"r_min": 0.3, "v_max": [1.0, 1.0, 1.0]})


def test_plan_inputs_round_trip_bit_for_bit() -> None:
    rec = _inputs()
    back = decode_inputs(encode_inputs(rec))
    for name in ("sender", "seq", "stamp_ns", "index", "planner", "call", "restart",
                 "t_plan", "ids", "config"):
        assert getattr(back, name) == getattr(rec, name), name
    for name in ("position", "velocity", "target", "positions", "extra", "cooperative",
                 "escaping"):
        assert np.array_equal(getattr(back, name), getattr(rec, name)), name
        assert getattr(back, name).tobytes() == np.asarray(getattr(rec, name)).tobytes()
    empty = decode_inputs(encode_inputs(_moved(_inputs(0), positions=np.zeros((0, 16, 3)))))
    assert empty.positions.shape == (0, 16, 3) and empty.ids == ()


@pytest.mark.parametrize("field, value", [
    ("v", 2), ("call", "solve"), ("t_plan", float("nan")), ("ids", ["a/b"]),
    ("positions", {"shape": [2, 16, 3], "f8": b"\0" * 8}), ("seq", -1),
    ("cooperative", [True]), ("config", [1, 2])])
def test_plan_inputs_refuse_malformed_records(field: str, value: Any) -> None:
    import msgpack

    obj = msgpack.unpackb(encode_inputs(_inputs()), raw=False)
    obj[field] = value
    with pytest.raises(ProtocolError):
        decode_inputs(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(ProtocolError):
        decode_inputs(b"\xc1 not msgpack")


def test_inputs_log_numbers_calls_and_never_raises() -> None:
    sent: list[PlanInputs] = []

    class P:
        def __init__(self) -> None:
            from agent.planner import PlannerConfig

            self.config = PlannerConfig()

    class Nbs:
        ids = ()
        positions = np.zeros((0, 16, 3))
        extra = cooperative = escaping = np.zeros(0)

    log = InputsLog("a0", sent.append)
    p1, p2 = P(), P()
    for planner in (p1, p1, p2):
        log.call(planner, 10, 0, "plan", False, 1.0, np.zeros(3), np.zeros(3), np.ones(3),
                 Nbs())
    assert [r.index for r in sent] == [0, 1, 2] and [r.planner for r in sent] == [0, 0, 1]
    assert sent[0].config is not None and sent[1].config is None and sent[2].config
    assert sent[0].config["v_max"] == [1.0, 1.0, 1.0]
    broken = InputsLog("a0", lambda rec: (_ for _ in ()).throw(OSError("link down")))
    broken.call(p1, 1, 0, "plan", False, 1.0, np.zeros(3), np.zeros(3), np.ones(3), Nbs())
    broken.call(p1, 2, 0, "plan", False, 1.0, np.zeros(3), np.zeros(3), np.ones(3), Nbs())
    assert broken.failed == 2 and broken.index == 2  # a lost record leaves a gap


def _truth(t: float, pos: list[list[float]], violations: int = 0,
           failsafe: tuple[bool, ...] = (False, False)) -> Truth:
    return Truth(sender="sim", seq=int(t * 20), stamp_ns=int(t * 1e9),
                 positions_m=np.array(pos), velocities_m_s=np.zeros((2, 3)), ids=("a0", "a1"),
                 min_distance_m=0.5, violations=violations, failsafe=failsafe, sim_time_s=t)


def _plan(sender: str, seq: int) -> Plan:
    ctrl = np.linspace([0.0, 0.0, 1.0], [1.0, 0.0, 1.0], 6)
    return Plan(sender=sender, seq=seq, stamp_ns=time.time_ns(), ctrl_pts_m=ctrl,
                t0_ns=time.time_ns(), horizon_s=3.0, degree=3, r_safe_m=0.45,
                v_max_mps=1.0, status="ok")


def test_run_events_are_edges_of_the_messages() -> None:
    ev = RunEvents({"a0": np.array([1.0, 0, 1]), "a1": np.array([-1.0, 0, 1])}, 0.1)
    start = Control(sender="coordinator", seq=1, stamp_ns=1, command=Command.START)
    home = [[-1.0, 0, 1], [1.0, 0, 1]]
    # before the start: a drone at its goal or braked by the failsafe is no event
    assert ev.feed(_truth(0.0, [[1.0, 0, 1], [1.0, 0, 1]], failsafe=(True, True)), 0) == []
    assert [e["kind"] for e in ev.feed(start, 10)] == ["start"]
    assert ev.feed(start, 11) == []  # repeated
    assert ev.feed(_truth(0.1, home), 12) == []
    got = ev.feed(_truth(0.2, [[0.95, 0, 1], [0.0, 0, 1]], violations=1,
                         failsafe=(False, True)), 13)
    assert sorted(e["kind"] for e in got) == ["arrival", "failsafe", "violation"]
    assert next(e for e in got if e["kind"] == "arrival")["agent"] == "a0"
    assert "0.950 m apart" in next(e for e in got if e["kind"] == "violation")["detail"]
    assert ev.feed(_truth(0.3, [[1.0, 0, 1], [0.0, 0, 1]], violations=1), 14) == []
    moved = Mission(sender="dashboard", seq=1, stamp_ns=1, goal_m=np.array([0.0, 1, 1]),
                    start_m=np.zeros(3), r_min_m=0.3, bounds_min_m=-2 * np.ones(3),
                    bounds_max_m=2 * np.ones(3))
    ev.feed(moved, 15, "a0")  # a new goal: its arrival counts again
    got = ev.feed(_truth(0.4, [[0.0, 0.95, 1], [0.0, 0, 1]], violations=1), 16)
    assert [(e["kind"], e["agent"]) for e in got] == [("arrival", "a0")]
    done = RunStatus(sender="coordinator", seq=3, stamp_ns=3, phase=Phase.DONE, alive=2,
                     expected=2, arrived=2, min_distance_m=0.5, elapsed_s=3.0, message="ok")
    assert [e["kind"] for e in ev.feed(done, 17)] == ["end"]
    assert ev.feed(_truth(0.5, home, failsafe=(True, True)), 18) == []  # after the end


def test_the_bench_reports_what_recording_costs() -> None:
    from bench.swarm import format_tables

    def row(n: int, recorded: bool, cores: float, ms: float) -> dict[str, object]:
        return {"agents": n, "plan_batches": False, "agent_sched": "batch", "success": True,
                "real_time_ok": True, "arrived": n, "missed_periods_pct": 0.0,
                "failsafe_brakes": 0, "recorded": recorded, "cpu_cores": cores,
                "recorder_cores": 0.07 if recorded else None, "agent_ms_per_period": ms}

    text = format_tables(None, [row(8, True, 0.45, 4.7), row(16, True, 0.9, 5.0),
                                row(8, False, 0.34, 4.4)])
    assert ("recording: 8 agents in flight used 0.45 cores recorded (the recorder 0.070, an "
            "agent 4.70 ms per period), 0.34 unrecorded (4.40 ms per period)") in text
    # the unrecorded row is a baseline, not another swarm size
    assert "largest real-time swarm that succeeded, plans direct: 16 (of 8, 16)" in text


def test_the_recorder_keeps_junk_and_names_the_file_only_when_complete(tmp_path: Path) -> None:
    from coordinator.recorder import Recorder
    from protocol.codec import encode
    from protocol.scenario import resolve_scenario

    out = tmp_path / "run.mcap"
    rec = Recorder(out, "s1", resolve_scenario("paper-4"), "name = 'x'\n")
    truth = _truth(0.1, [[0.0, 0, 1], [0.2, 0, 1]], violations=1)
    samples = [("swarm/s1/agent/a0/plan", b"\x93junk"), ("swarm/s1/truth", b""),
               ("swarm/s1/truth", encode(truth)), ("swarm/s1/agent/a0/inputs", b"junk too"),
               ("swarm/s1/nonsense/key", b"?")]
    for i, (key, data) in enumerate(samples):
        rec.record(key, data, 1_000 + i)
    assert rec.invalid == 2 and not out.exists() and rec.part.exists()  # not complete yet
    assert rec.finish() == out and out.is_file() and not rec.part.exists()
    rec.record("swarm/s1/truth", encode(truth), 2_000)  # after the end: ignored
    _summary, messages = _read(out)
    got = [(ch.topic, bytes(m.data)) for _s, ch, m in messages
           if not ch.topic.startswith(("/foxglove", "/events", "/scenario"))]
    assert got == [("/" + k.split("/", 2)[2], d) for k, d in samples]  # bytes as received
    assert sum(ch.topic == "/foxglove/drones" for _s, ch, _m in messages) == 1


def test_a_recorder_fallen_behind_drops_samples_and_finishes_in_time(tmp_path: Path) -> None:
    """The backlog holds at most its limit (newer samples dropped, counted); once stopped it
    is written only until its deadline, the rest dropped; the count goes into the file's
    metadata ``recorder``."""
    from coordinator.recorder import Backlog, Recorder
    from protocol.scenario import resolve_scenario

    written: list[int] = []

    def slow_write(i: int) -> None:
        time.sleep(0.05)
        written.append(i)

    backlog = Backlog(limit=3)
    for i in range(5):
        backlog.put((slow_write, i))
    assert backlog.dropped == 2 and len(backlog.items) == 3
    backlog.drain(time.monotonic() + 0.08)  # each write takes 0.05 s: one or two of three
    assert 1 <= len(written) <= 2 and written == [0, 1][: len(written)]
    backlog.drop_rest()
    assert backlog.dropped == 5 - len(written) and not backlog.items
    rec = Recorder(tmp_path / "run.mcap", "s1", resolve_scenario("paper-4"))
    rec.dropped = backlog.dropped
    with open(rec.finish(), "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["recorder"] == {"dropped": str(5 - len(written)), "missing": "0"}


def test_the_backlog_holds_at_most_its_bytes_whatever_the_samples_size() -> None:
    """Large samples (junk plans, batches with raw entries) fill the byte bound, not memory:
    beyond it newer samples are dropped and counted; written ones free their bytes."""
    from coordinator.recorder import Backlog

    written: list[int] = []
    backlog = Backlog(limit=1000, max_bytes=3 * 1024 * 1024)
    for i in range(10):
        backlog.put((written.append, i), 1024 * 1024)  # ten samples of 1 MiB each
    assert len(backlog.items) == 3 and backlog.dropped == 7 and backlog.bytes == 3 * 1024**2
    backlog.drain(time.monotonic() + 5.0)
    assert written == [0, 1, 2] and backlog.bytes == 0
    backlog.put((written.append, 10), 1024 * 1024)  # room again
    assert len(backlog.items) == 1 and backlog.dropped == 7


def test_the_recorder_counts_the_plans_missing_from_its_file(tmp_path: Path) -> None:
    """Gaps in an agent's plan and telemetry seqs are counted as missing; a repeated or older
    seq, or a new epoch (a restarted agent), is no gap; truth (numbered by plant steps) is
    not counted."""
    from coordinator.recorder import Recorder
    from protocol.codec import encode
    from protocol.scenario import resolve_scenario
    from protocol.sequence import EPOCH_JUMP

    rec = Recorder(tmp_path / "run.mcap", "s1", resolve_scenario("paper-4"))
    base = 10**12
    for seq in (base, base + 1, base + 4, base + 4, base + 2, base + 5,  # 2 missing
                base + 5 + 2 * EPOCH_JUMP, base + 5 + 2 * EPOCH_JUMP + 2):  # 1 missing
        rec.record("swarm/s1/agent/a0/plan", encode(_plan("a0", seq)), seq)
    rec.record("swarm/s1/agent/a1/plan", encode(_plan("a1", 7)), 1)
    rec.record("swarm/s1/agent/a1/plan", encode(_plan("a1", 10)), 2)  # 2 missing, other key
    rec.record("swarm/s1/truth", encode(_truth(0.1, [[0.0, 0, 1], [1.0, 0, 1]])), 3)
    rec.record("swarm/s1/truth", encode(_truth(0.3, [[0.0, 0, 1], [1.0, 0, 1]])), 4)
    assert rec.missing == 5
    with open(rec.finish(), "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["recorder"] == {"dropped": "0", "missing": "5"}


def _one_message_file(path: Path, topic: str, data: bytes, encoding: str = "json") -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(topic, encoding, w.register_schema("s", "jsonschema", b"{}"))
        w.add_message(cid, log_time=1, publish_time=1, data=data)
        w.finish()
    return path


@pytest.mark.parametrize("data", [b"{}", b"[1, 2]", b"not json", b'{"kind": "start", '
                                  b'"t_ns": "soon", "agent": "", "detail": ""}'])
def test_a_recording_with_a_malformed_event_is_read_and_the_event_counted(
        tmp_path: Path, data: bytes) -> None:
    from coordinator.replay import main as replay_main
    from coordinator.replay import read_recording

    path = _one_message_file(tmp_path / "ev.mcap", "/events", data)
    rec = read_recording(path)
    assert rec.events == [] and rec.invalid == 1 and rec.counts["/events"] == 1
    assert replay_main(["--list", str(path)]) == 0


def test_replanning_an_input_the_planner_cannot_take_stops_that_agent_and_says_why(
        tmp_path: Path) -> None:
    """A recorded call whose predictions have 2 samples, not the planner's 16: the replay of
    that agent stops there with the reason, instead of the planner's exception ending it."""
    from agent.planner import PlannerConfig
    from coordinator.replay import replan_agent
    from protocol import plan_inputs

    bad = PlanInputs(sender="a0", seq=1, stamp_ns=1, index=0, planner=0, call="plan",
                     restart=False, t_plan=1000.0, position=np.array([0.0, 0.0, 1.0]),
                     velocity=np.zeros(3), target=np.array([1.0, 0.0, 1.0]), ids=("a1",),
                     positions=np.zeros((1, 2, 3)) + [0.5, 0.0, 1.0], extra=np.zeros(1),
                     cooperative=np.ones(1, bool), escaping=np.zeros(1, bool),
                     config=plan_inputs.config_fields(PlannerConfig()))
    out = replan_agent("a0", [bad], {})
    assert out.calls == 0 and out.stopped.startswith("call 0: the planner refused it: ")
