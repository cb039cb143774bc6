"""Seeded simulated detection scenes and their scoring, shared by the bench, the tests and the
campaign tool.

The scenes follow thesis section 4.3: the sensor 0.35 m above the ground, one obstacle at a
given distance from the LIDAR on undulating terrain, rocks 85 / 115 / 150 mm high (twice as
wide as high, inside the 10-30 cm of the rules) and a crater 475 mm across and 150 mm deep. The
sweep's scans meet the ground evenly spaced in range
(:func:`marted.perception.sweep.ground_range_pitches`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from marted.bench.peers.thesis_detector import detect_sweep_by_method
from marted.config import Config
from marted.messages import Cell, OccupancyGrid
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
    """The detection scenes' configuration: ``base`` (default: what ``Config()`` ships, so the
    campaign measures the daemon's detector) with the terrain's own obstacles replaced."""
    cfg = base or Config()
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


# Estimate errors of the daemon's sweep assembly in simulated missions: the AHRS roll and pitch,
# the tracked heading and position. The gimbal levels the scan plane with the estimated
# attitude and the sweep is assembled with it, body z taken as 0 (``pose_interpolator``).
MISSION_TILT_ERROR_RAD = math.radians(0.25)
MISSION_YAW_ERROR_RAD = math.radians(0.3)
MISSION_POSITION_ERROR_M = 0.02


def gimbal_pitch_schedule(config: Config, offsets_rad: np.ndarray, roll_est_rad: float, pitch_est_rad: float,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) gimbal angles the servos actually hold at each scan of a daemon sweep.

    As :meth:`marted.daemon.Daemon.sweep` runs it: the first offset, 0.3 s to settle, then one
    offset per scan period (25 ms) sent to the servos at once, and ``SWEEP_TAIL_SCANS`` more
    scans at the last offset while the servos catch up; the scans' phase is random (``rng``).
    The servo model is the simulator's (:class:`marted.sim.servo_model.GimbalServos`: constant
    slew rate, deadband), so steps below the deadband far out are not taken and the servos
    trail the large steps near the rover. (Sent only by the 100 ms gimbal task, as an earlier
    daemon did, a quarter of the offsets were reached; sweeps then had scan lines 15-20 cm
    apart far out, which hidden-ground cues read as crater shadows.)
    """
    from marted.attitude.sass import solve
    from marted.sim.servo_model import GimbalServos
    from marted.sweeps import SWEEP_TAIL_SCANS

    scan_s = 0.025
    settle_s = 0.3
    servos = GimbalServos(config.gimbal, 0.0)
    g_roll, g_pitch = solve(roll_est_rad, pitch_est_rad, 0.0, float(offsets_rad[0]))
    servos.command(0.0, g_roll, g_pitch)
    n = offsets_rad.size + SWEEP_TAIL_SCANS
    scan_t = settle_s + float(rng.uniform(0.0, scan_s)) + scan_s * np.arange(n)
    command_t = settle_s + scan_s * np.arange(offsets_rad.size)
    rolls, pitches = np.empty(n), np.empty(n)
    k = 0
    for t, offset in zip(command_t, offsets_rad, strict=True):
        # Scans before this command see the servos as the previous one left them.
        while k < n and scan_t[k] < t:
            rolls[k], pitches[k] = servos.angles_at(float(scan_t[k]))
            k += 1
        g_roll, g_pitch = solve(roll_est_rad, pitch_est_rad, 0.0, float(offset))
        servos.command(float(t), g_roll, g_pitch)
    while k < n:
        rolls[k], pitches[k] = servos.angles_at(float(scan_t[k]))
        k += 1
    return rolls, pitches


def mission_scene(seed: int, config: Config | None = None) -> Scene:
    """One sweep as the daemon takes it during a mission (seeded).

    The default generated world (its rocks and craters), the rover settled on the terrain
    (pitched and rolled as :class:`marted.sim.rover.RoverBody` puts it) at a random pose in the
    start and obstacle zones (x 0.5-4.5 m, heading toward the mining end +-60 deg, clear of
    every obstacle), the SASS levelling the scan plane with an attitude estimate off by a few
    tenths of a degree, the daemon's sweep offsets as the servos reach them
    (:func:`gimbal_pitch_schedule`: a new command every 100 ms, the deadband), and the scans
    assembled as :meth:`marted.daemon.Daemon.sweep` does: estimated pose and attitude, the
    gimbal angles at each scan, body z = 0.
    """
    from marted.geometry import sensor_transform
    from marted.sim.lidar_model import apply_sensor_model, step_angles_rad
    from marted.sim.rover import RoverBody
    from marted.sim.world import World

    cfg = config or Config()
    world = World.generate(cfg, seed)
    rng = np.random.default_rng(30_000 + seed)
    rv = cfg.rover
    half_diag = 0.5 * math.hypot(rv.length_m, rv.width_m)
    obstacles = [(r.x_m, r.y_m, r.diameter_m / 2) for r in world.rocks] + \
        [(c.x_m, c.y_m, 0.65 * c.diameter_m) for c in world.craters]
    for _ in range(1000):
        x, y = float(rng.uniform(0.5, 4.5)), float(rng.uniform(0.5, cfg.arena.width_m - 0.5))
        yaw = float(rng.uniform(-math.pi / 3, math.pi / 3))
        if all(math.hypot(x - ox, y - oy) > r + half_diag for ox, oy, r in obstacles):
            break
    else:  # pragma: no cover - the obstacle zone is mostly free
        raise RuntimeError(f"no free rover pose in world {seed}")
    body = RoverBody(rv, world, x, y, yaw, 0.0, np.random.default_rng(seed)).state
    e_roll, e_pitch = (float(v) for v in rng.normal(0.0, MISSION_TILT_ERROR_RAD, 2))
    e_yaw = float(rng.normal(0.0, MISSION_YAW_ERROR_RAD))
    e_x, e_y = (float(v) for v in rng.normal(0.0, MISSION_POSITION_ERROR_M, 2))
    roll_est, pitch_est = body.roll_rad + e_roll, body.pitch_rad + e_pitch
    g_rolls, g_pitches = gimbal_pitch_schedule(cfg, sweep_pitches(cfg), roll_est, pitch_est, rng)

    a = step_angles_rad()
    local = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    true_R, true_p, est_R, est_p = [], [], [], []
    for g_roll, g_pitch in zip(g_rolls, g_pitches, strict=True):
        R, p = sensor_transform(body.x_m, body.y_m, body.z_m, body.roll_rad, body.pitch_rad, body.yaw_rad,
                                float(g_roll), float(g_pitch), rv.lidar_forward_m, rv.lidar_height_m)
        Re, pe = sensor_transform(x + e_x, y + e_y, 0.0, roll_est, pitch_est, yaw + e_yaw,
                                  float(g_roll), float(g_pitch), rv.lidar_forward_m, rv.lidar_height_m)
        true_R.append(R)
        true_p.append(p)
        est_R.append(Re)
        est_p.append(pe)
    Rs, ps = np.stack(true_R), np.stack(true_p)
    dirs = np.einsum("kab,nb->kna", Rs, local).reshape(-1, 3)
    t_true = world.scene.cast(np.repeat(ps, a.size, axis=0), dirs, cfg.sim.lidar.max_range_m + 1.0)
    t_true = t_true.reshape(len(true_R), a.size)
    lidar_rng = np.random.default_rng(10_000 + seed)
    scans = []
    for k in range(len(true_R)):
        ranges, codes = apply_sensor_model(t_true[k], lidar_rng, cfg.sim.lidar)
        scans.append((est_R[k], est_p[k], ranges, codes))
    truth = tuple([Truth("rock", r.x_m, r.y_m, r.diameter_m, r.height_m) for r in world.rocks]
                  + [Truth("crater", c.x_m, c.y_m, c.diameter_m, c.depth_m) for c in world.craters])
    # The daemon's sweep region (marted.daemon: 0.15 m inside the walls).
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, 0.15)
    return Scene(cfg, Sweep.from_transforms(scans), truth, region)


@dataclass(frozen=True)
class MissionFalse:
    """False marks of one mission sweep: detections away from every true obstacle and wall,
    and CONCAVE cells more than the clearance outside every true crater's rim."""

    obstacles: int
    concave_cells: int
    largest_concave_blob: int


def mission_false(scene: Scene, detection: Detection, grid: OccupancyGrid,
                  clearance_m: float = 0.15) -> MissionFalse:
    """Count the false marks of a mission sweep against the world's truth.

    A detection is false when no cell of its footprint lies within ``clearance_m`` of a true
    obstacle's edge (its radius; a crater's rim reaches 1.3 radii) or of a wall's inner face.
    """
    arena = scene.config.arena
    bad = 0
    for fp in detection.footprints_xy_m:
        near = np.zeros(fp.shape[0], dtype=bool)
        for t in scene.truth:
            reach = t.size_m / 2 * (1.3 if t.kind == "crater" else 1.0) + clearance_m
            near |= np.hypot(fp[:, 0] - t.x_m, fp[:, 1] - t.y_m) <= reach
        near |= (fp[:, 0] <= clearance_m) | (fp[:, 0] >= arena.length_m - clearance_m)
        near |= (fp[:, 1] <= clearance_m) | (fp[:, 1] >= arena.width_m - clearance_m)
        bad += not near.any()
    rows, cols = np.nonzero(grid.cells == Cell.CONCAVE)
    x = grid.origin_x_m + (cols + 0.5) * grid.resolution_m
    y = grid.origin_y_m + (rows + 0.5) * grid.resolution_m
    false = np.ones(x.shape[0], dtype=bool)
    for t in scene.truth:
        if t.kind == "crater":
            false &= np.hypot(x - t.x_m, y - t.y_m) > t.size_m / 2 + clearance_m
    mask = np.zeros(grid.cells.shape, dtype=bool)
    mask[rows[false], cols[false]] = True
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    largest = int(np.bincount(lab.ravel())[1:].max()) if n else 0
    return MissionFalse(bad, int(false.sum()), largest)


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
                det = detect_sweep_by_method(method, scene.sweep, scene.config.perception, scene.region)
                hits += matches(det, scene.truth[0], detected_tolerance_m(scene.truth[0]))
            row[d] = hits / seeds
        table[label] = row
    return table


def format_table(title: str, table: dict[str, dict[float, float]]) -> str:
    lines = [title, f"{'obstacle':16s}" + "".join(f"{d:>9.1f} m" for d in THESIS_DISTANCES_M)]
    for label, row in table.items():
        lines.append(f"{label:16s}" + "".join(f"{100 * row[d]:>9.0f} %" for d in THESIS_DISTANCES_M))
    return "\n".join(lines)
