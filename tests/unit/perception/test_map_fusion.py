"""Fusing sweeps into one map: the nearest view of a cell wins, walls never change."""

from __future__ import annotations

import numpy as np
import pytest

from marted.arena import ArenaMap
from marted.bench.perception_scenes import layout_scene
from marted.config import Config
from marted.messages import Cell, Obstacle
from marted.perception.detect import detect_sweep
from marted.perception.grid import MapFusion, arena_grid
from marted.perception.result import Detection, PerceptionError


def _base():
    return arena_grid(ArenaMap.from_config(Config().arena), 0.05)


def _disc_cells(x_m: float, y_m: float, radius_m: float) -> np.ndarray:
    g = np.arange(-radius_m, radius_m + 1e-9, 0.05)
    gx, gy = np.meshgrid(g, g)
    inside = np.hypot(gx, gy) <= radius_m
    return np.stack([x_m + gx[inside], y_m + gy[inside]], axis=1)


def _det(sensor_xy: tuple[float, float], obstacles=(), footprints=(), unknown=None, ground=None) -> Detection:
    return Detection("default", tuple(obstacles), tuple(footprints), 0, 0, 0, (sensor_xy[0], sensor_xy[1], 0.35),
                     np.zeros((0, 2)) if unknown is None else unknown,
                     np.zeros((0, 2)) if ground is None else ground)


def _crater(x_m: float, y_m: float, d_m: float = 0.3) -> Obstacle:
    return Obstacle("crater", x_m, y_m, d_m, 0.1, 20)


def test_a_false_crater_seen_from_afar_is_cleared_by_a_nearer_view_of_ground() -> None:
    fusion = MapFusion(_base())
    far = _det((0.5, 1.9), [_crater(3.0, 1.9)], [_disc_cells(3.0, 1.9, 0.15)])
    g = fusion.add(far)
    assert g.cells[g.cell_of(3.0, 1.9)] == Cell.CONCAVE
    assert g.depth_m is not None and g.depth_m[g.cell_of(3.0, 1.9)] == 0.1
    near = _det((2.0, 1.9), ground=_disc_cells(3.0, 1.9, 0.3))
    g = fusion.add(near)
    assert g.cells[g.cell_of(3.0, 1.9)] == Cell.FREE
    assert g.depth_m is not None and np.isnan(g.depth_m[g.cell_of(3.0, 1.9)])
    assert (g.cells == Cell.CONCAVE).sum() == 0


def test_ground_seen_from_farther_than_the_crater_view_leaves_the_crater() -> None:
    fusion = MapFusion(_base(), slack_m=0.3)
    g = fusion.add(_det((2.2, 1.9), [_crater(3.0, 1.9)], [_disc_cells(3.0, 1.9, 0.15)]))  # 0.8 m away
    crater_cells = int((g.cells == Cell.CONCAVE).sum())
    assert crater_cells >= 20
    g = fusion.add(_det((1.0, 1.9), ground=_disc_cells(3.0, 1.9, 0.25)))  # 2.0 m away: > 0.8 + 0.3
    assert (g.cells == Cell.CONCAVE).sum() == crater_cells
    # Within the slack a newer view counts as near as the old one.
    g = fusion.add(_det((1.95, 1.9), ground=_disc_cells(3.0, 1.9, 0.25)))  # 1.05 m <= 0.8 + 0.3
    assert (g.cells == Cell.CONCAVE).sum() == 0


def test_an_obstacle_from_afar_does_not_override_ground_seen_nearby() -> None:
    fusion = MapFusion(_base())
    fusion.add(_det((2.5, 1.9), ground=_disc_cells(3.0, 1.9, 0.3)))
    g = fusion.add(_det((0.5, 1.9), [_crater(3.0, 1.9)], [_disc_cells(3.0, 1.9, 0.15)]))
    assert (g.cells == Cell.CONCAVE).sum() == 0
    # Ground nobody saw nearer still takes the obstacle.
    g = fusion.add(_det((0.5, 1.9), [_crater(5.0, 1.0)], [_disc_cells(5.0, 1.0, 0.15)]))
    assert g.cells[g.cell_of(5.0, 1.0)] == Cell.CONCAVE


def test_hidden_ground_marks_only_cells_never_seen() -> None:
    fusion = MapFusion(_base())
    fusion.add(_det((1.0, 1.0), ground=np.array([[2.0, 1.0]])))
    g = fusion.add(_det((1.5, 1.0), unknown=np.array([[2.0, 1.0], [2.5, 1.0]])))
    assert g.cells[g.cell_of(2.0, 1.0)] == Cell.FREE
    assert g.cells[g.cell_of(2.5, 1.0)] == Cell.UNKNOWN
    g = fusion.add(_det((2.0, 1.0), ground=np.array([[2.5, 1.0]])))
    assert g.cells[g.cell_of(2.5, 1.0)] == Cell.FREE


def test_walls_never_change_and_a_rock_never_turns_crater() -> None:
    base = _base()
    fusion = MapFusion(base)
    wall_cells = base.cells != Cell.FREE
    fusion.add(_det((1.0, 1.0), [Obstacle("rock", 2.0, 1.0, 0.2, 0.1, 30)], [_disc_cells(2.0, 1.0, 0.1)]))
    g = fusion.add(_det((1.5, 1.0), [_crater(2.0, 1.0)], [_disc_cells(2.0, 1.0, 0.1)]))
    assert g.cells[g.cell_of(2.0, 1.0)] == Cell.CONVEX
    g = fusion.add(_det((0.3, 0.3), ground=np.array([[-0.02, 1.0], [0.5, -0.02], [7.37, 2.0]])))
    assert (g.cells[wall_cells] == base.cells[wall_cells]).all()
    assert base.cells[base.cell_of(2.0, 1.0)] == Cell.FREE  # the base grid is never modified


def test_bad_slack_is_rejected() -> None:
    with pytest.raises(PerceptionError, match=r"fusion slack must be >= 0 m \(got -0.1\)"):
        MapFusion(_base(), slack_m=-0.1)


def test_ground_cells_of_a_real_sweep_are_plain_ground() -> None:
    # The detector's plain-ground cells clear earlier marks, so they must be ground the
    # detector's own thresholds call flat: checked against the simulated surface with and
    # without the obstacles, at every cell's centre and corners.
    from marted.bench.perception_scenes import scene_config
    from marted.sim.world import World

    cells = bad = 0
    for seed in range(4):
        s = layout_scene(seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        g = det.ground_xy_m
        assert g.shape[0] > 1000
        with_obstacles = World.generate(scene_config(None, rocks=3, craters=2), seed)
        bare = World.generate(scene_config(), seed)
        worst = np.zeros(g.shape[0])
        for ox in (-0.025, 0.0, 0.025):
            for oy in (-0.025, 0.0, 0.025):
                dh = np.asarray(with_obstacles.height_at(g[:, 0] + ox, g[:, 1] + oy)) - np.asarray(
                    bare.height_at(g[:, 0] + ox, g[:, 1] + oy))
                worst = np.where(np.abs(dh) > np.abs(worst), dh, worst)
        p = s.config.perception
        cells += g.shape[0]
        bad += int(((worst < -p.crater_min_depth_m) | (worst > p.rock_min_height_m)).sum())
        for t in (t for t in s.truth if t.kind == "rock"):
            d = np.hypot(g[:, 0] - t.x_m, g[:, 1] - t.y_m)
            assert d.min() > t.size_m / 2, (seed, t)  # never on a rock
    # A handful of cells at crater rims, where one corner dips into the bowl.
    assert bad <= 0.002 * cells, (bad, cells)
