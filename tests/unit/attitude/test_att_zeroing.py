"""Zeroing: stillness statistics and the calibration (pure)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from marted.attitude import rotation as rot
from marted.attitude import zeroing
from marted.config import AttitudeConfig, SimImuConfig
from marted.messages import ImuSample
from marted.sim.imu_model import ImuModel

DEG = math.pi / 180.0
CFG = AttitudeConfig()


def window(roll: float, pitch: float, seed: int = 0, turn_dps: float = 0.0, accel_m_s2: float = 0.0,
           n: int = 188) -> list[ImuSample]:
    model = ImuModel(SimImuConfig(), np.random.default_rng(seed))
    model.zero_gyro()
    R = np.array(rot.from_euler(roll, pitch, 0.4)).reshape(3, 3)
    out = []
    for k in range(n):
        t = 0.016 * k
        a = np.array([accel_m_s2 * math.sin(math.pi * t), 0.0, 0.0])
        out.append(model.sample(t, R, np.array([0.0, 0.0, math.radians(turn_dps) * math.sin(t)]), a))
    return out


def test_still_window_gives_roll_pitch_within_noise() -> None:
    cal = zeroing.calibrate(window(3 * DEG, 5 * DEG), CFG, 12.0, device_zeroed=True)
    assert math.degrees(cal.roll_rad) == pytest.approx(3.0, abs=0.01)
    assert math.degrees(cal.pitch_rad) == pytest.approx(5.0, abs=0.01)
    assert cal.gravity_norm_g == pytest.approx(1.0, abs=1e-4)
    assert cal.samples == 188 and cal.window_s == pytest.approx(187 * 0.016, abs=1e-9)
    assert cal.accel_max_dev_g < 0.002 and cal.gyro_max_dev_dps < 0.6


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"turn_dps": 3.0}, "gyro varies by up to"),
    ({"accel_m_s2": 0.3}, "accelerometer varies by up to"),
])
def test_moving_window_is_refused(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(zeroing.RoverMoving, match=message) as info:
        zeroing.calibrate(window(0.0, 0.0, **kwargs), CFG, 0.0, device_zeroed=True)
    assert str(info.value).startswith("rover is not still, refusing to zero: ")


def test_steady_turn_is_refused_by_the_gyro_mean() -> None:
    stats = zeroing.window_stats(window(0.0, 0.0))
    turning = zeroing.WindowStats(stats.samples, 0, stats.duration_s, stats.accel_mean_g, stats.accel_max_dev_g,
                                  (0.0, 0.0, 2.0), stats.gyro_max_dev_dps)
    assert "steady 2.000 deg/s" in zeroing.stillness_problem(turning, 0.6, 0.01)


def test_bad_samples_are_counted_and_too_few_is_an_error() -> None:
    samples = window(0.0, 0.0, n=40)
    nan = ImuSample(t_s=1.0, device_t_ms=1000.0, accel_g=(math.nan, 0.0, -1.0), gyro_dps=(0.0, 0.0, 0.0))
    stats = zeroing.window_stats([*samples, nan])
    assert stats.samples == 40 and stats.rejected == 1
    with pytest.raises(zeroing.ZeroingError, match=r"only 5 valid IMU samples in the window \(1 rejected\)"):
        zeroing.window_stats([*samples[:5], nan])


def test_rover_moving_survives_pickling_with_its_fields() -> None:
    err = zeroing.RoverMoving("gyro varies by up to 3.000 deg/s", attempts=4)
    back = pickle.loads(pickle.dumps(err))
    assert (back.reason, back.attempts, str(back)) == (err.reason, 4, str(err))
    assert str(err) == "rover is not still, refusing to zero: gyro varies by up to 3.000 deg/s (tried 4 times)"
