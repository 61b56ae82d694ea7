"""Truth, scene and tf as Foxglove messages, so a recording opens in Foxglove's 3D panel as it is."""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from google.protobuf.timestamp_pb2 import Timestamp

WORLD_FRAME = "world"
TRAIL_S = 3.0  # [s] of each MAV's path drawn behind it in the scene


def mav_frame(i: int) -> str:
    return f"mav{i}"


def local_frame(i: int) -> str:
    """MAV i's own level frame, in which its agent tracks its neighbours: origin at the MAV, z up, the yaw of
    its local frame (unknown to the MAV itself, known to the world)."""
    return f"mav{i}/local"


def camera_frame(i: int, c: int) -> str:
    """Camera c of MAV i (OpenCV's optical frame: x right, y down, z forward), a child of ``mav<i>``."""
    return f"mav{i}/camera{c}"


def _stamp(stamp_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(stamp_ns))
    return ts


def truth(stamp_ns: int, x: np.ndarray, q_xyzw: np.ndarray) -> PosesInFrame:
    """Vehicle k's pose in the world frame as pose k."""
    msg = PosesInFrame(timestamp=_stamp(stamp_ns), frame_id=WORLD_FRAME)
    for p, q in zip(x.tolist(), q_xyzw.tolist()):
        pose = msg.poses.add()
        pose.position.x, pose.position.y, pose.position.z = p
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
    return msg


def truth_positions(msg: PosesInFrame) -> np.ndarray:
    """(N, 3) positions from a truth message."""
    return np.array([(p.position.x, p.position.y, p.position.z) for p in msg.poses], float).reshape(-1, 3)


def truth_attitudes(msg: PosesInFrame) -> np.ndarray:
    """(N, 4) attitude quaternions (x, y, z, w) from a truth message."""
    return np.array([(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w) for p in msg.poses], float).reshape(-1, 4)


def tf(stamp_ns: int, x: np.ndarray, q_xyzw: np.ndarray, camera_q: np.ndarray | None = None,
       local_yaw: np.ndarray | None = None) -> FrameTransforms:
    """world -> mav<i> for every MAV; with ``camera_q`` (C, 4) (image mode) also mav<i> -> mav<i>/camera<c>,
    each camera's optical frame in the body frame, so Foxglove can place the images in 3D; with ``local_yaw``
    (N,) [rad] also world -> mav<i>/local, the frame the agent's tracks are in (``local_frame``)."""
    msg = FrameTransforms()
    ts = _stamp(stamp_ns)
    for i, (p, q) in enumerate(zip(x.tolist(), q_xyzw.tolist())):
        t = msg.transforms.add()
        t.timestamp.CopyFrom(ts)
        t.parent_frame_id, t.child_frame_id = WORLD_FRAME, mav_frame(i)
        t.translation.x, t.translation.y, t.translation.z = p
        t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = q
        if local_yaw is not None:
            t = msg.transforms.add()
            t.timestamp.CopyFrom(ts)
            t.parent_frame_id, t.child_frame_id = WORLD_FRAME, local_frame(i)
            t.translation.x, t.translation.y, t.translation.z = p
            half = 0.5 * float(local_yaw[i])
            t.rotation.z, t.rotation.w = math.sin(half), math.cos(half)
        for c, qc in enumerate(() if camera_q is None else camera_q.tolist()):
            t = msg.transforms.add()
            t.timestamp.CopyFrom(ts)
            t.parent_frame_id, t.child_frame_id = mav_frame(i), camera_frame(i, c)
            t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = qc
    return msg


def tracks(stamp_ns: int, i: int, p_rel_local: list[tuple[float, float, float]], diameter: float) -> SceneUpdate:
    """Agent i's confirmed tracks as spheres in its own frame (``local_frame(i)``): where it believes its
    neighbours are, to be seen against the truth."""
    msg = SceneUpdate()
    e = msg.entities.add(timestamp=_stamp(stamp_ns), frame_id=local_frame(i), id=f"tracks{i}")
    for p in p_rel_local:
        _sphere(e, np.asarray(p, float), diameter, (1.0, 0.55, 0.0, 0.6))
    return msg


def _sphere(entity: SceneEntity, center: np.ndarray, diameter: float, rgba: tuple[float, float, float, float]) -> None:
    s: SpherePrimitive = entity.spheres.add()
    s.pose.position.x, s.pose.position.y, s.pose.position.z = (float(v) for v in center)
    s.pose.orientation.w = 1.0
    s.size.x = s.size.y = s.size.z = float(diameter)
    s.color.CopyFrom(Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]))


def scene(
    stamp_ns: int, x: np.ndarray, collision_radius: float, failsafe: np.ndarray,
    obstacle_centres: np.ndarray, obstacle_radius: np.ndarray, goal: np.ndarray | None,
    trail: np.ndarray | None = None,
) -> SceneUpdate:
    """Vehicles (blue, red in failsafe) with their trails ``trail`` (T, N, 3, oldest first), obstacles (grey)
    and the goal (green) in the world frame."""
    msg = SceneUpdate()
    ts = _stamp(stamp_ns)
    for i, p in enumerate(x):
        e = msg.entities.add(timestamp=ts, frame_id=WORLD_FRAME, id=f"mav{i}")
        _sphere(e, p, 2 * collision_radius, (0.9, 0.2, 0.2, 0.9) if failsafe[i] else (0.2, 0.5, 0.95, 0.9))
        if trail is not None and len(trail) >= 2:
            line = e.lines.add(type=LinePrimitive.LINE_STRIP, thickness=0.03, scale_invariant=False)
            line.pose.orientation.w = 1.0
            line.color.CopyFrom(Color(r=0.2, g=0.5, b=0.95, a=0.5))
            for q in trail[:, i].tolist():
                pt = line.points.add()
                pt.x, pt.y, pt.z = q
    for k, (c, r) in enumerate(zip(obstacle_centres, obstacle_radius)):
        e = msg.entities.add(timestamp=ts, frame_id=WORLD_FRAME, id=f"obstacle{k}")
        _sphere(e, c, 2 * r, (0.6, 0.6, 0.6, 0.7))
    if goal is not None:
        e = msg.entities.add(timestamp=ts, frame_id=WORLD_FRAME, id="goal")
        _sphere(e, goal, 0.3, (0.2, 0.85, 0.3, 0.9))
    return msg


__all__ = ["truth", "truth_positions", "tf", "scene", "mav_frame", "WORLD_FRAME", "Pose"]
