"""SASS: exact two-axis inverse kinematics, clamping, rate limit, residual tilt."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from marted.attitude import sass
from marted.config import Config

DEG = math.pi / 180.0


def sensor_z_arena(roll: float, pitch: float, yaw: float, g_roll: float, g_pitch: float) -> np.ndarray:
    """Independent composition: R_b = Rz Ry Rx, R_sensor_in_body = Rx(g_roll) Ry(g_pitch)."""
    body = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    mount = Rotation.from_euler("XY", [g_roll, g_pitch])  # extrinsic-free: intrinsic X then Y
    out: np.ndarray = (body * mount).apply([0.0, 0.0, 1.0])
    return out


def wanted_arena(yaw: float, ro: float, po: float) -> np.ndarray:
    out: np.ndarray = Rotation.from_euler("ZXY", [yaw, ro, po]).apply([0.0, 0.0, 1.0])
    return out


def angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b)))


def test_solution_is_exact_over_random_attitudes_and_offsets() -> None:
    rng = np.random.default_rng(4)
    for _ in range(300):
        roll, pitch, yaw = rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-math.pi, math.pi)
        ro, po = rng.uniform(-0.3, 0.3), rng.uniform(-0.45, 0.1)
        g_roll, g_pitch = sass.solve(roll, pitch, ro, po)
        got = sensor_z_arena(roll, pitch, yaw, g_roll, g_pitch)
        assert angle(got, wanted_arena(yaw, ro, po)) < 1e-12
        assert sass.residual_tilt(roll, pitch, g_roll, g_pitch, ro, po) < 1e-12


def test_negation_is_only_an_approximation_once_a_roll_offset_is_added() -> None:
    roll = pitch = 10 * DEG
    ro = 10 * DEG
    naive = sass.residual_tilt(roll, pitch, ro - roll, -pitch, ro, 0.0)
    assert naive == pytest.approx(0.214 * DEG, abs=0.005 * DEG)
    exact = sass.residual_tilt(roll, pitch, *sass.solve(roll, pitch, ro, 0.0), ro, 0.0)
    assert exact < 1e-12
    # Flat rover: the gimbal angles are the offsets themselves.
    assert sass.solve(0.0, 0.0, 0.1, -0.3) == pytest.approx((0.1, -0.3), abs=1e-12)


def test_travel_clamp_reports_the_tilt_left() -> None:
    params = sass.SassParams(travel_rad=10 * DEG, lead_s=0.0)
    cmd = sass.command(0.0, 15 * DEG, 0.0, (0.0, 0.0, 0.0), params)
    assert cmd.clamped and cmd.roll_rad == pytest.approx(-10 * DEG)
    assert cmd.ideal_roll_rad == pytest.approx(-15 * DEG)
    assert math.degrees(cmd.residual_tilt_rad) == pytest.approx(5.0, abs=1e-9)
    got = sensor_z_arena(15 * DEG, 0.0, 0.3, cmd.roll_rad, cmd.pitch_rad)
    assert angle(got, np.array([0.0, 0.0, 1.0])) == pytest.approx(cmd.residual_tilt_rad, abs=1e-12)


def test_rate_limit_moves_at_most_the_servo_rate() -> None:
    params = sass.SassParams(rate_rad_s=260 * DEG, lead_s=0.0)
    limiter = sass.GimbalRateLimiter(params)
    first = limiter.update(0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
    assert not first.rate_limited
    limiter.set_offsets(0.0, -25 * DEG)  # start of a sweep: a 25 deg jump
    second = limiter.update(0.05, 0.0, 0.0, (0.0, 0.0, 0.0))
    assert second.rate_limited and second.pitch_rad == pytest.approx(-13 * DEG)
    third = limiter.update(0.10, 0.0, 0.0, (0.0, 0.0, 0.0))
    assert not third.rate_limited and third.pitch_rad == pytest.approx(-25 * DEG)
    assert third.residual_tilt_rad < 1e-12


def test_lead_predicts_the_attitude_at_constant_rate() -> None:
    params = sass.SassParams(lead_s=0.05)
    rate = (0.2, -0.1, 0.0)
    cmd = sass.command(0.0, 0.02, 0.03, rate, params)
    later = sass.solve(0.02 + 0.2 * 0.05, 0.03 - 0.1 * 0.05)
    assert (cmd.ideal_roll_rad, cmd.ideal_pitch_rad) == pytest.approx(later, abs=1e-4)


def test_non_finite_inputs_are_errors() -> None:
    params = sass.SassParams.from_config(Config().gimbal, Config().sass)
    with pytest.raises(ValueError, match="SASS inputs must be finite"):
        sass.command(0.0, math.nan, 0.0, (0.0, 0.0, 0.0), params)
    with pytest.raises(ValueError, match="SASS inputs must be finite"):
        sass.command(0.0, 0.0, 0.0, (0.0, math.inf, 0.0), params)
    limiter = sass.GimbalRateLimiter(params)
    with pytest.raises(ValueError, match=r"offsets must be finite \(got nan, 0.0\)"):
        limiter.set_offsets(math.nan, 0.0)
    assert limiter.last is None


def test_params_from_config_units() -> None:
    cfg = Config().with_updates(sass={"roll_offset_deg": 2.0, "lead_ms": 40.0}, gimbal={"travel_deg": 30.0})
    p = sass.SassParams.from_config(cfg.gimbal, cfg.sass)
    assert p.roll_offset_rad == pytest.approx(2 * DEG) and p.lead_s == pytest.approx(0.04)
    assert p.travel_rad == pytest.approx(30 * DEG) and p.rate_rad_s == pytest.approx(260 * DEG)
