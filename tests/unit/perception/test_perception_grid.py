"""Occupancy grids from detections: walls pre-marked convex, classes, depth, unknown, file round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from marted.arena import ArenaMap
from marted.config import Config
from marted.messages import Cell, Obstacle
from marted.perception.grid import arena_grid, cloud_grid, mark_detection
from marted.perception.result import Detection


def _detection(obstacles: list[Obstacle], footprints: list[np.ndarray],
               unknown: np.ndarray | None = None) -> Detection:
    return Detection("default", tuple(obstacles), tuple(footprints), 0, 0, 0, (0.0, 0.0, 0.35),
                     np.zeros((0, 2)) if unknown is None else unknown)


def test_arena_grid_has_walls_convex_and_floor_free() -> None:
    arena = ArenaMap.from_config(Config().arena)
    g = arena_grid(arena, 0.05)
    assert g.origin_x_m == -0.05 and g.origin_y_m == -0.05
    rows, cols = g.shape
    assert cols == round(7.38 / 0.05) + 2 and rows == round(3.78 / 0.05) + 2  # 7.38 / 0.05 = 147.6 -> 148
    assert (g.cells[0, :] == Cell.CONVEX).all() and (g.cells[-1, :] == Cell.CONVEX).all()
    assert (g.cells[:, 0] == Cell.CONVEX).all() and (g.cells[:, -1] == Cell.CONVEX).all()
    assert g.cells[g.cell_of(3.0, 1.9)] == Cell.FREE
    assert g.cells[g.cell_of(0.02, 1.0)] == Cell.FREE and g.cells[g.cell_of(-0.02, 1.0)] == Cell.CONVEX
    # The far wall at 7.38 m falls inside the last floor column's span: that column is wall.
    assert g.cells[g.cell_of(7.37, 1.0)] == Cell.CONVEX


def test_mark_detection_classes_disc_depth_and_priority() -> None:
    arena = ArenaMap.from_config(Config().arena)
    base = arena_grid(arena, 0.05)
    rock = Obstacle("rock", 2.0, 1.0, 0.2, 0.1, 30)
    crater = Obstacle("crater", 3.0, 2.0, 0.3, 0.12, 40)
    front = np.array([[1.93, 1.0], [1.93, 1.05]])  # only the visible front of the rock
    crater_cells = np.array([[3.1, 2.0], [3.05, 2.05], [2.02, 1.0]])  # last one overlaps the rock
    unknown = np.array([[4.0, 3.0], [2.0, 1.0]])  # hidden ground; the second lies under the rock
    g = mark_detection(base, _detection([rock, crater], [front, crater_cells], unknown))
    assert g.cells[g.cell_of(2.0, 1.0)] == Cell.CONVEX
    assert g.cells[g.cell_of(2.08, 1.0)] == Cell.CONVEX  # inside the 0.2 m disc: the hidden back
    assert g.cells[g.cell_of(2.2, 1.0)] == Cell.FREE
    assert g.cells[g.cell_of(3.0, 2.0)] == Cell.CONCAVE
    assert g.cells[g.cell_of(3.1, 2.0)] == Cell.CONCAVE
    assert g.depth_m is not None and g.depth_m[g.cell_of(3.0, 2.0)] == 0.12
    assert np.isnan(g.depth_m[g.cell_of(2.0, 1.0)])
    assert g.cells[g.cell_of(4.0, 3.0)] == Cell.UNKNOWN
    assert base.cells[base.cell_of(2.0, 1.0)] == Cell.FREE  # the base grid is not modified


def test_grid_survives_the_ros_map_round_trip(tmp_path: Path) -> None:
    from marted.io.grid import read_grid, write_grid

    base = arena_grid(ArenaMap.from_config(Config().arena), 0.05)
    crater = Obstacle("crater", 3.0, 2.0, 0.3, 0.12, 40)
    g = mark_detection(base, _detection([crater], [np.array([[3.0, 2.0]])], np.array([[5.0, 1.0]])))
    write_grid(tmp_path / "map.yaml", g)
    back = read_grid(tmp_path / "map.yaml")
    assert np.array_equal(back.cells, g.cells)
    assert back.origin_x_m == g.origin_x_m and back.resolution_m == g.resolution_m
    assert back.depth_m is not None and abs(back.depth_m[g.cell_of(3.0, 2.0)] - 0.12) < 1e-3


def test_cloud_grid_covers_the_points() -> None:
    pts = np.array([[-1.0, -2.0], [3.0, 1.0]])
    g = cloud_grid(pts, 0.05, margin_m=0.25)
    assert g.origin_x_m <= -1.25 and g.origin_y_m <= -2.25
    r, c = g.cell_of(3.2, 1.2)
    assert 0 <= r < g.shape[0] and 0 <= c < g.shape[1]
    assert (g.cells == Cell.FREE).all()
