"""IMU model: noise statistics, bias as configured, Phidget signs, timestamps, zeroing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import SimImuConfig
from marted.sim.imu_model import G0_M_S2, ImuModel
from marted.sim.rover import rotation_zyx

I3 = np.eye(3)
ZERO = np.zeros(3)


def still_record(model: ImuModel, n: int, R: np.ndarray = I3, dt: float = 0.016):  # type: ignore[no-untyped-def]
    gyro, accel, bias, dev = [], [], [], []
    for k in range(n):
        s = model.sample(k * dt, R, ZERO, ZERO)
        gyro.append(s.gyro_dps)
        accel.append(s.accel_g)
        bias.append(model.true_bias_dps.copy())
        dev.append(s.device_t_ms)
    return np.array(gyro), np.array(accel), np.array(bias), np.array(dev)


def test_still_statistics_over_10000_samples() -> None:
    cfg = SimImuConfig()
    model = ImuModel(cfg, np.random.default_rng(11))
    model.zero_gyro()
    gyro, accel, bias, dev = still_record(model, 10_000)
    # White noise from first differences: the slow bias walk cancels, the noise adds twice.
    sigma_gyro = np.diff(gyro, axis=0).std(axis=0) / math.sqrt(2)
    assert np.all(np.abs(sigma_gyro / cfg.gyro_noise_dps - 1) < 0.10), sigma_gyro
    # Around the true bias the gyro is unbiased.
    err = gyro - bias
    assert np.all(np.abs(err.mean(axis=0)) < 4 * cfg.gyro_noise_dps / math.sqrt(10_000))
    assert np.all(np.abs(err.std(axis=0) / cfg.gyro_noise_dps - 1) < 0.10)
    # The bias wandered like a random walk of the configured class (0.0042 deg/s in 1 s).
    steps = np.diff(bias, axis=0)
    assert np.all(np.abs(steps.std(axis=0) / (cfg.gyro_bias_walk_dps * math.sqrt(0.016)) - 1) < 0.10)
    # Accelerometer: flat at rest reads (0, 0, -1) g with 280 micro-g noise.
    assert accel.mean(axis=0) == pytest.approx([0.0, 0.0, -1.0], abs=4 * cfg.accel_noise_g / 100)
    assert np.all(np.abs(accel.std(axis=0) / cfg.accel_noise_g - 1) < 0.10)
    # Device timestamps in ms, every 16 ms.
    assert np.all(np.diff(dev) == pytest.approx(16.0))


def test_turn_on_bias_and_zeroing_residual_as_configured() -> None:
    cfg = SimImuConfig(gyro_unzeroed_bias_dps=0.3, gyro_bias_dps=0.05)
    before, after = [], []
    for seed in range(400):
        m = ImuModel(cfg, np.random.default_rng(seed))
        before.append(m.true_bias_dps.copy())
        m.zero_gyro()
        after.append(m.true_bias_dps.copy())
    # 1200 draws: the sample sigma is within about 6 % at 3 sigma.
    assert np.std(before) == pytest.approx(0.3, rel=0.08)
    assert np.std(after) == pytest.approx(0.05, rel=0.08)
    assert abs(np.mean(after)) < 4 * 0.05 / math.sqrt(1200)


def test_bias_random_walk_grows_with_the_square_root_of_time() -> None:
    cfg = SimImuConfig(gyro_bias_dps=0.0)
    changes = []
    for seed in range(300):
        m = ImuModel(cfg, np.random.default_rng(seed))
        m.zero_gyro()
        b0 = m.true_bias_dps.copy()
        for k in range(101):  # 100 s in 1 s steps
            m.sample(float(k), I3, ZERO, ZERO)
        changes.append(m.true_bias_dps - b0)
    assert np.std(changes) == pytest.approx(cfg.gyro_bias_walk_dps * 10.0, rel=0.08)


def test_signs_on_a_slope_with_rates_and_acceleration() -> None:
    cfg = SimImuConfig(gyro_noise_dps=0.0, gyro_bias_dps=0.0, gyro_bias_walk_dps=0.0, accel_noise_g=0.0,
                       gyro_unzeroed_bias_dps=0.0)
    m = ImuModel(cfg, np.random.default_rng(0))
    R = rotation_zyx(math.radians(3.0), math.radians(5.0), 1.0)
    s = m.sample(0.0, R, np.array([0.01, -0.02, 0.5]), ZERO)
    # At rest the reading is the gravity direction in the body frame.
    assert s.accel_g == pytest.approx(tuple(R.T @ np.array([0.0, 0.0, -1.0])), abs=1e-12)
    assert s.gyro_dps == pytest.approx(tuple(np.degrees([0.01, -0.02, 0.5])), abs=1e-12)
    # Pitch (nose down, our convention) moves gravity toward +x: accel x = +sin(pitch) cos(roll)... of g.
    assert s.accel_g[0] == pytest.approx(math.sin(math.radians(5.0)), abs=1e-12)
    # Accelerating forward on flat ground reads x = -a / g0 (module docstring).
    s = m.sample(0.016, I3, ZERO, np.array([1.0, 0.0, 0.0]))
    assert s.accel_g == pytest.approx((-1.0 / G0_M_S2, 0.0, -1.0), abs=1e-12)
    # Saturation at the device ranges.
    s = m.sample(0.032, I3, np.radians([1000.0, 0.0, -1000.0]), np.array([0.0, 0.0, 40.0]))
    assert s.gyro_dps[0] == 400.0 and s.gyro_dps[2] == -300.0 and s.accel_g[2] == -2.0


def test_zeroing_while_turning_takes_the_rate_for_bias() -> None:
    cfg = SimImuConfig(gyro_noise_dps=0.0, gyro_bias_dps=0.0, gyro_bias_walk_dps=0.0)
    m = ImuModel(cfg, np.random.default_rng(0))
    m.sample(0.0, I3, np.radians([0.0, 0.0, 10.0]), ZERO)
    m.zero_gyro()
    assert m.true_bias_dps == pytest.approx([0.0, 0.0, -10.0])
    s = m.sample(0.016, I3, np.radians([0.0, 0.0, 10.0]), ZERO)
    assert s.gyro_dps[2] == pytest.approx(0.0, abs=1e-12)


def test_startup_drift_fades_after_its_window() -> None:
    on = SimImuConfig(startup_drift=True, startup_drift_dps=0.05, startup_drift_s=120.0)
    m = ImuModel(on, np.random.default_rng(4))
    m.sample(10.0, I3, ZERO, ZERO)
    m.zero_gyro()  # zeroed at 10 s
    inside = np.array([m.startup_drift_dps(t) for t in np.linspace(10.0, 129.0, 200)])
    assert np.abs(inside).max() > 0.01  # sigma 0.05 deg/s per axis
    assert np.any((inside.max(axis=0) > 0) & (inside.min(axis=0) < 0))  # an axis changes direction
    assert np.all(m.startup_drift_dps(130.0 - 1e-6) == pytest.approx(0.0, abs=1e-7))
    assert np.all(m.startup_drift_dps(131.0) == 0.0)
    off = ImuModel(SimImuConfig(), np.random.default_rng(4))
    assert np.all(off.startup_drift_dps(40.0) == 0.0)


def test_timestamps_deterministic_and_bad_times() -> None:
    a = ImuModel(SimImuConfig(), np.random.default_rng(9), device_epoch_s=2.0)
    b = ImuModel(SimImuConfig(), np.random.default_rng(9), device_epoch_s=2.0)
    sa, sb = a.sample(2.5, I3, ZERO, ZERO), b.sample(2.5, I3, ZERO, ZERO)
    assert sa == sb and sa.device_t_ms == 500.0 and sa.t_s == 2.5
    with pytest.raises(ValueError, match="finite and increasing"):
        a.sample(2.0, I3, ZERO, ZERO)
    with pytest.raises(ValueError, match="finite and increasing"):
        a.sample(math.nan, I3, ZERO, ZERO)
    a.power_cycle(10.0)
    assert a.sample(10.016, I3, ZERO, ZERO).device_t_ms == pytest.approx(16.0)
