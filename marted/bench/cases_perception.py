"""Obstacle detection: seeded simulated scenes (shared with the tests and the campaign tool) and
the bench case ``perception.detect_sweep`` (a full sweep, at least 90 000 points, end to end).

The scenes follow thesis section 4.3: the sensor 0.35 m above the ground, one obstacle at a
given distance from the LIDAR on undulating terrain, rocks 85 / 115 / 150 mm high (twice as
wide as high, inside the 10-30 cm of the rules) and a crater 475 mm across and 150 mm deep. The
sweep's scans meet the ground evenly spaced in range
(:func:`marted.perception.sweep.ground_range_pitches`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from marted.bench import BenchCase
from marted.config import Config
from marted.messages import Cell, OccupancyGrid
from marted.perception.detect import detect_sweep
from marted.perception.result import Detection, Region, arena_region
from marted.perception.sweep import Sweep, configured_pitches

if TYPE_CHECKING:
    from marted.sim.world import World

THESIS_ROCK_HEIGHTS_M = (0.085, 0.115, 0.150)
THESIS_CRATER = (0.475, 0.150)  # diameter, depth
THESIS_DISTANCES_M = (0.5, 1.5, 2.5)
MATCH_M = 0.10  # layouts: a detection counts when its centre is this close to the truth


def detected_tolerance_m(truth: Truth) -> float:
    """Thesis table: "detected" when a detection of the right kind is centred on the obstacle
    (within its radius, and never looser than 100 mm is tight)."""
    return max(MATCH_M, truth.size_m / 2.0)


def scene_config(base: Config | None = None, rocks: int = 0, craters: int = 0) -> Config:
    """The detection campaign's scenes: the rim-shadow cue is on (see PerceptionConfig)."""
    cfg = base or Config().with_updates(perception={"rim_shadow_cue": True})
    return cfg.with_updates(sim={"terrain": {"rocks": rocks, "craters": craters}})


def sweep_pitches(config: Config) -> np.ndarray:
    """The daemon's sweep for ``config`` (``config.sass``: spacing, near/far, scans, order)."""
    return configured_pitches(config.sass, config.rover.lidar_height_m)


@dataclass(frozen=True)
class Truth:
    kind: str  # "rock" or "crater"
    x_m: float
    y_m: float
    size_m: float
    height_m: float


@dataclass(frozen=True)
class Scene:
    config: Config
    sweep: Sweep
    truth: tuple[Truth, ...]
    region: Region


def _sweep(config: Config, world: World, x_m: float, y_m: float, yaw_rad: float, seed: int) -> Sweep:
    from marted.sim.lidar_model import simulate_sweep

    rng = np.random.default_rng(10_000 + seed)
    pitches = [float(p) for p in sweep_pitches(config)]
    return Sweep.from_transforms(simulate_sweep(world, x_m, y_m, yaw_rad, pitches, rng, config))


def thesis_scene(kind: str, size_m: float, distance_m: float, seed: int, config: Config | None = None) -> Scene:
    """One thesis-test trial: ``kind`` "rock" (``size_m`` = height) or "crater" (``size_m`` =
    depth, 475 mm across) at ``distance_m`` from the LIDAR, bearing and terrain from ``seed``."""
    from marted.sim.world import Crater, Rock, World

    cfg = scene_config(config)
    rng = np.random.default_rng(seed)
    bx, by, yaw = 0.9, float(rng.uniform(1.4, 2.4)), float(rng.uniform(-0.3, 0.3))
    sx = bx + cfg.rover.lidar_forward_m * math.cos(yaw)
    sy = by + cfg.rover.lidar_forward_m * math.sin(yaw)
    bearing = yaw + float(rng.uniform(-0.5, 0.5))
    ox, oy = sx + distance_m * math.cos(bearing), sy + distance_m * math.sin(bearing)
    world = World.generate(cfg, seed)
    if kind == "rock":
        world = world.with_obstacles(rocks=[Rock(ox, oy, 2.0 * size_m, size_m)])
        truth = Truth("rock", ox, oy, 2.0 * size_m, size_m)
    else:
        world = world.with_obstacles(craters=[Crater(ox, oy, THESIS_CRATER[0], size_m)])
        truth = Truth("crater", ox, oy, THESIS_CRATER[0], size_m)
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.wall_margin_m)
    return Scene(cfg, _sweep(cfg, world, bx, by, yaw, seed), (truth,), region)


def empty_scene(seed: int, config: Config | None = None) -> Scene:
    """Obstacle-free undulating terrain, the rover somewhere in the first half of the arena."""
    from marted.sim.world import World

    cfg = scene_config(config)
    rng = np.random.default_rng(seed)
    x, y, yaw = float(rng.uniform(0.6, 3.0)), float(rng.uniform(0.8, 3.0)), float(rng.uniform(-0.7, 0.7))
    world = World.generate(cfg, seed)
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.wall_margin_m)
    return Scene(cfg, _sweep(cfg, world, x, y, yaw, seed), (), region)


def layout_scene(seed: int, config: Config | None = None) -> Scene:
    """A random full-arena layout (3 rocks, 2 craters in the obstacle zone, sizes per the rules),
    the rover at the end of the start zone looking down the arena."""
    from marted.sim.world import World

    cfg = scene_config(config, rocks=3, craters=2)
    rng = np.random.default_rng(seed)
    x, y, yaw = float(rng.uniform(0.7, 1.1)), float(rng.uniform(1.0, 2.8)), float(rng.uniform(-0.35, 0.35))
    world = World.generate(cfg, seed)
    truth = tuple([Truth("rock", r.x_m, r.y_m, r.diameter_m, r.height_m) for r in world.rocks]
                  + [Truth("crater", c.x_m, c.y_m, c.diameter_m, c.depth_m) for c in world.craters])
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.wall_margin_m)
    return Scene(cfg, _sweep(cfg, world, x, y, yaw, seed), truth, region)


def in_view(scene: Scene, truth: Truth, max_range_m: float = 3.0) -> bool:
    """Whether an obstacle's centre lies within ``max_range_m`` of the sensor, inside the
    sweep's ground footprint (a pitch sweep tilts the beams at azimuth ``a`` by only
    ``asin(sin(pitch) cos(a))``, so the nearest ground it reaches grows toward the sides), and
    not behind a rock nearer on the same line of sight."""
    sw = scene.sweep
    s = sw.sensor_xyz_m()
    dx, dy = truth.x_m - s[0], truth.y_m - s[1]
    r = math.hypot(dx, dy)
    heading = math.atan2(sw.rotations[0][1, 0], sw.rotations[0][0, 0])
    a = math.atan2(math.sin(math.atan2(dy, dx) - heading), math.cos(math.atan2(dy, dx) - heading))
    if r > max_range_m or abs(a) >= math.radians(75):
        return False
    steepest = math.asin(math.sin(float(np.max(sweep_pitches(scene.config)))) * math.cos(a))
    if r < s[2] / math.tan(steepest):
        return False
    # Hidden behind a rock nearer the sensor on (about) the same line of sight.
    for o in scene.truth:
        if o is truth or o.kind != "rock":
            continue
        ox, oy = o.x_m - s[0], o.y_m - s[1]
        along = (ox * dx + oy * dy) / r
        if 0 < along < r - truth.size_m / 2:
            off = abs(ox * dy - oy * dx) / r
            if off < o.size_m / 2 + truth.size_m / 4:
                return False
    return True


def matches(detection: Detection, truth: Truth, tolerance_m: float = MATCH_M) -> bool:
    """Whether an obstacle of the right kind has its centre within ``tolerance_m`` of the truth."""
    return any(o.kind == truth.kind and math.hypot(o.x_m - truth.x_m, o.y_m - truth.y_m) <= tolerance_m
               for o in detection.obstacles)


def false_obstacles(detection: Detection, truth: tuple[Truth, ...], clearance_m: float = 0.15) -> int:
    """Detections not near any true obstacle (beyond its radius plus ``clearance_m``)."""
    return sum(1 for o in detection.obstacles
               if not any(math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= t.size_m / 2 + clearance_m for t in truth))


def marked(grid: OccupancyGrid, truth: Truth) -> bool:
    """Whether the grid cell under the obstacle's centre holds its class."""
    r, c = grid.cell_of(truth.x_m, truth.y_m)
    want = Cell.CONVEX if truth.kind == "rock" else Cell.CONCAVE
    return 0 <= r < grid.shape[0] and 0 <= c < grid.shape[1] and int(grid.cells[r, c]) == want


def thesis_table(method: str, seeds: int, first_seed: int = 0) -> dict[str, dict[float, float]]:
    """Detection rate per obstacle and distance: {"rock 85 mm": {0.5: 1.0, ...}, ...}."""
    table: dict[str, dict[float, float]] = {}
    cases = [("rock", h, f"rock {round(h * 1000)} mm") for h in THESIS_ROCK_HEIGHTS_M]
    cases.append(("crater", THESIS_CRATER[1], f"crater {round(THESIS_CRATER[0] * 1000)} mm"))
    for kind, size, label in cases:
        row = {}
        for d in THESIS_DISTANCES_M:
            hits = 0
            for seed in range(first_seed, first_seed + seeds):
                scene = thesis_scene(kind, size, d, seed)
                det = detect_sweep(scene.sweep, scene.config.perception, scene.region, method)
                hits += matches(det, scene.truth[0], detected_tolerance_m(scene.truth[0]))
            row[d] = hits / seeds
        table[label] = row
    return table


def format_table(title: str, table: dict[str, dict[float, float]]) -> str:
    lines = [title, f"{'obstacle':16s}" + "".join(f"{d:>9.1f} m" for d in THESIS_DISTANCES_M)]
    for label, row in table.items():
        lines.append(f"{label:16s}" + "".join(f"{100 * row[d]:>9.0f} %" for d in THESIS_DISTANCES_M))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Bench
# ---------------------------------------------------------------------------------------------


def _setup_sweep(method: str) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        from marted.arena import ArenaMap
        from marted.perception.grid import arena_grid, mark_detection

        scene = layout_scene(3)  # the daemon's sweep (config.sass): about 91 000 points
        n = int(np.isfinite(scene.sweep.ranges_m).sum())
        if n < 90_000:
            raise RuntimeError(f"bench sweep has only {n} points; it must have at least 90 000")
        pc = scene.config.perception
        base = arena_grid(ArenaMap.from_config(scene.config.arena), pc.grid_resolution_m)

        def run() -> object:
            det = detect_sweep(scene.sweep, pc, scene.region, method)
            return mark_detection(base, det)

        run()  # JIT warm-up
        return run

    return setup


CASES: list[BenchCase] = [
    BenchCase("perception.detect_sweep", "ms", _setup_sweep("default"), repeats=50, goal=15.0,
              note="default pipeline, the configured 100-scan sweep (>= 90 000 points): assembly, detection, grid"),
    BenchCase("perception.detect_sweep_thesis", "ms", _setup_sweep("thesis"), repeats=20,
              note="thesis pipeline (voxel, RANSAC tiles, Euclidean clusters) on the same sweep"),
]
