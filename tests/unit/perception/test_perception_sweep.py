"""Sweep assembly: poses, gimbal angles and ordered rays into one arena-frame cloud."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.messages import Attitude, LidarScan, Pose2D, RangeCode
from marted.perception.result import PerceptionError
from marted.perception.sweep import (
    STEP_RAD,
    BodyPose,
    Sweep,
    assemble_sweep,
    ground_range_pitches,
    pose_interpolator,
    sensor_pose,
)


def test_sensor_pose_follows_the_frame_conventions() -> None:
    rover = Config().rover
    # Level, yaw 90 deg: the mount is lidar_forward_m ahead along +y, lidar_height_m up.
    R, p = sensor_pose(BodyPose(1.0, 2.0, 0.0, 0.0, 0.0, math.pi / 2), 0.0, 0.0, rover)
    assert np.allclose(p, [1.0, 2.0 + rover.lidar_forward_m, rover.lidar_height_m])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    # Gimbal pitch +10 deg tips the front beam down (Ry, right-handed about y).
    R, _ = sensor_pose(BodyPose(0, 0, 0, 0, 0, 0), 0.0, math.radians(10), rover)
    assert np.allclose(R @ [1, 0, 0], [math.cos(math.radians(10)), 0, -math.sin(math.radians(10))])


def test_sensor_pose_agrees_with_the_simulator() -> None:
    from marted.sim.lidar_model import sensor_pose as sim_pose

    rover = Config().rover
    rng = np.random.default_rng(2)
    for _ in range(20):
        x, y, z, r, p, yaw, gr, gp = rng.uniform(-0.5, 0.5, 8)
        R1, p1 = sensor_pose(BodyPose(x, y, z, r, p, yaw), gr, gp, rover)
        R2, p2 = sim_pose(x, y, z, r, p, yaw, gr, gp, rover)
        assert np.allclose(R1, R2) and np.allclose(p1, p2)


def test_sweep_cloud_matches_per_scan_points_and_keeps_lost_beams() -> None:
    from marted.sim.lidar_model import scan_points, simulate_sweep
    from marted.sim.world import World

    cfg = Config().with_updates(sim={"terrain": {"rocks": 0, "craters": 0}})
    world = World.generate(cfg, 1)
    raw = simulate_sweep(world, 1.0, 1.9, 0.2, np.radians([0.0, 10.0, 20.0]), np.random.default_rng(0), cfg)
    sweep = Sweep.from_transforms(raw)
    expected = np.concatenate([scan_points(r, R, p) for R, p, r, _ in raw])
    assert np.allclose(sweep.cloud(), expected)
    origins, dirs = sweep.missing_rays()
    n_missing = sum(int((~np.isfinite(r)).sum()) for _, _, r, _ in raw)
    assert origins.shape == dirs.shape == (n_missing, 3)
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)


def _scan(t_s: float, ranges: np.ndarray, pitch_rad: float) -> LidarScan:
    codes = np.where(np.isfinite(ranges), RangeCode.VALID, RangeCode.NO_OBJECT).astype(np.uint8)
    return LidarScan(t_s=t_s, device_t_ms=int(t_s * 1000), first_step=0, angle_min_rad=-540 * STEP_RAD,
                     angle_increment_rad=STEP_RAD, ranges_m=ranges, codes=codes, gimbal_pitch_rad=pitch_rad)


def test_assemble_sweep_places_each_scan_at_its_own_time() -> None:
    rover = Config().rover
    # The rover drives +x at 1 m/s while two scans are taken 1 s apart, front beam pitched
    # down so it meets flat ground: the hits must be 1 m apart plus the pitch difference.
    poses = [Pose2D(0.0, 0.0, 0.0, 0.0), Pose2D(2.0, 2.0, 0.0, 0.0)]
    atts = [Attitude(0.0, 0.0, 0.0, 0.0)]
    at = pose_interpolator(poses, atts)
    pitch = math.radians(20)
    r = rover.lidar_height_m / math.sin(pitch)
    ranges = np.full(1081, np.nan)
    ranges[540] = r
    sweep = assemble_sweep([_scan(0.5, ranges, pitch), _scan(1.5, ranges.copy(), pitch)], at, rover)
    cloud = sweep.cloud()
    ahead = rover.lidar_forward_m + rover.lidar_height_m / math.tan(pitch)
    assert np.allclose(cloud, [[0.5 + ahead, 0.0, 0.0], [1.5 + ahead, 0.0, 0.0]], atol=1e-9)
    assert sweep.missing_rays()[0].shape == (2 * 1080, 3)


def test_pose_interpolation_wraps_yaw_and_holds_the_ends() -> None:
    poses = [Pose2D(0.0, 0.0, 0.0, math.radians(170)), Pose2D(1.0, 1.0, 0.0, math.radians(-170))]
    at = pose_interpolator(poses, [Attitude(0.0, 0.1, -0.1, 0.0)])
    mid = at(0.5)
    assert math.isclose(abs(mid.yaw_rad), math.pi, abs_tol=1e-9)  # through 180, not through 0
    assert at(-5.0).x_m == 0.0 and at(5.0).x_m == 1.0
    assert mid.roll_rad == 0.1 and mid.pitch_rad == -0.1
    with pytest.raises(PerceptionError, match="at least one pose"):
        pose_interpolator([], [])


def test_ground_range_pitches_space_the_lines_evenly() -> None:
    p = ground_range_pitches(0.35, 0.5, 4.0, 36)
    r = 0.35 / np.tan(p)
    assert np.allclose(np.diff(r), 0.1)
    assert np.all(np.diff(p) < 0)  # nearest (steepest) first
    with pytest.raises(PerceptionError, match="near < far"):
        ground_range_pitches(0.35, 4.0, 0.5, 10)


def test_sweep_rejects_inconsistent_scans() -> None:
    R = np.eye(3)
    with pytest.raises(PerceptionError, match="same number of steps"):
        Sweep.from_transforms([(R, np.zeros(3), np.zeros(10), None), (R, np.zeros(3), np.zeros(11), None)])
    with pytest.raises(PerceptionError, match="at least one scan"):
        Sweep.from_transforms([])
