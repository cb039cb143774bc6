"""Fused AHRS with the forward-speed input: centripetal removal, its sign, bad speeds, odometry model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted import geometry
from marted.attitude import ahrs
from marted.attitude.drive_profile import generate
from marted.bench import attitude_campaign as campaign
from marted.config import Config, SimImuConfig
from marted.messages import ImuSample
from marted.sim.imu_model import ImuModel

DEG = math.pi / 180.0
FUSED = ahrs.AhrsParams(mode="fused")
DT_S = 0.016
V_M_S = 0.4
W_RAD_S = 0.4  # a 1 m radius arc: 16 mg of centripetal acceleration, 0.93 deg of apparent roll


def circle_drive(speed_scale: float | None, seed: int = 4, duration_s: float = 60.0,
                 cfg: SimImuConfig | None = None) -> float:
    """Worst roll error (rad) on a steady left circle over flat ground after a still start.

    The IMU is the simulator's model (reading = R^T (g_vec - a) / g0, noise and bias walk), so
    the compensation's sign is checked against that convention, not against itself.
    ``speed_scale`` multiplies the true speed given to the AHRS (None: no speed input).
    """
    model = ImuModel(SimImuConfig() if cfg is None else cfg, np.random.default_rng(seed))
    model.zero_gyro()
    # A 3 s zeroing window (the daemon's): mean gravity and the residual gyro bias.
    window = [model.sample(k * DT_S, np.eye(3), np.zeros(3), np.zeros(3)) for k in range(188)]
    state = ahrs.initial_state(FUSED, tuple(np.mean([w.accel_g for w in window], axis=0)),
                               tuple(np.mean([w.gyro_dps for w in window], axis=0)), 188, 3.0,
                               device_t_ms=window[-1].device_t_ms)
    worst = 0.0
    still_s = 2.0
    t0_s = 188 * DT_S
    for k in range(int((still_s + duration_s) / DT_S)):
        t = k * DT_S
        moving = t >= still_s
        yaw = W_RAD_S * (t - still_s) if moving else 0.0
        R = geometry.rot_z(yaw)
        omega = np.array([0.0, 0.0, W_RAD_S if moving else 0.0])
        # Centripetal acceleration toward the circle's centre (left of the heading).
        a = V_M_S * W_RAD_S * np.array([-math.sin(yaw), math.cos(yaw), 0.0]) if moving else np.zeros(3)
        s = model.sample(t0_s + t, R, omega, a)
        speed = None if speed_scale is None else (V_M_S * speed_scale if moving else 0.0)
        state = ahrs.update(state, s, FUSED, speed)
        if moving:
            worst = max(worst, abs(state.roll_pitch_yaw_rad[0]))
    return worst


def test_circle_reading_has_the_centripetal_term_of_a_positive_roll() -> None:
    """The premise: a left turn reads y = -v w / g0, like a roll of +0.93 deg would."""
    model = ImuModel(SimImuConfig(accel_noise_g=0.0), np.random.default_rng(0))
    s = model.sample(0.0, np.eye(3), np.array([0.0, 0.0, W_RAD_S]), np.array([0.0, V_M_S * W_RAD_S, 0.0]))
    assert s.accel_g[1] == pytest.approx(-V_M_S * W_RAD_S / 9.80665, rel=1e-9)
    roll, _ = ahrs.gravity_roll_pitch(s.accel_g)
    assert roll == pytest.approx(math.atan(V_M_S * W_RAD_S / 9.80665), rel=1e-6)


CLEAN = SimImuConfig(accel_noise_g=0.0, gyro_noise_dps=0.0, gyro_bias_dps=0.0, gyro_bias_walk_dps=0.0)


def test_speed_input_removes_the_centripetal_roll_and_the_wrong_sign_doubles_it() -> None:
    """Noise-free IMU: with the speed the arc leaves no roll error; with the sign flipped the
    apparent roll doubles to 1.87 deg and the filter, trusting it, follows."""
    without = circle_drive(None, cfg=CLEAN)
    with_speed = circle_drive(1.0, cfg=CLEAN)
    flipped = circle_drive(-1.0, cfg=CLEAN)
    assert without > 0.5 * DEG, without / DEG  # IMU only: the minute-long arc pulls the roll
    assert with_speed < 1e-6 * DEG, with_speed / DEG
    assert flipped > 1.5 * without and flipped > 1.5 * DEG, (flipped / DEG, without / DEG)


@pytest.mark.parametrize("seed", [4, 5])
def test_speed_input_on_the_noisy_1044(seed: int) -> None:
    """With noise and bias walk the floor is the gyro x/y bias error coning through the turn
    (b / w_z: 0.02 deg/s at 0.4 rad/s is 0.05 deg); a 5 % over-read adds under 0.05 deg."""
    without = circle_drive(None, seed)
    with_speed = circle_drive(1.0, seed)
    over_read = circle_drive(1.05, seed)  # odometry over-reading by 5 % slip
    flipped = circle_drive(-1.0, seed)
    assert without > 1.0 * DEG, without / DEG
    assert with_speed < 0.12 * DEG, with_speed / DEG
    assert over_read < 0.15 * DEG, over_read / DEG
    assert flipped > 1.4 * without, (flipped / DEG, without / DEG)


def test_speed_none_is_the_imu_only_filter_and_thesis_ignores_speed() -> None:
    profile = generate(2, 40.0, DT_S, 5.0)
    samples = campaign.simulate_samples(profile, Config(), 3)
    speeds = profile.speed_m_s
    a = b = ahrs.initial_state(FUSED, samples[0].accel_g, device_t_ms=samples[0].device_t_ms - 16.0)
    thesis = ahrs.AhrsParams(mode="thesis")
    ta = tb = ahrs.initial_state(thesis, samples[0].accel_g, device_t_ms=samples[0].device_t_ms - 16.0)
    differs = False
    for k, s in enumerate(samples):
        a, b = ahrs.update(a, s, FUSED), ahrs.update(b, s, FUSED, float(speeds[k]))
        differs = differs or a.r != b.r
        ta, tb = ahrs.update(ta, s, thesis), ahrs.update(tb, s, thesis, float(speeds[k]))
    assert differs  # the speed is used while driving...
    assert ta == tb  # ...but not by the thesis filter


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 25.0, -11.0])
def test_bad_speed_is_ignored_with_a_reason_and_the_sample_kept(bad: float) -> None:
    state = ahrs.initial_state(FUSED, (0.0, 0.0, -1.0), device_t_ms=0.0)
    turn = ImuSample(t_s=0.016, device_t_ms=16.0, accel_g=(0.0, -0.0163, -1.0), gyro_dps=(0.0, 0.0, 23.0))
    got = ahrs.update(state, turn, FUSED, bad)
    plain = ahrs.update(state, turn, FUSED)
    assert got.reason == (f"speed {bad!r} m/s is not finite or beyond +-10 m/s; sample used without it")
    assert got.samples == 1 and got.rejected == 0
    assert got.r == plain.r and all(math.isfinite(v) for v in got.r)
    # Through step() as well, and a clamped dt keeps both reasons.
    assert ahrs.step(state, turn, 0.016, FUSED, bad).reason == got.reason
    jumped = ImuSample(t_s=0.5, device_t_ms=500.0, accel_g=turn.accel_g, gyro_dps=turn.gyro_dps)
    reason = ahrs.update(state, jumped, FUSED, bad).reason
    assert reason.startswith("timestamp jumped 500 ms; dt clamped to 100 ms; speed ")


def test_odometry_speed_is_held_50_ms_and_over_reads_by_the_slip() -> None:
    profile = generate(1, 60.0, DT_S, 5.0)
    speed = campaign.odometry_speed(profile, np.random.default_rng(9))
    t, true = profile.t_s, profile.speed_m_s
    k_update = np.floor(t / 0.05 + 1e-9)
    changes = np.nonzero(np.diff(speed))[0] + 1
    # A new value only where a 50 ms update fell since the previous sample.
    assert np.all(k_update[changes] != k_update[changes - 1])
    at_update = np.interp(k_update * 0.05, t, true)
    moving = at_update > 0.05
    ratio = speed[moving] / at_update[moving]
    assert ratio.min() >= 1.0 and ratio.max() <= 1.05 and ratio.max() - ratio.min() > 0.04
    assert np.all(speed[~moving] <= 1.05 * at_update[~moving] + 1e-12)
    with pytest.raises(ValueError, match="need period_s > 0"):
        campaign.odometry_speed(profile, np.random.default_rng(9), period_s=0.0)
