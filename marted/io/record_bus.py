"""The flight recorder as a bus subscriber: each topic to its MCAP channel(s).

The daemon publishes; this decides what goes into the recording (and the live view, which is a
sink of the recorder). ``/fix`` is the body pose a fix measures (what ``/pose`` and ``/truth``
describe), ``/fix/lidar`` the localizer's own answer, the LIDAR's pose. A sweep records its cloud,
the scans with the exact body poses they were placed with (``marted replay`` rebuilds the sweep
from them), the obstacles and the merged grid.
"""

from __future__ import annotations

from marted import topics
from marted.bus import Bus
from marted.io.recorder import Recorder
from marted.messages import PointCloud, Pose2D


def attach(bus: Bus, recorder: Recorder) -> None:
    """Subscribe ``recorder`` to every topic it records."""
    bus.subscribe(topics.IMU, recorder.imu)
    bus.subscribe(topics.GIMBAL, recorder.gimbal)
    bus.subscribe(topics.TRANSFORM, lambda e: recorder.transform(e.t_s, e.parent, e.child, e.xyz, e.rpy))
    bus.subscribe(topics.SCAN, recorder.scan)
    bus.subscribe(topics.ODOMETRY, recorder.odometry)
    bus.subscribe(topics.POSE, recorder.pose)
    bus.subscribe(topics.DRIVE, recorder.drive)
    bus.subscribe(topics.STATE, lambda e: recorder.state(e.t_s, e.state, e.detail))
    bus.subscribe(topics.TELEMETRY, lambda e: _telemetry(recorder, e))
    bus.subscribe(topics.FIX, lambda e: _fix(recorder, e))
    bus.subscribe(topics.SWEEP, lambda e: _sweep(recorder, e))
    bus.subscribe(topics.PLAN, lambda e: recorder.plan(e.t_s, e.waypoints, start=e.start,
                                                       goal_yaw_rad=e.goal_yaw_rad))


def _telemetry(recorder: Recorder, e: topics.TelemetryEvent) -> None:
    if e.attitude is not None:
        recorder.attitude(e.attitude)
    recorder.tick()


def _fix(recorder: Recorder, e: topics.FixEvent) -> None:
    if e.motion is not None:  # first: replay deskews the scan of the /fix/lidar that follows
        m = e.motion
        recorder.json("/fix/motion", "marted.ScanMotion", {"t_s": e.scan.t_s, "speed_m_s": m.speed_m_s,
                                                           "yaw_rate_rad_s": m.yaw_rate_rad_s,
                                                           "lateral_m_s": m.lateral_m_s})
    recorder.pose(e.body, channel="/fix")
    f = e.fix
    recorder.pose(Pose2D(e.scan.t_s, f.x_m, f.y_m, f.yaw_rad, f.cov), channel="/fix/lidar")


def _sweep(recorder: Recorder, e: topics.SweepEvent) -> None:
    t_s = e.scans[-1].t_s
    recorder.cloud(PointCloud(t_s, e.sweep.cloud(), e.sweep.sensor_xyz_m()))
    recorder.sweep(t_s, e.scans, e.bodies)
    recorder.obstacles(e.t_s, e.detection.obstacles)
    recorder.grid(e.grid)
