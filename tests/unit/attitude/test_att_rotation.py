"""Rotation helpers (attitude tuples and marted.geometry) against scipy's independent implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from marted import geometry
from marted.attitude import rotation as rot


def as_np(m: rot.Mat3) -> np.ndarray:
    return np.array(m, dtype=float).reshape(3, 3)


def test_from_euler_is_rz_ry_rx() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        r, p, y = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        expected = Rotation.from_euler("ZYX", [y, p, r]).as_matrix()
        assert np.allclose(as_np(rot.from_euler(r, p, y)), expected, atol=1e-12)
        rz, ry, rx = (rot.from_array(m) for m in (geometry.rot_z(y), geometry.rot_y(p), geometry.rot_x(r)))
        assert np.allclose(as_np(rot.mul(rz, rot.mul(ry, rx))), expected, atol=1e-12)
        assert np.allclose(geometry.rot_z(y) @ geometry.rot_y(p) @ geometry.rot_x(r), expected, atol=1e-12)
        assert as_np(rot.from_array(expected)).tobytes() == expected.tobytes()


def test_to_euler_round_trip_and_quadrants() -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        r, p, y = rng.uniform(-math.pi, math.pi), rng.uniform(-1.55, 1.55), rng.uniform(-math.pi, math.pi)
        got = rot.to_euler(rot.from_euler(r, p, y))
        assert got == pytest.approx((r, p, y), abs=1e-9)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_to_euler_finite_at_the_singularity(pitch: float) -> None:
    m = rot.from_euler(0.3, pitch, 0.2)
    # Rounding can push |R31| past 1: the clamp keeps asin defined.
    bumped = (*m[:6], -math.copysign(1.0 + 1e-12, pitch), m[7], m[8])
    for matrix in (m, bumped):
        roll, p, yaw = rot.to_euler(matrix)  # type: ignore[arg-type]
        assert all(math.isfinite(v) for v in (roll, p, yaw))
        assert p == pytest.approx(pitch, abs=1e-6)
    # The rotation is still represented: rebuild and compare.
    roll, p, yaw = rot.to_euler(m)
    assert np.allclose(as_np(rot.from_euler(roll, p, yaw)), as_np(m), atol=1e-6)


def test_rodrigues_matches_the_exponential_map_and_series_is_continuous() -> None:
    rng = np.random.default_rng(3)
    for scale in (1e-7, 1e-5, 9.9e-5, 1.01e-4, 1e-2, 0.5, 2.0):
        for _ in range(10):
            theta = rng.normal(size=3)
            theta *= scale / np.linalg.norm(theta)
            expected = Rotation.from_rotvec(theta).as_matrix()
            assert np.allclose(as_np(rot.rodrigues(*theta)), expected, atol=1e-14)
    assert rot.rodrigues(0.0, 0.0, 0.0) == rot.IDENTITY


def test_orthonormalize_repairs_drift() -> None:
    m = rot.from_euler(0.1, -0.2, 1.0)
    noisy = tuple(v + 1e-6 * (i % 3 - 1) for i, v in enumerate(m))
    fixed = as_np(rot.orthonormalize(noisy))  # type: ignore[arg-type]
    assert np.abs(fixed @ fixed.T - np.eye(3)).max() < 1e-11
    assert np.abs(fixed - as_np(m)).max() < 3e-6


def test_angle_between_is_accurate_near_zero() -> None:
    a = (0.0, 0.0, 1.0)
    b = (math.sin(1e-9), 0.0, math.cos(1e-9))
    assert rot.angle_between(a, b) == pytest.approx(1e-9, rel=1e-6)
    assert rot.angle_between(a, (0.0, 0.0, -1.0)) == pytest.approx(math.pi)


def test_wrap_pi_scalar_and_array_agree_and_stay_in_range() -> None:
    a = np.concatenate([np.linspace(-20.0, 20.0, 4001), [-math.pi, math.pi, 0.0, 3 * math.pi]])
    wrapped = geometry.wrap_pi_array(a)
    assert np.all((wrapped >= -math.pi) & (wrapped < math.pi))
    assert np.allclose(np.sin(wrapped), np.sin(a), atol=1e-12) and np.allclose(np.cos(wrapped), np.cos(a), atol=1e-12)
    assert [geometry.wrap_pi(float(v)) for v in a] == wrapped.tolist()
    assert geometry.wrap_pi(math.pi) == -math.pi
