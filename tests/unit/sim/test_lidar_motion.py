"""A scan that takes time: step times (SCIP 2.0), per-step sensor poses, ranges from each step's own pose."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from marted import hal
from marted.clock import LoopClock, run
from marted.config import Config
from marted.messages import DriveCommand, RangeCode
from marted.sim.backends import factories
from marted.sim.lidar_model import (
    N_STEPS,
    sensor_pose,
    sensor_poses,
    simulate_echo_scan,
    simulate_scan,
    step_angles_rad,
    step_times_s,
)
from marted.sim.rig import SimRig
from marted.sim.world import World

SPEED_M_S = 0.4
TURN_RAD_S = math.radians(45.0)
STEP_S = 0.025 / 1440


def _config(**lidar: object) -> Config:
    return Config().with_updates(sim={"lidar": {"range_noise_m": 0.0, **lidar}})


def test_steps_are_measured_one_after_another_from_the_step_0_stamp() -> None:
    t = step_times_s(10.0)
    assert t.shape == (N_STEPS,)
    assert t[0] == 10.0
    assert np.allclose(np.diff(t), STEP_S, rtol=0, atol=1e-12)
    assert t[-1] == pytest.approx(10.0 + 1080 * 0.025 / 1440, abs=1e-12)  # 18.75 ms after the stamp
    # A partial scan keeps the stamp of step 0: its first step comes later.
    part = step_times_s(10.0, 100, 200)
    assert part[0] == pytest.approx(10.0 + 100 * STEP_S, abs=1e-12) and part.shape == (101,)
    with pytest.raises(ValueError, match="first_step"):
        step_times_s(0.0, 5, 2)
    with pytest.raises(ValueError, match="finite stamp"):
        step_times_s(math.nan)
    with pytest.raises(ValueError, match="positive period"):
        step_times_s(0.0, scan_period_s=0.0)


def _unicycle(x0: float, y0: float, yaw0: float, tau: np.ndarray) -> tuple[np.ndarray, ...]:
    """Body pose after ``tau`` at SPEED_M_S and TURN_RAD_S (exact arc)."""
    yaw = yaw0 + TURN_RAD_S * tau
    x = x0 + SPEED_M_S / TURN_RAD_S * (np.sin(yaw) - math.sin(yaw0))
    y = y0 - SPEED_M_S / TURN_RAD_S * (np.cos(yaw) - math.cos(yaw0))
    return x, y, yaw


def test_a_scan_while_driving_and_turning_has_every_range_from_its_own_pose() -> None:
    cfg = _config()
    world = World.flat(cfg)
    L, W = cfg.arena.length_m, cfg.arena.width_m
    t = step_times_s(0.0)
    x, y, yaw = _unicycle(4.0, W / 2.0, 0.0, t)
    zero = np.zeros_like(t)
    R, p = sensor_poses(x, y, zero, zero, zero, yaw, zero, zero, cfg.rover)
    ranges, codes = simulate_scan(world, R, p, np.random.default_rng(1), cfg.sim.lidar)
    # The far wall's face is x = L: a level beam at heading yaw_i + a_i from p_i meets it at
    # (L - px_i) / cos(yaw_i + a_i), where that point lies on the wall.
    heading = yaw + step_angles_rad()
    r_wall = (L - p[:, 0]) / np.cos(heading)
    hit_y = p[:, 1] + r_wall * np.sin(heading)
    on_wall = (np.cos(heading) > 0.2) & (hit_y > 0.05) & (hit_y < W - 0.05)
    assert on_wall.sum() > 150
    assert np.all(codes[on_wall] == RangeCode.VALID)
    assert np.max(np.abs(ranges[on_wall] - r_wall[on_wall])) < 1e-6
    # The same scan from the stamp's pose alone is off by millimetres after half a turn.
    R0, p0 = sensor_pose(4.0, W / 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cfg.rover)
    still, _ = simulate_scan(world, R0, p0, np.random.default_rng(1), cfg.sim.lidar)
    late = on_wall & (np.arange(N_STEPS) > 560)
    assert np.max(np.abs(still[late] - r_wall[late])) > 0.003
    # The echo model casts the same surfaces from the same per-step poses.
    echo = simulate_echo_scan(world, R, p, np.random.default_rng(1), cfg.sim.lidar)
    assert np.allclose(echo.ranges_m[on_wall], ranges[on_wall], atol=1e-12)


def test_per_step_poses_must_match_the_steps() -> None:
    cfg = _config()
    world = World.flat(cfg)
    zero = np.zeros(10)
    R, p = sensor_poses(zero + 4.0, zero + 2.0, zero, zero, zero, zero, zero, zero, cfg.rover)
    with pytest.raises(ValueError, match=r"per-step sensor poses need R of shape \(1081, 3, 3\)"):
        simulate_scan(world, R, p, np.random.default_rng(0), cfg.sim.lidar)
    ranges, _ = simulate_scan(world, R, p, np.random.default_rng(0), cfg.sim.lidar, 0, 9)
    assert ranges.shape == (10,)
    with pytest.raises(ValueError, match="finite"):
        sensor_poses(zero + math.nan, zero, zero, zero, zero, zero, zero, zero, cfg.rover)


def test_per_step_poses_equal_the_single_pose_function() -> None:
    cfg = Config()
    rng = np.random.default_rng(3)
    v = rng.uniform(-1.0, 1.0, (8, 20))
    R, p = sensor_poses(*v, cfg.rover)
    for k in range(20):
        R1, p1 = sensor_pose(*(float(c) for c in v[:, k]), cfg.rover)
        assert np.allclose(R[k], R1, atol=1e-12) and np.allclose(p[k], p1, atol=1e-12)


def _drive_and_scan(cfg: Config) -> tuple[object, SimRig, float]:
    async def main() -> tuple[object, SimRig, float]:
        clock = LoopClock(asyncio.get_running_loop())
        rig = SimRig.from_config(cfg, clock, World.flat(cfg))
        dev = hal.open_devices(cfg, clock, {"sim": factories(rig)})
        for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
            await d.start()
        # Turning left while driving: the right wheels faster.
        for _ in range(40):
            await dev.drive.send(DriveCommand(clock.now_s(), 0.15, 0.40))
            await asyncio.sleep(0.025)
        scan = await dev.lidar.scan()
        delivered_s = clock.now_s()
        for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
            await d.stop()
        return scan, rig, delivered_s

    return run(main(), virtual=True)


def test_the_sim_lidar_renders_each_step_from_the_rigs_pose_at_its_time_and_delivers_after_the_last() -> None:
    cfg = Config().with_updates(sim={"start": {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0},
                                     "lidar": {"range_noise_m": 0.0}})
    scan, rig, delivered_s = _drive_and_scan(cfg)
    assert delivered_s == pytest.approx(scan.t_s + 1080 * STEP_S, abs=1e-9)  # type: ignore[attr-defined]
    t = step_times_s(scan.t_s)  # type: ignore[attr-defined]
    q = rig.poses_at(t)
    assert np.all(np.diff(q[:, 5]) > 0) and (q[-1, 0] - q[0, 0]) > 0.004  # turning and driving
    R, p = rig.sensor_poses_at(t, 0.0, 0.0)
    truth, _ = simulate_scan(rig.world, R, p, np.random.default_rng(0), cfg.sim.lidar)
    ok = np.isfinite(truth)
    assert ok.sum() > 900
    assert np.max(np.abs(scan.ranges_m[ok] - truth[ok])) < 1e-9  # type: ignore[attr-defined]
    # Each time's pose is the rig's own interpolation between its physics states.
    for k in (0, 540, 1080):
        assert np.allclose(q[k], rig.pose_at(float(t[k])), atol=1e-12)


def test_scan_motion_off_casts_the_whole_scan_from_the_stamp_and_delivers_at_it() -> None:
    cfg = Config().with_updates(sim={"start": {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0},
                                     "lidar": {"range_noise_m": 0.0, "scan_motion": False}})
    scan, rig, delivered_s = _drive_and_scan(cfg)
    assert delivered_s == pytest.approx(scan.t_s, abs=1e-9)  # type: ignore[attr-defined]
    R, p = rig.sensor_pose_at(scan.t_s)  # type: ignore[attr-defined]
    truth, _ = simulate_scan(rig.world, R, p, np.random.default_rng(0), cfg.sim.lidar)
    ok = np.isfinite(truth)
    assert np.max(np.abs(scan.ranges_m[ok] - truth[ok])) < 1e-9  # type: ignore[attr-defined]


def test_a_scan_during_a_gimbal_slew_has_each_step_at_the_servos_angle_at_its_time() -> None:
    cfg = Config().with_updates(sim={"start": {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0},
                                     "lidar": {"range_noise_m": 0.0}})

    async def main() -> tuple[object, SimRig]:
        clock = LoopClock(asyncio.get_running_loop())
        rig = SimRig.from_config(cfg, clock, World.flat(cfg))
        dev = hal.open_devices(cfg, clock, {"sim": factories(rig)})
        for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
            await d.start()
        await asyncio.sleep(0.05)
        await dev.gimbal.set_target(0.0, math.radians(20.0))  # a 77 ms slew, beam tilting down
        scan = await dev.lidar.scan()
        for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
            await d.stop()
        return scan, rig

    scan, rig = run(main(), virtual=True)
    t = step_times_s(scan.t_s)  # type: ignore[attr-defined]
    pitch = np.array([rig.servos.pitch.angle_at(float(v)) for v in t])
    assert pitch[-1] - pitch[0] > math.radians(3.0)  # the servo moved a lot within the scan
    # The scan reports the angle of its mean plane: mid-way between its first and last step's.
    assert scan.gimbal_pitch_rad == pytest.approx(0.5 * (pitch[0] + pitch[-1]), abs=1e-9)  # type: ignore[attr-defined]
    R, p = rig.sensor_poses_at(t, 0.0, pitch)
    truth, _ = simulate_scan(rig.world, R, p, np.random.default_rng(0), cfg.sim.lidar)
    ok = np.isfinite(truth)
    assert ok.sum() > 900
    assert np.max(np.abs(scan.ranges_m[ok] - truth[ok])) < 1e-6  # type: ignore[attr-defined]


def test_the_scip_emulators_scan_carries_the_bodys_motion_over_its_steps() -> None:
    # The SCIP source sends a scan at its stamp, before physics has passed its last step: it
    # carries the body on with its twist at the stamp. Against the poses physics gives once the
    # last step is past: within 0.5 mm and 0.01 deg while driving and turning at once.
    from marted.drivers.hokuyo.scan_source import STEP_COUNT, SimScanSource

    cfg = Config().with_updates(sim={"start": {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0},
                                     "lidar": {"range_noise_m": 0.0}})
    scan, rig, _ = _drive_and_scan(cfg)
    t_s = scan.t_s  # type: ignore[attr-defined]
    source = SimScanSource(rig)
    R, p = source._moving_sensor_poses(t_s)
    assert R.shape == (STEP_COUNT, 3, 3) and p.shape == (STEP_COUNT, 3)
    R_true, p_true = rig.sensor_poses_at(step_times_s(t_s), *rig.servos.angles_at(t_s))
    assert np.max(np.linalg.norm(p - p_true, axis=1)) < 5e-4
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    yaw_true = np.arctan2(R_true[:, 1, 0], R_true[:, 0, 0])
    assert np.max(np.abs(yaw - yaw_true)) < math.radians(0.01)
    assert yaw[-1] - yaw[0] > math.radians(0.5)  # it did turn over the scan
    record = source.scan_at(t_s)
    truth, _ = simulate_scan(rig.world, R_true, p_true, np.random.default_rng(0), cfg.sim.lidar)
    ok = np.isfinite(truth) & np.isfinite(record.ranges_m)
    assert ok.sum() > 900 and np.max(np.abs(record.ranges_m[ok] - truth[ok])) < 2e-3
