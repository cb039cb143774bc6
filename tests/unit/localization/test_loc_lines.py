"""Line extraction (thesis 3.2) on scans computed analytically: rays against known segments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import LocalizationConfig
from marted.geometry import lidar_step_angles_rad
from marted.localization.lines import extract_lines, scan_points

CFG = LocalizationConfig()


def cast(segments: list[tuple[float, float, float, float]], angles: np.ndarray) -> np.ndarray:
    """Exact ranges from the origin to the nearest segment along each angle (inf: no hit)."""
    out = np.full(angles.shape, np.inf)
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    for x0, y0, x1, y1 in segments:
        e = np.array([x1 - x0, y1 - y0])
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (x0 * (-e[1]) - y0 * (-e[0])) / den
            u = (d[:, 0] * y0 - d[:, 1] * x0) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        out = np.where(hit & (t < out), t, out)
    return out


def room(cx: float, cy: float, L: float = 7.38, W: float = 3.78) -> list[tuple[float, float, float, float]]:
    """A rectangle's walls in a sensor frame at (cx, cy) with zero yaw."""
    xs, ys = -cx, -cy
    return [(xs, ys, xs + L, ys), (xs + L, ys, xs + L, ys + W), (xs + L, ys + W, xs, ys + W), (xs, ys + W, xs, ys)]


def test_rectangle_gives_one_line_per_visible_wall_with_exact_geometry() -> None:
    angles = lidar_step_angles_rad()
    ranges = cast(room(2.0, 1.5), angles)
    lines = extract_lines(scan_points(angles, ranges, CFG), CFG)
    # From (2.0, 1.5) facing +x the sensor sees the right, far and left walls fully and the
    # start wall only behind the 90 deg blind sector's edges: in scan order right, far, left.
    expected = [(-math.pi / 2, 1.5), (0.0, 5.38), (math.pi / 2, 2.28)]
    got = [(ln.normal_rad, ln.offset_m) for ln in lines if ln.length_m > 1.0]
    assert len(got) == 3
    # The split pivot near a corner belongs to both halves, so a line may hold one return of
    # the neighbouring wall: sub-millimetre, sub-milliradian bias on noise-free data.
    for (na, da), (ng, dg) in zip(expected, got, strict=True):
        assert abs(math.remainder(ng - na, 2 * math.pi)) < 1e-3
        assert dg == pytest.approx(da, abs=1e-3)


def test_noisy_wall_is_refitted_by_total_least_squares() -> None:
    rng = np.random.default_rng(1)
    angles = lidar_step_angles_rad()
    # One oblique wall: normal at 30 deg, 2.5 m away.
    n = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    p0 = 2.5 * n
    t = np.array([-n[1], n[0]])
    seg = [(*(p0 - 6 * t), *(p0 + 6 * t))]
    ranges = cast(seg, angles)
    ranges = np.where(np.isfinite(ranges), ranges + 0.01 * rng.standard_normal(ranges.shape), np.nan)
    lines = extract_lines(scan_points(angles, ranges, CFG), CFG)
    assert len(lines) == 1
    ln = lines[0]
    assert abs(math.degrees(ln.normal_rad) - 30.0) < 0.2
    assert ln.offset_m == pytest.approx(2.5, abs=0.003)
    assert 0.005 < ln.rms_m < 0.015  # the noise, not the chord error


def test_invalid_returns_break_segments_and_collinear_pieces_merge_again() -> None:
    angles = lidar_step_angles_rad()
    ranges = cast(room(2.0, 1.5), angles)
    # A dropout in the middle of the far wall (step 540 looks straight at it).
    ranges[530:540] = np.nan
    pts = scan_points(angles, ranges, CFG)
    assert pts.run_start.sum() >= 2  # the gap started a new run
    far = [ln for ln in extract_lines(pts, CFG) if abs(ln.normal_rad) < 0.01]
    assert len(far) == 1  # merged across the gap
    # The far wall spans y in [-1.5, 2.28] m relative to the sensor: one line end to end.
    assert far[0].length_m == pytest.approx(3.78, abs=0.05)


def test_a_pillar_face_is_its_own_line_and_splits_the_wall() -> None:
    angles = lidar_step_angles_rad()
    walls = room(2.0, 1.5)
    # A 0.3 m box standing 0.3 m in front of the far wall, straight ahead.
    bx0, bx1, by0, by1 = 5.08 - 0.3, 5.08, -0.15, 0.15
    box = [(bx0, by0, bx1, by0), (bx1, by0, bx1, by1), (bx1, by1, bx0, by1), (bx0, by1, bx0, by0)]
    ranges = cast(walls + box, angles)
    lines = extract_lines(scan_points(angles, ranges, CFG), CFG)
    fronts = [ln for ln in lines if abs(ln.normal_rad) < 0.01 and abs(ln.offset_m - bx0) < 1e-6]
    fars = [ln for ln in lines if abs(ln.normal_rad) < 0.01 and abs(ln.offset_m - 5.38) < 1e-3]
    assert len(fronts) == 1 and fronts[0].length_m == pytest.approx(0.3, abs=0.02)
    assert len(fars) == 2  # the far wall on both sides of the pillar


def test_short_pieces_are_dropped() -> None:
    angles = lidar_step_angles_rad()
    ranges = cast(room(2.0, 1.5), angles)
    keep = np.zeros(ranges.shape, bool)
    keep[600:608] = True  # 8 returns: fewer than min_segment_points
    lines = extract_lines(scan_points(angles, np.where(keep, ranges, np.nan), CFG), CFG)
    assert lines == ()


def test_out_of_range_and_nan_returns_are_not_points() -> None:
    angles = lidar_step_angles_rad()
    ranges = cast(room(2.0, 1.5), angles)
    ranges[:100] = 50.0  # beyond max_range_m
    ranges[100:200] = 0.05  # below min_range_m
    ranges[200:300] = np.nan
    pts = scan_points(angles, ranges, CFG)
    assert pts.x_m.shape[0] == int(np.isfinite(ranges[300:]).sum())
    assert (pts.range_m >= CFG.min_range_m).all() and (pts.range_m <= CFG.max_range_m).all()
