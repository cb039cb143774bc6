"""The exact footprint swept by a small turn in place, against a dense brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.messages import Cell, OccupancyGrid
from marted.planning.footprint import rotation_clear, swept_cells

L_M, W_M, MARGIN_M = 0.9, 0.6, 0.05


def _grid(rows: int = 60, cols: int = 80) -> OccupancyGrid:
    return OccupancyGrid(0.0, 0.0, 0.05, np.full((rows, cols), Cell.FREE, np.uint8), None)


def _dense_cells(grid: OccupancyGrid, x: float, y: float, yaw0: float, yaw1: float) -> set[tuple[int, int]]:
    """Cells holding any of many points of the grown body at 0.1 deg steps."""
    u, v = np.meshgrid(np.linspace(-L_M / 2 - MARGIN_M, L_M / 2 + MARGIN_M, 91),
                       np.linspace(-W_M / 2 - MARGIN_M, W_M / 2 + MARGIN_M, 61))
    u, v = u.ravel(), v.ravel()
    out: set[tuple[int, int]] = set()
    delta = math.remainder(yaw1 - yaw0, 2 * math.pi)
    for k in range(int(abs(math.degrees(delta)) * 10) + 1):
        yaw = yaw0 + math.copysign(math.radians(k / 10), delta)
        px = x + u * math.cos(yaw) - v * math.sin(yaw)
        py = y + u * math.sin(yaw) + v * math.cos(yaw)
        c = np.floor((px - grid.origin_x_m) / grid.resolution_m).astype(int)
        r = np.floor((py - grid.origin_y_m) / grid.resolution_m).astype(int)
        out.update(zip(r.tolist(), c.tolist(), strict=True))
    return out


@pytest.mark.parametrize(("yaw0_deg", "yaw1_deg"), [(0, 12), (30, 45), (-170, 170), (90, 45), (7, 7)])
def test_swept_cells_cover_every_cell_the_body_passes(yaw0_deg: float, yaw1_deg: float) -> None:
    g = _grid()
    x, y = 2.013, 1.487
    r, c = swept_cells(g, x, y, math.radians(yaw0_deg), math.radians(yaw1_deg), L_M, W_M, MARGIN_M)
    got = set(zip(r.tolist(), c.tolist(), strict=True))
    dense = _dense_cells(g, x, y, math.radians(yaw0_deg), math.radians(yaw1_deg))
    assert dense <= got, sorted(dense - got)[:5]
    # Conservative by about one cell around the body, not by the whole turn circle.
    assert len(got) < 1.6 * len(dense)


def test_a_small_turn_needs_far_less_room_than_the_turn_circle() -> None:
    g = _grid()
    x, y = 2.0, 1.5
    r, _ = swept_cells(g, x, y, 0.0, math.radians(12), L_M, W_M, MARGIN_M)
    circle_cells = math.pi * (math.hypot(L_M / 2 + MARGIN_M, W_M / 2 + MARGIN_M)) ** 2 / 0.05**2
    assert r.size < 0.85 * circle_cells  # the body itself is 60 % of the circle


def test_rotation_clear_tells_small_turns_from_large_ones() -> None:
    g = _grid()
    x, y = 2.0, 1.5
    obstacle = np.zeros(g.cells.shape, dtype=bool)
    # A post beside the rover's flank, inside its turn circle but clear of a 12 deg turn.
    obstacle[g.cell_of(x + 0.05, y + 0.48)] = True
    assert rotation_clear(g, obstacle, x, y, 0.0, math.radians(12), L_M, W_M, MARGIN_M)
    assert rotation_clear(g, obstacle, x, y, 0.0, math.radians(-12), L_M, W_M, MARGIN_M)
    assert not rotation_clear(g, obstacle, x, y, 0.0, math.radians(60), L_M, W_M, MARGIN_M)
    # The same post under the body's corner is hit by any turn.
    obstacle[:] = False
    obstacle[g.cell_of(x + 0.45, y + 0.3)] = True
    assert not rotation_clear(g, obstacle, x, y, 0.0, math.radians(2), L_M, W_M, MARGIN_M)


def test_rotation_clear_rejects_the_grid_edge_and_a_wrong_mask() -> None:
    g = _grid()
    free = np.zeros(g.cells.shape, dtype=bool)
    assert not rotation_clear(g, free, 0.3, 1.5, 0.0, 0.1, L_M, W_M, MARGIN_M)
    with pytest.raises(ValueError, match=r"obstacle mask shape \(3, 3\) differs from the grid's \(60, 80\)"):
        rotation_clear(g, np.zeros((3, 3), dtype=bool), 2.0, 1.5, 0.0, 0.1, L_M, W_M, MARGIN_M)
