"""The Sim* backends on the virtual-time loop: timing, no dropped samples, gimbal angles, deadman, faults."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest

from marted import hal
from marted.clock import LoopClock, run
from marted.config import Config, ConfigError
from marted.errors import DeviceDetached, DeviceError, DeviceTimeout
from marted.messages import DriveCommand, RangeCode
from marted.sim.backends import SimDrive, SimGimbal, SimImu, SimLidar, factories
from marted.sim.rig import SimRig, start_pose
from marted.sim.world import World

START = {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0}


def config(**sim: Any) -> Config:
    return Config().with_updates(sim={"start": START, **sim})


async def devices(cfg: Config, world: World | None = None) -> hal.Devices:
    clock = LoopClock(asyncio.get_running_loop())
    rig = SimRig.from_config(cfg, clock, world if world is not None else World.flat(cfg))
    dev = hal.open_devices(cfg, clock, {"sim": factories(rig)})
    for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
        await d.start()
    return dev


async def stop(dev: hal.Devices) -> None:
    for d in (dev.imu, dev.gimbal, dev.lidar, dev.drive):
        await d.stop()


def test_open_devices_gives_sim_backends_that_follow_the_protocols() -> None:
    async def main() -> None:
        dev = hal.open_devices(config(), LoopClock(asyncio.get_running_loop()))
        assert isinstance(dev.imu, SimImu) and isinstance(dev.imu, hal.Imu)
        assert isinstance(dev.gimbal, SimGimbal) and isinstance(dev.gimbal, hal.Gimbal)
        assert isinstance(dev.lidar, SimLidar) and isinstance(dev.lidar, hal.Lidar)
        assert isinstance(dev.drive, SimDrive) and isinstance(dev.drive, hal.Drive)
        assert dev.imu.rig is dev.lidar.rig is dev.gimbal.rig is dev.drive.rig
        with pytest.raises(DeviceError, match="before start"):
            await dev.imu.read()
        with pytest.raises(DeviceError, match="before start"):
            await dev.drive.send(DriveCommand(0.0, 0.1, 0.1))

    run(main(), virtual=True)


def test_imu_every_16_ms_with_device_timestamps_none_dropped_for_a_slow_reader() -> None:
    async def main() -> list[Any]:
        dev = await devices(config())
        out = []
        for k in range(1500):
            out.append(await dev.imu.read())
            if k % 100 == 50:
                await asyncio.sleep(0.3)  # a reader busy elsewhere for 300 ms
        await stop(dev)
        return out

    samples = run(main(), virtual=True)
    t = np.array([s.t_s for s in samples])
    dev_ms = np.array([s.device_t_ms for s in samples])
    assert np.allclose(np.diff(t), 0.016, atol=1e-9)
    assert np.allclose(np.diff(dev_ms), 16.0, atol=1e-6)
    assert t[0] == 0.0 and len(samples) == 1500
    acc = np.array([s.accel_g for s in samples])
    assert acc[:, 2].mean() == pytest.approx(-1.0, abs=1e-4)  # still and flat


def test_lidar_on_the_wall_clock_scans_beside_the_loop_at_25_ms() -> None:
    # Real time: the ray cast runs in the executor while the loop stays free for other tasks.
    cfg = config()
    ticks: list[float] = []

    async def main() -> list[Any]:
        dev = await devices(cfg)

        async def ticker() -> None:
            while True:
                ticks.append(asyncio.get_running_loop().time())
                await asyncio.sleep(0.002)

        task = asyncio.create_task(ticker())
        try:
            scans = [await dev.lidar.scan() for _ in range(8)]
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await stop(dev)
        return scans

    scans = run(main(), virtual=False)
    steps = np.diff([s.t_s for s in scans])
    assert np.all(np.isclose(steps % 0.025, 0.0, atol=1e-9) | np.isclose(steps % 0.025, 0.025, atol=1e-9))
    assert np.all(steps > 0)
    assert all(s.ranges_m.shape == (1081,) and np.isfinite(s.ranges_m).any() for s in scans)
    assert len(ticks) >= 40  # the loop ran other work all along (about 100 ticks in 0.2 s)


def test_lidar_scans_every_25_ms_with_gimbal_angles_at_their_timestamps() -> None:
    cfg = config()

    async def main() -> tuple[list[Any], Any]:
        dev = await devices(cfg)
        await dev.gimbal.set_target(0.0, math.radians(20.0))  # positive pitch tilts the beam down
        scans = [await dev.lidar.scan() for _ in range(20)]
        truth = dev.imu.rig.truth()
        await stop(dev)
        return scans, truth

    scans, truth = run(main(), virtual=True)
    t = np.array([s.t_s for s in scans])
    assert np.allclose(np.diff(t), 0.025, atol=1e-9)
    d = np.diff([s.device_t_ms for s in scans]) % (1 << 24)
    assert np.all(d == 25)
    rate = math.radians(cfg.gimbal.rate_dps)
    for s in scans:
        assert s.ranges_m.shape == (1081,) and s.codes.dtype == np.uint8
        # The scan's mean plane: the servo ramp's angle half-way from step 0 to step 1080.
        end_s = s.t_s + 1080 * 0.025 / 1440
        ramp = [min(math.radians(20.0), rate * t) for t in (s.t_s, end_s)]
        assert s.gimbal_pitch_rad == pytest.approx(0.5 * (ramp[0] + ramp[1]), abs=1e-9)
    # Level scan (t = 0) straight ahead sees the far wall at its distance within the noise.
    first = scans[0]
    front = first.ranges_m[540 - 20:540 + 21]
    expected = cfg.arena.length_m - truth.x_m - cfg.rover.lidar_forward_m
    assert np.all(first.codes[520:561] == RangeCode.VALID)
    assert np.mean(front * np.cos(first.angles_rad[520:561])) == pytest.approx(expected, abs=0.006)
    # Pitched down 20 deg the front beam hits the flat floor at h / tan(20 deg).
    last = scans[-1]
    assert last.ranges_m[540] == pytest.approx(cfg.rover.lidar_height_m / math.sin(math.radians(20.0)), abs=0.04)


def test_drive_moves_the_rover_and_the_deadman_stops_it() -> None:
    cfg = config(drive={"slip": 0.0})

    async def main() -> tuple[Any, Any, Any, Any]:
        dev = await devices(cfg)
        clock = dev.imu.rig.clock
        for _ in range(40):  # 2 s at 0.3 m/s, commands every 50 ms
            await dev.drive.send(DriveCommand(clock.now_s(), 0.3, 0.3))
            await asyncio.sleep(0.05)
        moving = dev.drive.odometry()
        await asyncio.sleep(0.2)
        still_moving = dev.imu.rig.truth()
        await asyncio.sleep(0.3)
        stopped = dev.imu.rig.truth()
        odo = dev.drive.odometry()
        await stop(dev)
        return moving, still_moving, stopped, odo

    moving, still_moving, stopped, odo = run(main(), virtual=True)
    assert moving.left_m_s == pytest.approx(0.3) and moving.left_m > 0.5
    assert still_moving.v_m_s == pytest.approx(0.3)  # 200 ms after the last command: not yet
    assert stopped.v_m_s == 0.0 and stopped.left_m_s == 0.0  # 500 ms after: stopped
    assert odo.faults == ("deadman",)
    assert stopped.x_m - START["x_m"] == pytest.approx(odo.left_m, abs=1e-9)  # no slip configured


def test_imu_detach_and_reattach() -> None:
    cfg = config(faults={"imu_detach_at_s": 1.0, "imu_reattach_after_s": 0.5})

    async def main() -> tuple[list[Any], list[str], Any]:
        dev = await devices(cfg)
        before, errors = [], []
        while True:
            try:
                before.append(await dev.imu.read())
            except DeviceDetached as err:
                errors.append(str(err))
                break
        clock = dev.imu.rig.clock
        while True:
            try:
                after = await dev.imu.read()
                break
            except DeviceDetached as err:
                errors.append(f"{clock.now_s():.3f} {err}")
        await stop(dev)
        return before, errors, after

    before, errors, after = run(main(), virtual=True)
    assert before[-1].t_s == pytest.approx(0.992)  # every sample before the detach was delivered
    assert errors[0] == "sim imu: detached at 1.000 s"
    assert all("still detached" in e for e in errors[1:]) and len(errors) >= 2
    assert after.t_s == pytest.approx(1.504)  # first sample time after re-attach
    assert after.device_t_ms == pytest.approx(4.0)  # the device restarted its clock at 1.5 s


def test_lidar_disconnect_times_out_then_resumes() -> None:
    cfg = config(faults={"lidar_disconnect_at_s": 0.5, "lidar_reconnect_after_s": 1.2})

    async def main() -> tuple[list[Any], list[type], Any]:
        dev = await devices(cfg)
        scans, errors = [], []
        while True:
            try:
                s = await dev.lidar.scan()
            except (DeviceDetached, DeviceTimeout) as err:
                errors.append(type(err))
                continue
            if s.t_s > 0.5 and errors:
                break
            scans.append(s)
        await stop(dev)
        return scans, errors, s

    scans, errors, resumed = run(main(), virtual=True)
    assert scans[-1].t_s == pytest.approx(0.475)
    assert errors == [DeviceDetached, DeviceTimeout, DeviceTimeout]  # 500 ms silence timeout each
    assert resumed.t_s == pytest.approx(1.7)


def test_can_silence_freezes_odometry_and_the_deadman_stops_the_wheels() -> None:
    cfg = config(faults={"can_silence_at_s": 1.0, "can_silence_for_s": 1.0}, drive={"slip": 0.0})

    async def main() -> list[Any]:
        dev = await devices(cfg)
        clock = dev.imu.rig.clock
        log = []
        for _ in range(60):  # 3 s of commands at 20 Hz, some lost in the silence
            await dev.drive.send(DriveCommand(clock.now_s(), 0.2, 0.2))
            log.append((clock.now_s(), dev.drive.odometry(), dev.imu.rig.truth()))
            await asyncio.sleep(0.05)
        await stop(dev)
        return log

    log = run(main(), virtual=True)
    silent = [(t, o, s) for t, o, s in log if 1.0 <= t < 2.0]
    assert len({o.t_s for _, o, _ in silent}) == 1  # frozen at the last frame before the silence
    assert silent[0][1].t_s == pytest.approx(1.0)  # the frame sent just before the silence began
    assert silent[0][1].left_m_s == pytest.approx(0.2)
    stopped = [s for t, _, s in silent if t >= 1.0 + 0.25 + 0.2 / cfg.sim.drive.brake_decel_m_s2 + 0.01]
    assert stopped and all(s.v_m_s == 0.0 for s in stopped)
    last_t, last_odo, last_truth = log[-1]
    assert last_odo.t_s == pytest.approx(last_t, abs=0.004) and last_truth.v_m_s == pytest.approx(0.2)


def test_park_waits_for_the_servos_and_bad_targets_raise() -> None:
    async def main() -> tuple[Any, float]:
        dev = await devices(config())
        await dev.gimbal.set_target(math.radians(20.0), math.radians(-10.0))
        await asyncio.sleep(0.5)
        t0 = dev.imu.rig.clock.now_s()
        await dev.gimbal.park()
        waited = dev.imu.rig.clock.now_s() - t0
        with pytest.raises(ValueError, match="finite"):
            await dev.gimbal.set_target(math.nan, 0.0)
        st = dev.gimbal.state()
        await stop(dev)
        return st, waited

    st, waited = run(main(), virtual=True)
    assert st.roll_rad == 0.0 and st.pitch_rad == 0.0
    assert waited == pytest.approx(20.0 / Config().gimbal.rate_dps, abs=1e-6)


def test_zero_gyro_takes_its_time_and_leaves_the_residual() -> None:
    cfg = config(imu={"gyro_unzeroed_bias_dps": 1.0, "gyro_bias_dps": 0.01})

    async def main() -> tuple[float, Any]:
        dev = await devices(cfg)
        t0 = dev.imu.rig.clock.now_s()
        await dev.imu.zero_gyro()
        waited = dev.imu.rig.clock.now_s() - t0
        bias = dev.imu.rig.imu_model.true_bias_dps.copy()
        await stop(dev)
        return waited, bias

    waited, bias = run(main(), virtual=True)
    assert waited == pytest.approx(cfg.sim.imu.zero_duration_ms / 1000)
    assert np.all(np.abs(bias) < 0.06)


def test_same_seed_same_run_and_start_pose_rules() -> None:
    cfg = Config().with_updates(sim={"seed": 3})

    async def main() -> tuple[Any, Any, Any]:
        dev = await devices(cfg)
        clock = dev.imu.rig.clock
        for _ in range(20):
            await dev.drive.send(DriveCommand(clock.now_s(), 0.3, 0.25))
            await asyncio.sleep(0.05)
        s = await dev.imu.read()
        scan = await dev.lidar.scan()
        truth = dev.imu.rig.truth()
        await stop(dev)
        return s, scan.ranges_m, truth

    a, b = run(main(), virtual=True), run(main(), virtual=True)
    assert a[0] == b[0] and a[2] == b[2]
    assert np.array_equal(a[1], b[1], equal_nan=True)
    # Random start: inside the starting zone, a cardinal heading, room to turn in place (the
    # half-diagonal of the footprint) plus the margin from every wall and the zone's end.
    rng = np.random.default_rng(0)
    turn_r = 0.5 * math.hypot(cfg.rover.length_m, cfg.rover.width_m)
    margin = cfg.sim.start.margin_m
    for _ in range(200):
        x, y, yaw = start_pose(cfg, rng)
        assert math.remainder(yaw, math.pi / 2) == pytest.approx(0.0, abs=1e-12)
        assert turn_r + margin - 1e-9 <= x <= cfg.arena.start_zone_end_m - turn_r - margin + 1e-9
        assert turn_r + margin - 1e-9 <= y <= cfg.arena.width_m - turn_r - margin + 1e-9
    with pytest.raises(ConfigError, match=r"sim.start.x_m: the footprint must lie inside the arena"):
        start_pose(Config().with_updates(sim={"start": {"x_m": 0.2, "yaw_deg": 0.0}}), rng)


def test_gyro_samples_integrate_to_the_true_attitude_on_rough_terrain() -> None:
    quiet = {"gyro_noise_dps": 0.0, "gyro_bias_dps": 0.0, "gyro_unzeroed_bias_dps": 0.0,
             "gyro_bias_walk_dps": 0.0, "accel_noise_g": 0.0}
    cfg = Config().with_updates(sim={"seed": 2, "imu": quiet, "start": {"x_m": 1.0, "y_m": 1.9, "yaw_deg": 0.0}})

    async def main() -> tuple[list[Any], list[Any]]:
        dev = await devices(cfg, World.generate(cfg, 2))
        clock = dev.imu.rig.clock
        samples, truths = [], []

        async def steer() -> None:
            for k in range(80):
                await dev.drive.send(DriveCommand(clock.now_s(), 0.3, 0.3 - 0.1 * math.sin(k / 10)))
                await asyncio.sleep(0.05)

        async def read() -> None:
            for _ in range(250):
                samples.append(await dev.imu.read())
                truths.append(dev.imu.rig.rover.state)

        await asyncio.gather(steer(), read())
        await stop(dev)
        return samples, truths

    samples, truths = run(main(), virtual=True)
    from marted.sim.rover import rotation_zyx

    first = truths[0]
    R = rotation_zyx(first.roll_rad, first.pitch_rad, first.yaw_rad)
    for s in samples[1:]:
        w = np.radians(s.gyro_dps) * 0.016  # eq. (20)-(22): one Rodrigues step per sample
        a = float(np.linalg.norm(w))
        B = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = R @ (np.eye(3) + (math.sin(a) / a if a else 1.0) * B + ((1 - math.cos(a)) / a**2 if a else 0.5) * B @ B)
    last = truths[-1]
    assert np.abs(R - rotation_zyx(last.roll_rad, last.pitch_rad, last.yaw_rad)).max() < 1e-9
    assert abs(last.yaw_rad - first.yaw_rad) > 0.02 and abs(last.pitch_rad - first.pitch_rad) > 1e-4


def test_collisions_are_recorded_by_the_rig() -> None:
    cfg = config(start={"x_m": 6.5, "y_m": 1.89, "yaw_deg": 0.0})

    async def main() -> list[Any]:
        dev = await devices(cfg)
        clock = dev.imu.rig.clock
        for _ in range(40):
            await dev.drive.send(DriveCommand(clock.now_s(), 0.3, 0.3))
            await asyncio.sleep(0.05)
        await stop(dev)
        return dev.imu.rig.collisions

    events = run(main(), virtual=True)
    assert [(e.kind, e.detail) for e in events] == [("wall", "wall:far")]
    # The front bumper (length/2 ahead of the body origin) reaches the far wall at 0.3 m/s.
    gap_m = cfg.arena.length_m - 6.5 - cfg.rover.length_m / 2
    assert gap_m / 0.3 < events[0].t_s < gap_m / 0.3 + 0.5


def test_stop_while_a_reader_waits_ends_the_read() -> None:
    async def main() -> list[Any]:
        dev = await devices(config())
        got = [await dev.imu.read()]
        reader = asyncio.ensure_future(dev.imu.read())
        await asyncio.sleep(0)  # the reader now sleeps until the next sample time
        await dev.imu.stop()
        try:
            got.append(await reader)
        except DeviceError as err:
            got.append(str(err))
        await stop(dev)
        return got

    got = run(main(), virtual=True)
    assert got[0].t_s == 0.0
    assert got[1] == "sim imu: stopped while reading"
