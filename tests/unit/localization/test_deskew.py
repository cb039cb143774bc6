"""Deskewing a scan taken on the move: unicycle displacement, points at the stamp, fixes against truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.geometry import wrap_pi
from marted.localization import Localizer, PosePrior
from marted.localization.deskew import BodyMotion, body_displacement, deskew_points, deskew_scan, step_offsets_s
from marted.messages import LidarScan
from marted.sim.lidar_model import FRONT_STEP, sensor_poses, simulate_scan, step_angles_rad, step_times_s
from marted.sim.world import World

STEP_RAD = 2.0 * math.pi / 1440


def _config(noise_m: float = 0.0) -> Config:
    return Config().with_updates(sim={"lidar": {"range_noise_m": noise_m}})


def _moving_scan(cfg: Config, body: tuple[float, float, float], motion: BodyMotion, seed: int = 0,
                 first_step: int = 0, last_step: int = 1080) -> LidarScan:
    """A scan rendered step by step from the body's unicycle motion, stamped at step 0 (t = 0)."""
    tau = step_times_s(0.0, first_step, last_step)
    dx, dy, th = body_displacement(motion, tau)
    x0, y0, yaw0 = body
    c, s = math.cos(yaw0), math.sin(yaw0)
    x, y, yaw = x0 + c * dx - s * dy, y0 + s * dx + c * dy, yaw0 + th
    zero = np.zeros_like(tau)
    R, p = sensor_poses(x, y, zero, zero, zero, yaw, zero, zero, cfg.rover)
    ranges, codes = simulate_scan(World.flat(cfg), R, p, np.random.default_rng(seed), cfg.sim.lidar,
                                  first_step, last_step)
    return LidarScan(0.0, 0, first_step, (first_step - FRONT_STEP) * STEP_RAD, STEP_RAD, ranges, codes)


def _sensor_at_stamp(cfg: Config, body: tuple[float, float, float]) -> tuple[float, float, float]:
    f = cfg.rover.lidar_forward_m
    return body[0] + f * math.cos(body[2]), body[1] + f * math.sin(body[2]), body[2]


def test_body_displacement_is_the_unicycle_arc_and_its_straight_limit() -> None:
    tau = np.linspace(0.0, 0.02, 9)
    m = BodyMotion(0.4, math.radians(45.0))
    dx, dy, th = body_displacement(m, tau)
    w = m.yaw_rate_rad_s
    assert np.allclose(dx, 0.4 / w * np.sin(w * tau), atol=1e-15)
    assert np.allclose(dy, 0.4 / w * (1.0 - np.cos(w * tau)), atol=1e-15)
    assert np.allclose(th, w * tau)
    dx0, dy0, th0 = body_displacement(BodyMotion(0.4, 0.0, 0.1), tau)
    assert np.allclose(dx0, 0.4 * tau) and np.allclose(dy0, 0.1 * tau) and np.all(th0 == 0.0)
    # Lateral speed rotates with the body like the forward one: (v, u) -> (-u, v) is a quarter turn.
    ax, ay, _ = body_displacement(BodyMotion(0.0, w, 0.4), tau)
    assert np.allclose(ax, -dy, atol=1e-15) and np.allclose(ay, dx, atol=1e-15)


def test_step_times_follow_the_stamp_at_step_0() -> None:
    cfg = _config()
    scan = _moving_scan(cfg, (3.0, 2.0, 0.3), BodyMotion(0.4, 0.0), first_step=100, last_step=900)
    t = step_offsets_s(scan)
    assert t[0] == pytest.approx(100 * 0.025 / 1440) and t[-1] == pytest.approx(900 * 0.025 / 1440)


@pytest.mark.parametrize("motion", [BodyMotion(0.4, 0.0), BodyMotion(0.0, math.radians(45.0)),
                                    BodyMotion(0.4, math.radians(20.0)), BodyMotion(-0.4, math.radians(-45.0))])
def test_deskewed_points_lie_on_the_walls_seen_from_the_stamp_pose(motion: BodyMotion) -> None:
    cfg = _config()
    L, W = cfg.arena.length_m, cfg.arena.width_m
    body = (3.1, 1.7, 0.7)
    scan = _moving_scan(cfg, body, motion)
    sx, sy, syaw = _sensor_at_stamp(cfg, body)

    def wall_distance(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c, s = math.cos(syaw), math.sin(syaw)
        ax, ay = sx + c * x - s * y, sy + s * x + c * y
        return np.min(np.abs(np.stack([ax, L - ax, ay, W - ay])), axis=0)

    x, y = deskew_points(scan, motion, cfg.rover.lidar_forward_m)
    ok = np.isfinite(x)
    assert ok.sum() > 1000
    assert np.max(wall_distance(x[ok], y[ok])) < 1e-6
    # Taken as if measured at once, the same returns miss the walls by millimetres.
    raw = scan.ranges_m[ok]
    a = scan.angles_rad[ok]
    assert np.max(wall_distance(raw * np.cos(a), raw * np.sin(a))) > 0.004
    angles, ranges = deskew_scan(scan, motion, cfg.rover.lidar_forward_m)
    assert np.all(np.diff(angles) > 0)
    good = np.isfinite(ranges)
    assert np.max(wall_distance(ranges[good] * np.cos(angles[good]), ranges[good] * np.sin(angles[good]))) < 1e-6


def test_a_fix_of_a_deskewed_scan_is_the_sensor_pose_at_the_stamp() -> None:
    cfg = _config(noise_m=0.010)
    loc = Localizer(cfg.rover, cfg.arena, cfg.localization)
    motion = BodyMotion(0.4, math.radians(45.0))
    errors_with, errors_without = [], []
    rng = np.random.default_rng(11)
    for k in range(8):
        body = (rng.uniform(1.0, 6.0), rng.uniform(0.8, cfg.arena.width_m - 0.8), rng.uniform(-math.pi, math.pi))
        scan = _moving_scan(cfg, body, motion, seed=k)
        sx, sy, syaw = _sensor_at_stamp(cfg, body)
        prior = PosePrior(sx + 0.02, sy - 0.02, syaw + 0.01, 0.05, math.radians(2.0))
        for use, out in ((motion, errors_with), (None, errors_without)):
            fix = loc.fix_tracked(scan, syaw + 0.01, prior, motion=use)
            assert fix.ok, fix.reason
            out.append((math.hypot(fix.x_m - sx, fix.y_m - sy), abs(wrap_pi(fix.yaw_rad - syaw))))
    pos_with = max(e[0] for e in errors_with)
    pos_without = max(e[0] for e in errors_without)
    assert pos_with < 0.004
    assert max(e[1] for e in errors_with) < math.radians(0.15)
    assert pos_without > 2.0 * pos_with  # the skew is what the fix had to absorb


def test_a_still_scan_is_left_as_it_is() -> None:
    cfg = _config(noise_m=0.010)
    scan = _moving_scan(cfg, (3.0, 2.0, 0.0), BodyMotion(0.0, 0.0))
    angles, ranges = deskew_scan(scan, BodyMotion(0.0, 0.0), cfg.rover.lidar_forward_m)
    assert angles.shape == scan.ranges_m.shape
    assert np.allclose(angles, step_angles_rad(), atol=1e-12)
    assert np.allclose(ranges, scan.ranges_m, atol=1e-12, equal_nan=True)


def test_bad_motion_and_scans_are_refused() -> None:
    with pytest.raises(ValueError, match="body motion must be finite"):
        BodyMotion(math.nan, 0.0)
    with pytest.raises(ValueError, match="body motion must be finite"):
        BodyMotion(0.1, math.inf)
    cfg = _config()
    scan = _moving_scan(cfg, (3.0, 2.0, 0.0), BodyMotion(0.0, 0.0))
    bad = LidarScan(0.0, 0, 0, scan.angle_min_rad, scan.angle_increment_rad, scan.ranges_m, scan.codes,
                    scan_period_s=0.0)
    with pytest.raises(ValueError, match="positive angle increment and period"):
        step_offsets_s(bad)
    with pytest.raises(ValueError, match="lidar_forward_m must be finite"):
        deskew_points(scan, BodyMotion(0.1, 0.0), math.nan)
