"""AHRS step functions: thesis equations, fused corrections, bad input, external heading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted import geometry
from marted.attitude import ahrs
from marted.attitude import rotation as rot
from marted.bench import attitude_campaign as campaign
from marted.config import Config, SimImuConfig
from marted.messages import ImuSample
from marted.sim.imu_model import ImuModel

DEG = math.pi / 180.0
THESIS = ahrs.AhrsParams(mode="thesis")
FUSED = ahrs.AhrsParams(mode="fused")


def gravity_of(roll: float, pitch: float) -> tuple[float, float, float]:
    """What a still 1044 reads: R^T (0, 0, -1)."""
    r = rot.from_euler(roll, pitch, 0.7)
    return -r[6], -r[7], -r[8]


def sample(t_ms: float, accel: tuple[float, float, float] = (0.0, 0.0, -1.0),
           gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ImuSample:
    return ImuSample(t_s=t_ms / 1000.0, device_t_ms=t_ms, accel_g=accel, gyro_dps=gyro)


@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(3.0, 5.0), (-20.0, 10.0), (45.0, -30.0), (0.0, 0.0)])
def test_gravity_roll_pitch_exact_in_fused_and_eq14_15_in_thesis(roll_deg: float, pitch_deg: float) -> None:
    g = gravity_of(roll_deg * DEG, pitch_deg * DEG)
    roll, pitch = ahrs.gravity_roll_pitch(g, "fused")
    assert (roll, pitch) == pytest.approx((roll_deg * DEG, pitch_deg * DEG), abs=1e-12)
    # eqs. (14)-(15) with our signs: pitch = asin(X) exactly, roll = asin(-Y) drops cos(pitch).
    t_roll, t_pitch = ahrs.gravity_roll_pitch(g, "thesis")
    assert t_pitch == pytest.approx(pitch_deg * DEG, abs=1e-12)
    assert t_roll == pytest.approx(math.asin(math.cos(pitch_deg * DEG) * math.sin(roll_deg * DEG)), abs=1e-12)


def test_gravity_without_direction_is_an_error() -> None:
    with pytest.raises(ValueError, match="has no direction"):
        ahrs.gravity_roll_pitch((0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="has no direction"):
        ahrs.gravity_roll_pitch((math.nan, 0.0, -1.0))


def test_thesis_initial_dcm_is_eq19_transposed_and_eqs24_26_read_it_back() -> None:
    roll, pitch = 4.0 * DEG, -7.0 * DEG
    g = gravity_of(roll, pitch)
    state = ahrs.initial_state(THESIS, g)
    t_roll, t_pitch = ahrs.gravity_roll_pitch(g, "thesis")
    # eqs. (16)-(19) as printed: DCM = yRot * xRot * zRot (arena -> body).
    c, s = math.cos(t_pitch), math.sin(t_pitch)
    x_rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
    c, s = math.cos(t_roll), math.sin(t_roll)
    y_rot = np.array([[1, 0, 0], [0, c, s], [0, -s, c]])
    dcm = y_rot @ x_rot @ np.eye(3)
    assert np.allclose(np.array(state.r).reshape(3, 3), dcm.T, atol=1e-15)
    # eqs. (24)-(26) on the thesis DCM (1-based indices).
    theta = math.asin(-dcm[0, 2])
    psi = math.asin(dcm[1, 2] / math.cos(theta))
    got_roll, got_pitch, got_yaw = state.roll_pitch_yaw_rad
    assert (got_roll, got_pitch, got_yaw) == pytest.approx((psi, theta, 0.0), abs=1e-12)


def test_constant_rate_integrates_exactly() -> None:
    """Rodrigues per sample (eqs. 20-22) is exact for a fixed axis: 500 steps of a 30 deg/s turn."""
    params = THESIS
    state = ahrs.initial_state(params, (0.0, 0.0, -1.0), device_t_ms=0.0)
    rate = np.array([10.0, -20.0, 15.0])
    for k in range(1, 501):
        state = ahrs.update(state, sample(16.0 * k, gyro=tuple(rate)), params)  # type: ignore[arg-type]
    expected = np.radians(rate) * 8.0  # rad over 8 s
    from scipy.spatial.transform import Rotation

    assert np.allclose(np.array(state.r).reshape(3, 3), Rotation.from_rotvec(expected).as_matrix(), atol=1e-10)
    m = np.array(state.r).reshape(3, 3)
    assert np.abs(m @ m.T - np.eye(3)).max() < 1e-12
    assert state.samples == 500 and state.rejected == 0


@pytest.mark.parametrize("bad", [
    sample(16.0, accel=(math.nan, 0.0, -1.0)),
    sample(16.0, gyro=(0.0, math.inf, 0.0)),
    sample(16.0, gyro=(0.0, 0.0, 5000.0)),
    sample(16.0, accel=(0.0, 0.0, 0.0)),
    ImuSample(t_s=0.016, device_t_ms=math.nan, accel_g=(0.0, 0.0, -1.0), gyro_dps=(0.0, 0.0, 0.0)),
])
@pytest.mark.parametrize("params", [THESIS, FUSED])
def test_bad_samples_never_reach_the_state(bad: ImuSample, params: ahrs.AhrsParams) -> None:
    state = ahrs.initial_state(params, (0.0, 0.0, -1.0), device_t_ms=0.0)
    after = ahrs.update(state, bad, params)
    assert after.rejected == 1 and after.samples == 0
    assert after.reason and ("not finite" in after.reason or "beyond" in after.reason or "zero" in after.reason)
    assert after.r == state.r and after.bias_rad_s == state.bias_rad_s
    assert after.last_device_t_ms == 0.0
    # The same through step() with a dt: still rejected.
    assert ahrs.step(state, bad, 0.016, params).rejected == 1
    # The next good sample spans the gap: a 10 deg/s turn over 32 ms is 0.32 deg, nothing lost.
    good = ahrs.update(after, sample(32.0, gyro=(0.0, 0.0, 10.0)), params)
    assert all(math.isfinite(v) for v in good.r)
    assert good.roll_pitch_yaw_rad[2] == pytest.approx(0.32 * DEG, abs=1e-4 * DEG)


def test_timestamp_repeat_back_and_jump_are_clamped_with_reason() -> None:
    params = FUSED
    state = ahrs.initial_state(params, (0.0, 0.0, -1.0), device_t_ms=1000.0)
    s1 = ahrs.update(state, sample(1000.0, gyro=(0.0, 0.0, 100.0)), params)
    assert s1.reason == "timestamp repeats; dt clamped to 1 ms" and s1.clamped == 1
    assert s1.roll_pitch_yaw_rad[2] == pytest.approx(0.1 * DEG, abs=1e-6)
    s2 = ahrs.update(s1, sample(900.0), params)
    assert s2.reason == "timestamp went back 100 ms; dt clamped to 1 ms"
    s3 = ahrs.update(s2, sample(5900.0, gyro=(0.0, 0.0, 100.0)), params)
    assert s3.reason == "timestamp jumped 5000 ms; dt clamped to 100 ms"
    assert s3.roll_pitch_yaw_rad[2] == pytest.approx(10.1 * DEG, abs=1e-4)
    s4 = ahrs.update(s3, sample(5916.0), params)
    assert s4.reason == "" and s4.clamped == 3
    with pytest.raises(AssertionError):
        assert ahrs.step(s4, sample(5932.0), 5.0, params).rejected == 0
    assert "outside" in ahrs.step(s4, sample(5932.0), 5.0, params).reason


def test_fused_tracks_gyro_bias_while_still() -> None:
    """A still rover with a bias of 0.2 deg/s the zeroing did not catch: learnt in seconds."""
    cfg = SimImuConfig(gyro_bias_walk_dps=0.0)
    model = ImuModel(cfg, np.random.default_rng(5))
    model.true_bias_dps = np.array([0.15, -0.1, 0.12])
    R = np.array(rot.from_euler(2 * DEG, -3 * DEG, 0.0)).reshape(3, 3)
    params = FUSED
    state = ahrs.initial_state(params, gravity_of(2 * DEG, -3 * DEG), device_t_ms=-16.0)
    for k in range(int(20.0 / 0.016)):
        state = ahrs.update(state, model.sample(k * 0.016, R, np.zeros(3), np.zeros(3)), params)
    bias_dps = np.degrees(state.bias_rad_s)
    assert np.abs(bias_dps - model.true_bias_dps).max() < 0.02
    roll, pitch, _ = state.roll_pitch_yaw_rad
    assert abs(roll - 2 * DEG) < 0.02 * DEG and abs(pitch + 3 * DEG) < 0.02 * DEG
    assert ahrs.to_attitude(state, 20.0, params).still


def test_fused_rejects_a_hard_brake() -> None:
    """Rover braking at 0.8 m/s^2 (4.7 deg of apparent tilt) for 1 s while pitching, noise-free."""
    params = FUSED
    state = ahrs.initial_state(params, (0.0, 0.0, -1.0), device_t_ms=0.0)
    worst = 0.0
    for k in range(1, 400):
        t = 0.016 * k
        a_x = -0.8 if 2.0 <= t < 3.0 else 0.0
        # The body pitches gently (so it is never "still"); the gyro reports the mean rate.
        pitch = 2.0 * DEG * math.sin(2 * math.pi * t) / (2 * math.pi)
        prev = 2.0 * DEG * math.sin(2 * math.pi * (t - 0.016)) / (2 * math.pi)
        w = math.degrees((pitch - prev) / 0.016)
        r = rot.from_euler(0.0, pitch, 0.0)
        # Reading = R^T (g_vec - a) / g0 (marted.sim.imu_model).
        accel = rot.apply(rot.transpose(r), (-a_x / 9.80665, 0.0, -1.0))
        state = ahrs.update(state, sample(16.0 * k, accel=accel, gyro=(0.0, w, 0.0)), params)
        worst = max(worst, abs(state.roll_pitch_yaw_rad[1] - pitch))
    # Followed even 5 % of the way, the brake would leave 0.23 deg.
    assert worst < 0.05 * DEG


def test_correct_yaw_moves_heading_only_and_learns_the_z_bias() -> None:
    params = FUSED
    state = ahrs.initial_state(params, gravity_of(5 * DEG, -4 * DEG), device_t_ms=0.0)
    roll0, pitch0, _ = state.roll_pitch_yaw_rad
    # Drive a circle at 20 deg/s with a z-gyro bias of 0.2 deg/s that stillness never reveals.
    bias_z, rate_z = 0.2, 20.0
    true_yaw = 0.0
    for k in range(1, int(120.0 / 0.016)):
        true_yaw += rate_z * DEG * 0.016
        # A turn about the vertical: in the body that axis is -g (the accel reads the gravity direction).
        g = gravity_of(5 * DEG, -4 * DEG)
        gyro = (-rate_z * g[0], -rate_z * g[1], -rate_z * g[2] + bias_z)
        state = ahrs.update(state, sample(16.0 * k, accel=g, gyro=gyro), params)
        if k % 31 == 0:  # a LIDAR heading about every 0.5 s
            state = ahrs.correct_yaw(state, geometry.wrap_pi(true_yaw), 0.3)
    roll, pitch, yaw = state.roll_pitch_yaw_rad
    # Tilt about the body axes is not touched by heading corrections (the body turns under it,
    # so compare the tilt magnitude).
    assert math.hypot(roll, pitch) == pytest.approx(math.hypot(roll0, pitch0), abs=0.05 * DEG)
    assert abs(geometry.wrap_pi(yaw - true_yaw)) < 0.1 * DEG
    assert math.degrees(state.bias_rad_s[2]) == pytest.approx(bias_z, abs=0.01)


def test_correct_yaw_checks_its_inputs() -> None:
    state = ahrs.initial_state(FUSED, (0.0, 0.0, -1.0))
    with pytest.raises(ValueError, match=r"external yaw must be finite \(got nan\)"):
        ahrs.correct_yaw(state, math.nan, 0.5)
    with pytest.raises(ValueError, match=r"yaw weight must be in \[0, 1\] \(got 1.5\)"):
        ahrs.correct_yaw(state, 0.0, 1.5)
    same = ahrs.correct_yaw(state, 1.0, 0.0)
    assert same.r == rot.orthonormalize(state.r)


def test_thesis_mode_reproduces_the_drift_failure() -> None:
    """Still rover, 1044 noise model: thesis mode passes 1.07 deg within minutes, fused never."""
    config = Config()
    times = []
    for seed in range(4):
        profile = campaign.still_profile(150.0, 0.016, roll_rad=1 * DEG, pitch_rad=-2 * DEG)
        samples = campaign.simulate_samples(profile, config, seed)
        thesis = campaign.run_drive(seed, config, "thesis", profile=profile, samples=samples, with_sass=False)
        fused = campaign.run_drive(seed, config, "fused", profile=profile, samples=samples, with_sass=False)
        t = thesis.first_exceed_s(1.07 * DEG)
        assert t is not None and t < 150.0
        times.append(t)
        assert fused.first_exceed_s(0.05 * DEG) is None
        # The thesis filter's own sigma grows: the mission would stop to recalibrate.
        assert thesis.tilt_sigma_rad[-1] > 5 * thesis.tilt_sigma_rad[0]
    assert min(times) > 5.0  # not an immediate blow-up: drift


def test_a_slowly_starting_turn_is_not_learnt_as_bias() -> None:
    """Rest, then a turn whose rate rises smoothly from zero: the first small rates look like noise."""
    params = FUSED
    state = ahrs.initial_state(params, (0.0, 0.0, -1.0), window_samples=188, window_s=3.0, device_t_ms=0.0)
    k = 0
    rng = np.random.default_rng(8)
    for k in range(1, int(4.0 / 0.016)):
        state = ahrs.update(state, sample(16.0 * k, gyro=tuple(rng.normal(0.0, 0.095, 3))), params)  # type: ignore[arg-type]
    before = math.degrees(state.bias_rad_s[2])
    T = 4.0  # a 90 deg turn peaking at 45 deg/s, raised-cosine rate
    for j in range(1, int(T / 0.016)):
        rate = 90.0 / T * (1.0 - math.cos(2.0 * math.pi * j * 0.016 / T))
        noise = rng.normal(0.0, 0.095, 3)
        state = ahrs.update(state, sample(16.0 * (k + j), gyro=(noise[0], noise[1], rate + noise[2])), params)
    assert abs(math.degrees(state.bias_rad_s[2]) - before) < 0.005
    assert abs(math.degrees(state.bias_rad_s[2])) < 0.02
