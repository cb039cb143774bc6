"""Synthetic RMC occupancy grids for benchmarks and tests (no simulator needed).

The layout follows the rules in hardware.md section 1: 3 rocks of 10-30 cm and 2 craters no
wider than 47.5 cm placed at random in the obstacle area, rasterised straight into grid cells
(a cell takes the class of the disc its centre lies in; a crater cell's depth follows a bowl
``depth * (1 - (d / R)^2)``). ``boxed_goal`` adds a ring of rock around a goal in the mining
area whose only opening is floored by a shallow crater, so only tier 3 reaches the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marted.config import ArenaConfig
from marted.messages import Cell, OccupancyGrid


@dataclass(frozen=True, slots=True)
class Layout:
    grid: OccupancyGrid
    rocks: tuple[tuple[float, float, float], ...]  # (x_m, y_m, diameter_m)
    craters: tuple[tuple[float, float, float, float], ...]  # (x_m, y_m, diameter_m, depth_m)


def _centres(shape: tuple[int, int], res: float) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = shape
    xs = (np.arange(cols) + 0.5) * res
    ys = (np.arange(rows) + 0.5) * res
    return np.meshgrid(xs, ys)


def random_rmc_layout(seed: int, resolution_m: float = 0.05, arena: ArenaConfig | None = None,
                      rocks: int = 3, craters: int = 2) -> Layout:
    """A random RMC obstacle field over the whole arena interior (origin at the arena origin)."""
    arena = arena or ArenaConfig()
    rng = np.random.default_rng(seed)
    cols = round(arena.length_m / resolution_m)
    rows = round(arena.width_m / resolution_m)
    cells = np.zeros((rows, cols), dtype=np.uint8)
    depth = np.full((rows, cols), np.nan)
    X, Y = _centres((rows, cols), resolution_m)
    x0, x1 = arena.start_zone_end_m, arena.obstacle_zone_end_m
    rock_list = []
    for _ in range(rocks):
        d = float(rng.uniform(0.10, 0.30))
        x = float(rng.uniform(x0 + d / 2, x1 - d / 2))
        y = float(rng.uniform(d / 2, arena.width_m - d / 2))
        cells[np.hypot(X - x, Y - y) <= d / 2 + resolution_m / 2] = Cell.CONVEX
        rock_list.append((x, y, d))
    crater_list = []
    for _ in range(craters):
        d = float(rng.uniform(0.25, 0.475))
        depth_m = float(rng.uniform(0.05, 0.15))
        x = float(rng.uniform(x0 + d / 2, x1 - d / 2))
        y = float(rng.uniform(d / 2, arena.width_m - d / 2))
        dist = np.hypot(X - x, Y - y)
        inside = (dist <= d / 2) & (cells != Cell.CONVEX)
        cells[inside] = Cell.CONCAVE
        depth[inside] = depth_m * (1.0 - (dist[inside] / (d / 2)) ** 2)
        crater_list.append((x, y, d, depth_m))
    grid = OccupancyGrid(0.0, 0.0, resolution_m, cells, depth)
    return Layout(grid, tuple(rock_list), tuple(crater_list))


def boxed_goal(layout: Layout, goal_xy: tuple[float, float], inner_radius_m: float = 0.7,
               wall_m: float = 0.15, opening_m: float = 1.0, crater_depth_m: float = 0.02) -> Layout:
    """The layout with a rock ring around ``goal_xy``; its opening (facing -x) is a shallow crater."""
    g = layout.grid
    cells = g.cells.copy()
    depth = g.depth_m.copy() if g.depth_m is not None else np.full(cells.shape, np.nan)
    X, Y = _centres(g.shape, g.resolution_m)
    X = X + g.origin_x_m
    Y = Y + g.origin_y_m
    gx, gy = goal_xy
    dist = np.hypot(X - gx, Y - gy)
    ring = (dist >= inner_radius_m) & (dist <= inner_radius_m + wall_m)
    half_angle = math.asin(min(1.0, opening_m / 2 / inner_radius_m))
    bearing = np.arctan2(Y - gy, X - gx)
    opening = ring & (np.abs(np.abs(bearing) - math.pi) <= half_angle)
    cells[ring] = Cell.CONVEX
    cells[opening] = Cell.CONCAVE
    depth[opening] = crater_depth_m
    grid = OccupancyGrid(g.origin_x_m, g.origin_y_m, g.resolution_m, cells, depth, g.t_s)
    return Layout(grid, layout.rocks, (*layout.craters, (gx - inner_radius_m, gy, opening_m, crater_depth_m)))
