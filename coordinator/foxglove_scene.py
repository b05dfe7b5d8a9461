"""The swarm in Foxglove's well-known schemas (protobuf, from ``foxglove-schemas-protobuf``),
for the recording's Foxglove channels (:mod:`coordinator.recorder`); frame ``world``
(ENU, metres).

- :func:`drones_scene`: a ``foxglove.SceneUpdate`` with one entity per drone (``drone/<id>``:
  a sphere of diameter r_min at its true position, red while its failsafe brakes it, and its
  id as a label), from the sim's ``Truth``;
- :func:`drone_poses`: a ``foxglove.PosesInFrame`` of the same positions;
- :func:`plan_scene`: a ``foxglove.SceneUpdate`` with entity ``plan/<id>``: the plan's
  spline sampled as a line strip over its horizon, coloured by its status, replacing that
  agent's previous one (and gone after 1 s without a newer one);
- :func:`schema_data`: the ``FileDescriptorSet`` an MCAP ``protobuf`` schema holds.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp

from agent.bspline import SplineBasis
from protocol.messages import Plan, Truth

__all__ = ["FRAME", "PosesInFrame", "SceneUpdate", "drone_poses", "drones_scene",
           "plan_scene", "schema_data"]

FRAME = "world"
PLAN_SAMPLES = 31  # points of a plan's line strip over its horizon
MAX_LAYOUTS = 16  # plan layouts whose sampling matrix is kept (the least recently used goes)
_STATUS_RGBA = {"ok": (0.1, 0.7, 0.2, 1.0), "escape": (1.0, 0.6, 0.0, 1.0),
                "hold": (0.5, 0.5, 0.5, 1.0), "brake": (0.9, 0.1, 0.1, 1.0),
                "fallback": (0.9, 0.1, 0.1, 1.0), "lost": (0.6, 0.1, 0.7, 1.0),
                "landed": (0.3, 0.3, 0.3, 1.0)}


def schema_data(message_class: Any) -> bytes:
    """The serialized ``FileDescriptorSet`` of ``message_class``'s file and every file it
    imports (dependencies first), as MCAP's ``protobuf`` schema encoding wants it."""
    files: list[Any] = []
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        files.append(proto)

    add(message_class.DESCRIPTOR.file)
    return bytes(descriptor_pb2.FileDescriptorSet(file=files).SerializeToString())


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _pose(p: np.ndarray) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
    pose.orientation.w = 1.0
    return pose


def drones_scene(truth: Truth, r_min_m: float, t_ns: int) -> SceneUpdate:
    """One sphere of diameter ``r_min_m`` [m] per drone at its true position, and a label."""
    update = SceneUpdate()
    for aid, p, fs in zip(truth.ids, truth.positions_m, truth.failsafe, strict=True):
        rgba = (0.9, 0.1, 0.1, 1.0) if fs else (0.1, 0.4, 0.9, 0.8)
        label = _pose(p + np.array([0.0, 0.0, r_min_m]))
        update.entities.append(SceneEntity(
            timestamp=_stamp(t_ns), frame_id=FRAME, id=f"drone/{aid}",
            spheres=[SpherePrimitive(pose=_pose(p), size=Vector3(x=r_min_m, y=r_min_m,
                                                                  z=r_min_m),
                                     color=Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))],
            texts=[TextPrimitive(pose=label, billboard=True, font_size=14.0,
                                 scale_invariant=True, color=Color(r=1, g=1, b=1, a=1),
                                 text=aid)]))
    return update


def drone_poses(truth: Truth, t_ns: int) -> PosesInFrame:
    """The drones' true positions, in ``truth.ids`` order."""
    return PosesInFrame(timestamp=_stamp(t_ns), frame_id=FRAME,
                        poses=[_pose(p) for p in truth.positions_m])


class PlanSampler:
    """Samples plans at :data:`PLAN_SAMPLES` times over their horizon, one basis per layout
    (degree, control points, horizon), the :data:`MAX_LAYOUTS` used last kept.

    A plan whose layout has no basis (:meth:`agent.bspline.SplineBasis.check`: a decoded
    plan always has one, a crafted object may not) is skipped and counted
    (:attr:`skipped`)."""

    def __init__(self) -> None:
        self._bases: OrderedDict[tuple[int, int, float], np.ndarray] = OrderedDict()
        self.skipped = 0

    def points(self, plan: Plan) -> np.ndarray | None:
        """Positions [m] (PLAN_SAMPLES, 3) along ``plan`` from its start to its end; None
        (counted) for a plan whose layout has no basis."""
        key = (plan.degree, plan.n_ctrl, plan.horizon_s)
        m = self._bases.get(key)
        if m is None:
            m = self._basis(key)
            if m is None:
                self.skipped += 1
                return None
            if len(self._bases) >= MAX_LAYOUTS:  # bounded, whatever layouts arrive
                self._bases.popitem(last=False)
            self._bases[key] = m
        else:
            self._bases.move_to_end(key)
        return np.asarray(m @ plan.ctrl_pts_m)

    @staticmethod
    def _basis(key: tuple[int, int, float]) -> np.ndarray | None:
        """The sampling matrix (PLAN_SAMPLES, n_ctrl) of a layout, None if it has none."""
        basis = SplineBasis(*key)
        try:
            basis.check()
            m = basis.basis(np.linspace(0.0, basis.horizon_s, PLAN_SAMPLES))
        except (ValueError, np.linalg.LinAlgError):
            return None
        return m if np.isfinite(m).all() else None


def plan_scene(plan: Plan, points: np.ndarray) -> SceneUpdate:
    """Agent ``plan.sender``'s plan as a line strip through ``points`` [m] (k, 3)."""
    r, g, b, a = _STATUS_RGBA.get(str(plan.status), (1.0, 1.0, 1.0, 1.0))
    line = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.02, scale_invariant=False,
                         points=[Point3(x=x, y=y, z=z) for x, y, z in points.tolist()],
                         color=Color(r=r, g=g, b=b, a=a))
    line.pose.orientation.w = 1.0
    return SceneUpdate(entities=[SceneEntity(
        timestamp=_stamp(plan.t0_ns), frame_id=FRAME, id=f"plan/{plan.sender}",
        lifetime=Duration(seconds=1), lines=[line])])
