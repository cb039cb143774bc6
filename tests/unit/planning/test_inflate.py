"""Inflation: exact dilation by point-to-square distance, windows, and the two radii."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.planning.inflate import forward_radius_m, inflate, kernel_reach, kernel_spans, turn_radius_m


def brute_force(obstacle, radius_m, res, border):
    """Blocked where a cell centre is closer than the radius to any obstacle square (or wall)."""
    rows, cols = obstacle.shape
    out = np.zeros_like(obstacle)
    obs = np.argwhere(obstacle)
    for r in range(rows):
        for c in range(cols):
            cx, cy = (c + 0.5) * res, (r + 0.5) * res
            if border and min(cx, cy, cols * res - cx, rows * res - cy) < radius_m:
                out[r, c] = True
                continue
            for orow, ocol in obs:
                dx = max(ocol * res - cx, 0.0, cx - (ocol + 1) * res)
                dy = max(orow * res - cy, 0.0, cy - (orow + 1) * res)
                if math.hypot(dx, dy) < radius_m or (orow, ocol) == (r, c):
                    out[r, c] = True
                    break
    return out


@pytest.mark.parametrize("seed", range(12))
def test_inflation_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(8, 25)), int(rng.integers(8, 25))
    obstacle = rng.random((rows, cols)) < rng.uniform(0.01, 0.2)
    if seed % 3 == 0:
        obstacle[3:7, 4:9] = True  # a solid block: its interior is skipped, result must not change
    res = float(rng.choice([0.025, 0.05, 0.1]))
    radius = float(rng.uniform(0.0, 6.0)) * res
    border = bool(seed % 2)
    assert np.array_equal(inflate(obstacle, radius, res, border), brute_force(obstacle, radius, res, border))


def test_window_recompute_equals_full():
    rng = np.random.default_rng(5)
    obstacle = rng.random((60, 90)) < 0.004
    res, radius = 0.05, 0.3
    full = inflate(obstacle, radius, res, True)
    changed = obstacle.copy()
    changed[20:26, 40:44] = True
    changed[50, 5] = True
    changed[obstacle & (rng.random(obstacle.shape) < 0.3)] = False
    diff = np.argwhere(changed != obstacle)
    reach = kernel_reach(kernel_spans(radius, res)) + 1
    out = full.copy()
    for r, c in diff:
        inflate(changed, radius, res, True, out=out, window=(r - reach, r + reach + 1, c - reach, c + reach + 1))
    assert np.array_equal(out, inflate(changed, radius, res, True))
    assert not np.array_equal(out, full) and 0.2 < out.mean() < 0.9


def test_kernel_shape_and_bad_input():
    spans = kernel_spans(0.0, 0.05)
    assert spans.tolist() == [[0, 0, 0]]
    spans = kernel_spans(0.10, 0.05)  # 2 cells: offsets with gap < 2 cells
    rows = {int(di): (int(a), int(b)) for di, a, b in spans}
    assert rows[0] == (-2, 2) and rows[2] == (-1, 1) and 3 not in rows
    with pytest.raises(ValueError, match="radius must be finite"):
        kernel_spans(float("nan"), 0.05)
    with pytest.raises(ValueError, match="resolution must be finite and > 0"):
        kernel_spans(0.1, 0.0)
    with pytest.raises(ValueError, match="must be 2-D"):
        inflate(np.zeros(5, dtype=np.bool_), 0.1, 0.05, True)


def test_turn_radius_covers_the_corners():
    L, W = 1.10, 0.70
    assert forward_radius_m(W, 0.05) == pytest.approx(0.40)
    diag = turn_radius_m(L, W, "half_diagonal", 0.0)
    thesis = turn_radius_m(L, W, "half_length", 0.0)
    assert diag == pytest.approx(math.hypot(L, W) / 2)
    assert thesis == pytest.approx(L / 2)
    # A body corner, turned through every angle, stays within the half-diagonal but not within
    # the thesis radius: the reason the default is the half-diagonal.
    corner = np.array([L / 2, W / 2])
    assert np.linalg.norm(corner) <= diag + 1e-12
    assert np.linalg.norm(corner) > thesis
    with pytest.raises(ValueError, match="turn radius mode"):
        turn_radius_m(L, W, "full", 0.0)
