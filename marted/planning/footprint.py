"""The rover's exact footprint swept through a small turn in place.

The Turn Grid (thesis 5.1) allows a turn at a cell only when the whole circle the corners
sweep in a full revolution is clear. That is the right test for the planner's 45 deg turns
at any cell, but far too strict for the few degrees a rover that stopped slightly off the
lattice needs to come back onto a lattice heading: a 12 deg turn moves the corners by about
0.11 m, not round the whole circle. Here the body rectangle (grown by the margin) is swept
through the actual turn, sampled every ``step_rad``, and tested against the obstacle cells.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from marted.messages import OccupancyGrid

BoolArray = npt.NDArray[np.bool_]


def swept_cells(grid: OccupancyGrid, x_m: float, y_m: float, yaw_from_rad: float, yaw_to_rad: float,
                length_m: float, width_m: float, margin_m: float,
                step_rad: float = math.radians(2.0)) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """(rows, cols) of every grid cell the grown rectangle touches while turning in place.

    The turn goes the short way from ``yaw_from_rad`` to ``yaw_to_rad``. A cell counts as
    touched when any part of it may overlap: the rectangle is grown by half a cell diagonal and
    tested against cell centres, and by the chord error of the angle sampling.
    """
    res = grid.resolution_m
    delta = math.remainder(yaw_to_rad - yaw_from_rad, 2.0 * math.pi)
    n = max(1, math.ceil(abs(delta) / step_rad))
    half_l = length_m / 2.0 + margin_m
    half_w = width_m / 2.0 + margin_m
    reach = math.hypot(half_l, half_w)
    # Between two sampled angles d apart, a body point at radius <= ``reach`` is within
    # 2 reach sin(d / 4) of where it is at the nearer sample.
    grow = res * math.sqrt(0.5) + 2.0 * reach * math.sin(abs(delta) / n / 4.0)
    rows, cols = grid.cells.shape
    c0 = max(0, math.floor((x_m - reach - grow - grid.origin_x_m) / res))
    c1 = min(cols, math.ceil((x_m + reach + grow - grid.origin_x_m) / res) + 1)
    r0 = max(0, math.floor((y_m - reach - grow - grid.origin_y_m) / res))
    r1 = min(rows, math.ceil((y_m + reach + grow - grid.origin_y_m) / res) + 1)
    if c0 >= c1 or r0 >= r1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
    dx = grid.origin_x_m + (cc + 0.5) * res - x_m
    dy = grid.origin_y_m + (rr + 0.5) * res - y_m
    touched = np.zeros(dx.shape, dtype=bool)
    for k in range(n + 1):
        yaw = yaw_from_rad + delta * k / n
        u = dx * math.cos(yaw) + dy * math.sin(yaw)
        v = -dx * math.sin(yaw) + dy * math.cos(yaw)
        touched |= (np.abs(u) <= half_l + grow) & (np.abs(v) <= half_w + grow)
    return rr[touched].astype(np.int64), cc[touched].astype(np.int64)


def rotation_clear(grid: OccupancyGrid, obstacle: BoolArray, x_m: float, y_m: float, yaw_from_rad: float,
                   yaw_to_rad: float, length_m: float, width_m: float, margin_m: float) -> bool:
    """Whether turning in place from one yaw to the other keeps the grown body off ``obstacle``.

    Off the grid counts as an obstacle (the walls are there).
    """
    if obstacle.shape != grid.cells.shape:
        raise ValueError(f"obstacle mask shape {obstacle.shape} differs from the grid's {grid.cells.shape}")
    res = grid.resolution_m
    reach = math.hypot(length_m / 2.0 + margin_m, width_m / 2.0 + margin_m) + res
    rows, cols = grid.cells.shape
    if not (grid.origin_x_m + reach <= x_m <= grid.origin_x_m + cols * res - reach
            and grid.origin_y_m + reach <= y_m <= grid.origin_y_m + rows * res - reach):
        return False
    r, c = swept_cells(grid, x_m, y_m, yaw_from_rad, yaw_to_rad, length_m, width_m, margin_m)
    return not bool(obstacle[r, c].any())
