"""Obstacle detection against simulated ground truth (seeded), the default pipeline beside the
thesis one (kept in marted.bench.peers for comparison).

The full 20-seed campaign is ``tools/detection_campaign.py``; here 5 seeds per cell keep the
run affordable while every threshold still can fail.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.arena import ArenaMap
from marted.bench.peers.thesis_detector import detect_by_method, detect_sweep_by_method
from marted.bench.perception_scenes import (
    THESIS_CRATER,
    THESIS_DISTANCES_M,
    THESIS_ROCK_HEIGHTS_M,
    Scene,
    detected_tolerance_m,
    empty_scene,
    false_obstacles,
    format_table,
    in_view,
    layout_scene,
    marked,
    matches,
    thesis_scene,
)
from marted.config import Config
from marted.messages import Cell
from marted.perception.detect import detect_sweep
from marted.perception.grid import arena_grid, mark_detection
from marted.perception.result import NoGroundError, PerceptionError, arena_region

SEEDS = 5


@pytest.fixture(scope="module")
def thesis_scenes() -> dict[tuple[str, float, float], list[Scene]]:
    cases = [("rock", h) for h in THESIS_ROCK_HEIGHTS_M] + [("crater", THESIS_CRATER[1])]
    return {(kind, size, d): [thesis_scene(kind, size, d, seed) for seed in range(SEEDS)]
            for kind, size in cases for d in THESIS_DISTANCES_M}


def _table(scenes: dict[tuple[str, float, float], list[Scene]], method: str) -> dict[str, dict[float, float]]:
    table: dict[str, dict[float, float]] = {}
    for (kind, size, d), trials in scenes.items():
        label = f"rock {round(size * 1000)} mm" if kind == "rock" else f"crater {round(THESIS_CRATER[0] * 1000)} mm"
        hits = [matches(detect_sweep_by_method(method, s.sweep, s.config.perception, s.region), s.truth[0],
                        detected_tolerance_m(s.truth[0])) for s in trials]
        table.setdefault(label, {})[d] = float(np.mean(hits))
    return table


def test_thesis_test_detection_rates(thesis_scenes: dict[tuple[str, float, float], list[Scene]]) -> None:
    default = _table(thesis_scenes, "default")
    thesis = _table(thesis_scenes, "thesis")
    print()
    print(format_table(f"default pipeline, {SEEDS} terrain seeds per cell, centre on the obstacle", default))
    print(format_table(f"thesis pipeline, {SEEDS} terrain seeds per cell, centre on the obstacle", thesis))
    for label, row in default.items():
        for d, rate in row.items():
            assert rate >= 0.95, (label, d, rate)
    assert sum(sum(r.values()) for r in default.values()) > sum(sum(r.values()) for r in thesis.values()) + 2


def test_no_false_rock_at_crater_rims(thesis_scenes: dict[tuple[str, float, float], list[Scene]]) -> None:
    for (kind, _, _), trials in thesis_scenes.items():
        if kind != "crater":
            continue
        for s in trials:
            det = detect_sweep(s.sweep, s.config.perception, s.region)
            t = s.truth[0]
            rims = [o for o in det.rocks if math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) < t.size_m / 2 + 0.2]
            assert not rims, rims


def test_at_most_one_false_obstacle_in_twenty_empty_sweeps() -> None:
    false = 0
    for seed in range(20):
        s = empty_scene(500 + seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        false += len(det.obstacles)
    assert false <= 1


def test_random_layouts_mark_every_obstacle_in_view() -> None:
    rocks = craters = rocks_ok = craters_ok = 0
    for seed in range(8):
        s = layout_scene(seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
        assert false_obstacles(det, s.truth) == 0
        for t in s.truth:
            if not in_view(s, t):
                continue
            ok = matches(det, t) and marked(grid, t)
            if t.kind == "rock":
                rocks += 1
                rocks_ok += ok
            else:
                craters += 1
                craters_ok += ok
    print(f"\nlayouts: rocks {rocks_ok}/{rocks}, craters {craters_ok}/{craters} within 3 m, centre within 100 mm")
    assert rocks >= 10 and rocks_ok == rocks
    assert craters >= 5 and craters_ok >= 0.9 * craters


def test_grid_marks_classes_walls_and_depth() -> None:
    s = thesis_scene("crater", 0.15, 1.5, 0)
    det = detect_sweep(s.sweep, s.config.perception, s.region)
    grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
    t = s.truth[0]
    r, c = grid.cell_of(t.x_m, t.y_m)
    assert grid.cells[r, c] == Cell.CONCAVE
    assert grid.depth_m is not None and 0.05 < grid.depth_m[r, c] <= 0.16
    assert (grid.cells[0, :] == Cell.CONVEX).all() and (grid.cells[:, -1] == Cell.CONVEX).all()
    assert (grid.cells == Cell.CONCAVE).sum() * 0.05**2 < 0.4  # about the crater, not the arena


# --- bad input ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rock_scene() -> Scene:
    return thesis_scene("rock", 0.115, 1.5, 1)


@pytest.mark.parametrize("method", ["default", "thesis"])
def test_nan_and_inf_points_are_dropped_and_counted(rock_scene: Scene, method: str) -> None:
    s = rock_scene
    cloud = s.sweep.cloud()
    clean = detect_by_method(method, cloud, s.config.perception, s.sweep.sensor_xyz_m(), s.region)
    dirty = cloud.copy()
    rng = np.random.default_rng(0)
    idx = rng.choice(cloud.shape[0], 500, replace=False)
    dirty[idx[:200], 0] = np.nan
    dirty[idx[200:400], 2] = np.inf
    dirty[idx[400:], 1] = -np.inf
    extra = np.concatenate([cloud, dirty[idx]])
    det = detect_by_method(method, extra, s.config.perception, s.sweep.sensor_xyz_m(), s.region)
    assert det.points_rejected == 500 and det.points_in == cloud.shape[0] + 500
    assert [(o.kind, round(o.x_m, 6)) for o in det.obstacles] == [(o.kind, round(o.x_m, 6))
                                                                  for o in clean.obstacles]
    assert matches(det, s.truth[0])


@pytest.mark.parametrize("method", ["default", "thesis"])
def test_empty_and_groundless_clouds_raise_clear_errors(method: str) -> None:
    pc = Config().perception
    sensor = (0.0, 0.0, 0.35)
    with pytest.raises(NoGroundError, match="the cloud is empty"):
        detect_by_method(method, np.zeros((0, 3)), pc, sensor)
    with pytest.raises(NoGroundError, match="no finite points"):
        detect_by_method(method, np.full((50, 3), np.nan), pc, sensor)
    rng = np.random.default_rng(1)
    # A wall only: a vertical sheet of points 1 m ahead.
    wall = np.column_stack([np.full(3000, 1.0), rng.uniform(-1, 1, 3000), rng.uniform(0.0, 0.46, 3000)])
    with pytest.raises(NoGroundError, match="no ground"):
        detect_by_method(method, wall, pc, sensor)
    # A flat sheet 1.5 m up is no ground either.
    roof = np.column_stack([rng.uniform(0.5, 3, (3000, 2)), np.full(3000, 1.5)])
    with pytest.raises(NoGroundError, match="no ground"):
        detect_by_method(method, roof, pc, sensor)
    with pytest.raises(NoGroundError, match=r"within 4\.0 m"):
        detect_by_method(method, np.array([[20.0, 0.0, 0.0]]), pc, sensor)
    with pytest.raises(PerceptionError, match="N x 3"):
        detect_by_method(method, np.zeros((10, 2)), pc, sensor)


def test_unknown_method_is_an_error() -> None:
    with pytest.raises(PerceptionError, match="unknown detection method 'magic'"):
        detect_by_method("magic", np.zeros((3, 3)), Config().perception, (0, 0, 0.35))


def test_detection_repeats_exactly(rock_scene: Scene) -> None:
    s = rock_scene
    for method in ("default", "thesis"):
        a = detect_sweep_by_method(method, s.sweep, s.config.perception, s.region)
        b = detect_sweep_by_method(method, s.sweep, s.config.perception, s.region)
        assert a.obstacles == b.obstacles


def test_crater_hidden_behind_its_rim_is_found_by_its_rim_shadow() -> None:
    # Seeds 2 and 17 at 2.5 m: the crater lies on ground falling away from the sensor, and no
    # return inside it is below the undisturbed ground; only the rim shadows show it.
    for seed in (2, 17):
        s = thesis_scene("crater", THESIS_CRATER[1], 2.5, seed)
        t = s.truth[0]
        pc = s.config.perception
        det = detect_sweep(s.sweep, pc, s.region)
        assert matches(det, t, detected_tolerance_m(t)), (seed, det.obstacles)
        crater = min(det.craters, key=lambda o: math.hypot(o.x_m - t.x_m, o.y_m - t.y_m))
        assert crater.height_m >= pc.hidden_crater_depth_m
        # Without the rim-shadow evidence (more lines than a sweep has) it is lost.
        blind = s.config.with_updates(perception={"rim_min_lines": 100_000}).perception
        assert not matches(detect_sweep(s.sweep, blind, s.region), t, detected_tolerance_m(t))


def test_a_dip_at_the_near_edge_of_the_data_is_ground_and_a_crater_there_is_found() -> None:
    # The ground at the sweep's lowest lines is fitted from one side only: on ground falling
    # toward the sensor it sat 15-30 mm too high, and a smooth 42 mm dip there became a crater
    # that closed the only lane (mission seeds 8 and 1003). A true crater there still shows.
    from marted.bench.perception_scenes import _sweep, scene_config
    from marted.sim.world import Crater, World, _node_coords

    cfg = scene_config()
    x, y = 1.0, 1.9
    sx = x + cfg.rover.lidar_forward_m
    xs, ys = _node_coords(cfg)
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.wall_margin_m)
    false = 0
    for depth_m, ahead_m in ((0.045, 0.35), (0.05, 0.3), (0.06, 0.25), (0.06, 0.35)):
        dip = -depth_m * np.exp(-((xs[None, :] - sx - ahead_m) ** 2 + (ys[:, None] - y) ** 2) / (2 * 0.2 ** 2))
        for seed in range(3):
            det = detect_sweep(_sweep(cfg, World(cfg, dip), x, y, 0.0, seed), cfg.perception, region)
            false += sum(o.kind == "crater" for o in det.obstacles)
    assert false == 0
    for diameter_m, ahead_m in ((0.25, 0.45), (0.35, 0.45), (0.25, 0.55)):
        for seed in range(3):
            world = World.generate(cfg, seed).with_obstacles(craters=[Crater(sx + ahead_m, y, diameter_m, 0.05)])
            det = detect_sweep(_sweep(cfg, world, x, y, 0.0, seed), cfg.perception, region)
            assert any(o.kind == "crater" and math.hypot(o.x_m - sx - ahead_m, o.y_m - y) < 0.2 for o in det.obstacles)
