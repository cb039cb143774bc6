"""Conversions between :mod:`marted.messages` and Foxglove's well-known schemas (protobuf).

Pure functions, no I/O. The protobuf classes come from ``foxglove-schemas-protobuf``, so a
recording opens in Foxglove as it is. Frames (see :mod:`marted.messages`): ``arena`` is the world
frame, ``base_link`` the body, ``mount`` the gimbal base, ``lidar`` the sensor. Attitude angles
follow ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

Conventions that a plain Foxglove reader would not guess:

The conventions a plain Foxglove reader would not guess: ``docs/recording.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud as PointCloudMsg
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from marted.messages import (
    Cell,
    LidarScan,
    Obstacle,
    OccupancyGrid,
    PointCloud,
    Pose2D,
    RangeCode,
    Waypoint,
)

ARENA_FRAME = "arena"

# The well-known schemas marted writes, by their exact Foxglove names.
MESSAGE_CLASSES: dict[str, type[Any]] = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (LaserScan, PointCloudMsg, Grid, PoseInFrame, FrameTransform, SceneUpdate, Log)
}

# Foxglove's Log levels by name (stdlib and structlog level names).
_LOG_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "warn": Log.WARNING,
               "error": Log.ERROR, "critical": Log.FATAL, "fatal": Log.FATAL}

_ROCK_COLOR = Color(r=0.55, g=0.55, b=0.6, a=0.9)
_CRATER_COLOR = Color(r=0.6, g=0.35, b=0.15, a=0.9)
_PLAN_COLOR = Color(r=0.1, g=0.8, b=0.2, a=1.0)


def timestamp(t_s: float) -> Timestamp:
    """Clock seconds as a protobuf Timestamp (negative or non-finite times become 0)."""
    ns = time_ns(t_s)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def time_ns(t_s: float) -> int:
    """Clock seconds in integer nanoseconds, the unit of MCAP log times (never negative)."""
    if not math.isfinite(t_s) or t_s <= 0.0:
        return 0
    return round(t_s * 1e9)


def seconds(ts: Timestamp) -> float:
    return float(ts.seconds) + float(ts.nanos) * 1e-9


def quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quaternion:
    """The quaternion of ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (body -> parent)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return Quaternion(
        w=cr * cp * cy + sr * sp * sy,
        x=sr * cp * cy - cr * sp * sy,
        y=cr * sp * cy + sr * cp * sy,
        z=cr * cp * sy - sr * sp * cy,
    )


def rpy(q: Quaternion) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians of a quaternion, inverse of :func:`quaternion`."""
    w, x, y, z = q.w, q.x, q.y, q.z
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _pose(x_m: float, y_m: float, z_m: float = 0.0, yaw_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=quaternion(0.0, 0.0, yaw_rad))


# ---------------------------------------------------------------------------------------------
# Sensor data
# ---------------------------------------------------------------------------------------------


def laser_scan(s: LidarScan, frame_id: str = "lidar") -> LaserScan:
    n = int(s.ranges_m.shape[0])
    end = s.angle_min_rad + s.angle_increment_rad * max(n - 1, 0)
    return LaserScan(
        timestamp=timestamp(s.t_s),
        frame_id=frame_id,
        pose=_pose(0.0, 0.0),
        start_angle=s.angle_min_rad,
        end_angle=end,
        ranges=np.asarray(s.ranges_m, dtype=np.float64).tolist(),
        intensities=np.asarray(s.codes, dtype=np.float64).tolist(),
    )


def lidar_scan_from(msg: LaserScan, first_step: int = 0, device_t_ms: int = 0) -> LidarScan:
    """A :class:`LidarScan` back from a recorded LaserScan (codes from ``intensities``)."""
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    n = ranges.shape[0]
    if len(msg.intensities) == n:
        codes = np.asarray(msg.intensities, dtype=np.float64).astype(np.uint8)
    else:
        codes = np.where(np.isfinite(ranges), RangeCode.VALID, RangeCode.MEASUREMENT_ERROR).astype(np.uint8)
    ranges = np.where(codes == RangeCode.VALID, ranges, np.nan)
    inc = (msg.end_angle - msg.start_angle) / (n - 1) if n > 1 else 0.0
    return LidarScan(t_s=seconds(msg.timestamp), device_t_ms=device_t_ms, first_step=first_step,
                     angle_min_rad=msg.start_angle, angle_increment_rad=inc, ranges_m=ranges, codes=codes)


def point_cloud(c: PointCloud, frame_id: str = ARENA_FRAME) -> PointCloudMsg:
    pts = np.ascontiguousarray(np.asarray(c.points_m, dtype=np.float32).reshape(-1, 3))
    fields = [PackedElementField(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
              for i, name in enumerate(("x", "y", "z"))]
    return PointCloudMsg(timestamp=timestamp(c.t_s), frame_id=frame_id, pose=_pose(0.0, 0.0),
                         point_stride=12, fields=fields, data=pts.tobytes())


def points_from(msg: PointCloudMsg) -> np.ndarray:
    """The N x 3 float64 points of a PointCloud written by :func:`point_cloud`."""
    if msg.point_stride != 12:
        raise ValueError(f"expected a 12-byte x/y/z float32 point stride, got {msg.point_stride}")
    return np.frombuffer(msg.data, dtype=np.float32).reshape(-1, 3).astype(np.float64)


def grid(g: OccupancyGrid, frame_id: str = ARENA_FRAME) -> Grid:
    rows, cols = g.shape
    cls = np.ascontiguousarray(g.cells, dtype=np.uint8)
    fields = [PackedElementField(name="class", offset=0, type=PackedElementField.UINT8)]
    if g.depth_m is None:
        data = cls.tobytes()
        stride = 1
    else:
        # Packed per cell: class u8 then depth f32 (Foxglove reads unaligned packed fields).
        cell = np.dtype([("class", np.uint8), ("depth_m", "<f4")])
        packed = np.empty((rows, cols), dtype=cell)
        packed["class"] = cls
        packed["depth_m"] = np.asarray(g.depth_m, dtype=np.float32)
        data = packed.tobytes()
        stride = 5
        fields.append(PackedElementField(name="depth_m", offset=1, type=PackedElementField.FLOAT32))
    return Grid(timestamp=timestamp(g.t_s), frame_id=frame_id, pose=_pose(g.origin_x_m, g.origin_y_m),
                column_count=cols, cell_size=Vector2(x=g.resolution_m, y=g.resolution_m),
                row_stride=cols * stride, cell_stride=stride, fields=fields, data=data)


def occupancy_grid_from(msg: Grid) -> OccupancyGrid:
    cols = msg.column_count
    if cols <= 0 or msg.cell_stride not in (1, 5) or msg.row_stride != cols * msg.cell_stride:
        raise ValueError(f"not a marted grid (columns {cols}, strides {msg.row_stride}/{msg.cell_stride})")
    rows = len(msg.data) // msg.row_stride
    depth = None
    if msg.cell_stride == 1:
        cells = np.frombuffer(msg.data, dtype=np.uint8).reshape(rows, cols).copy()
    else:
        packed = np.frombuffer(msg.data, dtype=np.dtype([("class", np.uint8), ("depth_m", "<f4")]))
        cells = packed["class"].reshape(rows, cols).copy()
        depth = packed["depth_m"].reshape(rows, cols).astype(np.float64)
    if cells.size and int(cells.max()) > max(Cell):
        raise ValueError("grid holds cell classes outside marted.messages.Cell")
    return OccupancyGrid(origin_x_m=msg.pose.position.x, origin_y_m=msg.pose.position.y,
                         resolution_m=msg.cell_size.x, cells=cells, depth_m=depth, t_s=seconds(msg.timestamp))


# ---------------------------------------------------------------------------------------------
# Poses and frames
# ---------------------------------------------------------------------------------------------


def pose_in_frame(p: Pose2D, frame_id: str = ARENA_FRAME) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(p.t_s), frame_id=frame_id, pose=_pose(p.x_m, p.y_m, 0.0, p.yaw_rad))


def pose2d_from(msg: PoseInFrame) -> Pose2D:
    _, _, yaw = rpy(msg.pose.orientation)
    return Pose2D(t_s=seconds(msg.timestamp), x_m=msg.pose.position.x, y_m=msg.pose.position.y, yaw_rad=yaw)


def frame_transform(t_s: float, parent: str, child: str, xyz_m: Sequence[float],
                    rpy_rad: Sequence[float]) -> FrameTransform:
    if len(xyz_m) != 3 or len(rpy_rad) != 3:
        raise ValueError(f"a transform needs 3 translations and 3 angles (got {len(xyz_m)}, {len(rpy_rad)})")
    return FrameTransform(timestamp=timestamp(t_s), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=xyz_m[0], y=xyz_m[1], z=xyz_m[2]),
                          rotation=quaternion(rpy_rad[0], rpy_rad[1], rpy_rad[2]))


# ---------------------------------------------------------------------------------------------
# Decisions: plans and obstacles as scene entities
# ---------------------------------------------------------------------------------------------


def plan_scene(t_s: float, waypoints: Sequence[Waypoint], entity_id: str = "plan") -> SceneUpdate:
    line = LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=_pose(0.0, 0.0), thickness=0.03,
                         points=[Point3(x=w.x_m, y=w.y_m, z=0.02) for w in waypoints], color=_PLAN_COLOR)
    meta = [KeyValuePair(key=f"yaw_rad.{i}", value=repr(w.yaw_rad)) for i, w in enumerate(waypoints)]
    entity = SceneEntity(timestamp=timestamp(t_s), frame_id=ARENA_FRAME, id=entity_id, lines=[line], metadata=meta)
    return SceneUpdate(entities=[entity])


def waypoints_from(msg: SceneUpdate) -> list[Waypoint]:
    out: list[Waypoint] = []
    for entity in msg.entities:
        yaws = {kv.key: kv.value for kv in entity.metadata}
        for line in entity.lines:
            for i, p in enumerate(line.points):
                out.append(Waypoint(p.x, p.y, float(yaws.get(f"yaw_rad.{i}", "nan"))))
    return out


def obstacles_scene(t_s: float, obstacles: Sequence[Obstacle], entity_id: str = "obstacles") -> SceneUpdate:
    cylinders = []
    meta = []
    for i, o in enumerate(obstacles):
        # Rocks stand on the ground, craters reach below it (height_m is a depth for craters).
        z_m = o.height_m / 2 if o.kind == "rock" else -o.height_m / 2
        cylinders.append(CylinderPrimitive(
            pose=_pose(o.x_m, o.y_m, z_m), size=Vector3(x=o.size_m, y=o.size_m, z=o.height_m),
            bottom_scale=1.0, top_scale=1.0, color=_ROCK_COLOR if o.kind == "rock" else _CRATER_COLOR))
        meta.append(KeyValuePair(key=f"kind.{i}", value=o.kind))
        meta.append(KeyValuePair(key=f"points.{i}", value=str(o.points)))
    entity = SceneEntity(timestamp=timestamp(t_s), frame_id=ARENA_FRAME, id=entity_id, cylinders=cylinders,
                         metadata=meta)
    return SceneUpdate(entities=[entity])


def obstacles_from(msg: SceneUpdate) -> list[Obstacle]:
    out: list[Obstacle] = []
    for entity in msg.entities:
        meta = {kv.key: kv.value for kv in entity.metadata}
        for i, c in enumerate(entity.cylinders):
            out.append(Obstacle(kind=meta.get(f"kind.{i}", "rock"), x_m=c.pose.position.x, y_m=c.pose.position.y,
                                size_m=c.size.x, height_m=c.size.z, points=int(meta.get(f"points.{i}", "0"))))
    return out


def log(t_s: float, level: str, name: str, message: str, file: str = "", line: int = 0) -> Log:
    return Log(timestamp=timestamp(t_s), level=_LOG_LEVELS.get(level.lower(), Log.UNKNOWN),
               message=message, name=name, file=file, line=max(0, int(line)))
