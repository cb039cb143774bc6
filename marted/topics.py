"""The rover's topics: what the daemon publishes on the bus, one typed message each.

Raw device data (IMU samples, gimbal states, scans, odometry, drive commands) goes out as the
device produced it; the estimator's results go out as events carrying what a listener needs to
record, show or score them (the scan a fix came from, the poses a sweep was placed with, the
start a plan was asked from). Subscribers: :mod:`marted.io.record_bus` (the flight recording and,
through it, the live view), the service's operator telemetry, the simulator's scoring.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from marted.bus import Topic
from marted.localization.deskew import BodyMotion
from marted.localization.matching import Fix
from marted.messages import (
    Attitude,
    DriveCommand,
    GimbalState,
    ImuSample,
    LidarScan,
    OccupancyGrid,
    Pose2D,
    Waypoint,
    WheelOdometry,
)
from marted.perception.result import Detection
from marted.perception.sweep import BodyPose, Sweep


@dataclass(frozen=True)
class TransformEvent:
    t_s: float
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]


@dataclass(frozen=True)
class FixEvent:
    """A good fix and what the tracker made of it (``pose_after``: the track after the decision)."""

    scan: LidarScan
    fix: Fix
    body: Pose2D  # the body pose the fix measures
    initial: bool
    accepted: bool
    reason: str
    pose_after: Pose2D | None
    motion: BodyMotion | None = None  # the body's motion the scan was deskewed with (on the move)


@dataclass(frozen=True)
class SweepEvent:
    t_s: float
    scans: Sequence[LidarScan]
    bodies: Sequence[BodyPose]  # the body pose each scan was placed with
    sweep: Sweep
    detection: Detection
    grid: OccupancyGrid  # the map after the detection was merged


@dataclass(frozen=True)
class PlanEvent:
    t_s: float
    waypoints: Sequence[Waypoint]
    start: Waypoint
    goal_yaw_rad: float | None


@dataclass(frozen=True)
class TelemetryEvent:
    """The slow-rate state, every ``tasks.telemetry_period_ms`` (None before the first attitude)."""

    t_s: float
    attitude: Attitude | None


@dataclass(frozen=True)
class StateEvent:
    t_s: float
    state: str
    detail: str


IMU: Topic[ImuSample] = Topic("imu", ImuSample)
ATTITUDE: Topic[Attitude] = Topic("attitude", Attitude)  # every AHRS update (62.5 Hz)
TELEMETRY: Topic[TelemetryEvent] = Topic("telemetry", TelemetryEvent)
GIMBAL: Topic[GimbalState] = Topic("gimbal", GimbalState)
TRANSFORM: Topic[TransformEvent] = Topic("transform", TransformEvent)
SCAN: Topic[LidarScan] = Topic("scan", LidarScan)
ODOMETRY: Topic[WheelOdometry] = Topic("odometry", WheelOdometry)
POSE: Topic[Pose2D] = Topic("pose", Pose2D)
DRIVE: Topic[DriveCommand] = Topic("drive", DriveCommand)
FIX: Topic[FixEvent] = Topic("fix", FixEvent)
SWEEP: Topic[SweepEvent] = Topic("sweep", SweepEvent)
PLAN: Topic[PlanEvent] = Topic("plan", PlanEvent)
STATE: Topic[StateEvent] = Topic("state", StateEvent)
