"""The Phidget22 drivers against real devices: ``pytest tests/hil --hil --hil-imu SERIAL --hil-servo SERIAL``.

The IMU must lie still and flat; the servos move the LIDAR mount by +-10 deg (keep it clear).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator

import numpy as np
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.phidget.imu import PhidgetImu
from marted.drivers.phidget.servo import PhidgetGimbal
from marted.hal import Gimbal, Imu

pytestmark = pytest.mark.hil


def _serial(request: pytest.FixtureRequest, option: str) -> int:
    text = str(request.config.getoption(option))
    try:
        return int(text)
    except ValueError:
        pytest.fail(f"{option} needs a serial number or -1 (got {text!r})")


@pytest.fixture
async def imu(request: pytest.FixtureRequest) -> AsyncIterator[PhidgetImu]:
    config = Config().with_updates(imu={"serial_number": _serial(request, "--hil-imu"), "data_interval_ms": 16})
    device = PhidgetImu(config, LoopClock(asyncio.get_running_loop()))
    await device.start()
    try:
        yield device
    finally:
        await device.stop()


@pytest.fixture
async def gimbal(request: pytest.FixtureRequest) -> AsyncIterator[PhidgetGimbal]:
    config = Config().with_updates(gimbal={"serial_number": _serial(request, "--hil-servo")})
    device = PhidgetGimbal(config, LoopClock(asyncio.get_running_loop()))
    await device.start()
    try:
        yield device
    finally:
        await device.stop()


async def test_hil_imu_samples_at_the_data_interval(imu: PhidgetImu) -> None:
    assert isinstance(imu, Imu)
    samples = [await imu.read() for _ in range(250)]  # 4 s
    device_ms = np.array([s.device_t_ms for s in samples])
    steps = np.diff(device_ms)
    assert np.allclose(steps, imu.data_interval_ms, atol=0.5), "device timestamps not at the data interval"
    host = np.array([s.t_s for s in samples])
    assert np.all(np.diff(host) >= 0.0)
    assert abs((host[-1] - host[0]) - (device_ms[-1] - device_ms[0]) / 1000.0) < 0.01
    stats = imu.stats()
    assert stats.packets_lost == 0 and stats.invalid == 0


async def test_hil_imu_at_rest_reads_gravity_and_no_rotation(imu: PhidgetImu) -> None:
    await imu.zero_gyro()
    samples = [await imu.read() for _ in range(125)]
    accel = np.array([s.accel_g for s in samples])
    gyro = np.array([s.gyro_dps for s in samples])
    assert np.linalg.norm(accel.mean(axis=0)) == pytest.approx(1.0, abs=0.03)
    assert accel.mean(axis=0)[2] < -0.95, "flat and still, the 1044 reads about (0, 0, -1) g"
    assert np.all(np.abs(gyro.mean(axis=0)) < 0.1), "gyro not near zero after zeroGyro: was it still?"
    assert np.all(gyro.std(axis=0) < 0.3)


async def test_hil_gimbal_moves_and_parks(gimbal: PhidgetGimbal) -> None:
    assert isinstance(gimbal, Gimbal)
    for roll_deg, pitch_deg in ((10.0, 0.0), (0.0, -10.0), (-10.0, 10.0)):
        await gimbal.set_target(math.radians(roll_deg), math.radians(pitch_deg))
        await asyncio.sleep(0.5)
        s = gimbal.state()
        assert math.degrees(s.roll_rad) == pytest.approx(roll_deg, abs=0.01)
        assert math.degrees(s.pitch_rad) == pytest.approx(pitch_deg, abs=0.01)
    await gimbal.park()
    s = gimbal.state()
    assert (s.roll_rad, s.pitch_rad) == (0.0, 0.0)
    assert gimbal.failures == 0
