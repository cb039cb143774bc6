"""The default obstacle detector: height map, robust ground surface, and crater shadows.

It keeps the thesis' idea (chapter 4: ground out, what stands out is an obstacle) and fixes what
section 4.3 reports: the 85 mm rock lost at 1.5 m, small rocks and craters lost at 2.5 m, and a
crater's far rim cut by a tile edge marked as a rock. The stages, each a function with a typed
result: (1) a 50 mm height map and (2) a smooth robust ground with no tiles
(:mod:`~marted.perception.heightmap`); (3) every point's residual to the ground under it, so 45 /
25 mm thresholds hold on undulating terrain; (4) crater shadows along the lines of sight
(:mod:`~marted.perception.shadows`, :mod:`~marted.perception.rim`,
:mod:`~marted.perception.craters`): a low sensor sees little of a crater but the beams that pass
under the ground, its far wall and the shadow of its rim; (5) rocks and craters as 8-connected
components. A rock is seen only from the front: its centre lies half its visible width behind
its front edge. Long gaps of ground returns with no crater cue are hidden ground (UNKNOWN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from marted.config import PerceptionConfig
from marted.messages import FloatArray, Obstacle
from marted.perception.craters import crater_obstacles, far_walls, hidden_bowls, label_sums, rim_shadow_craters
from marted.perception.heightmap import (
    EIGHT,
    CellGrid,
    HeightMap,
    Residuals,
    fit_ground,
    height_map,
    no_return_cells,
    residuals,
)
from marted.perception.params import (
    BEARING_BINS,
    GAP_MAX_M,
    GAP_MIN_RANGE_M,
    NEAR_EDGE_DEPTH_FACTOR,
    NEAR_EDGE_M,
    NEAR_EDGE_RANGE_M,
    SHADOW_WALK_M,
    DetectParams,
)
from marted.perception.result import Detection, Region, checked_cloud
from marted.perception.rim import rim_shadows
from marted.perception.shadows import gap_shadow, near_edge_shallow, nearest_by_bearing, scan_lines, shadow_walk
from marted.perception.sweep import Sweep


@dataclass(frozen=True, slots=True)
class Rocks:
    """Rock stage: the rocks, their footprints, and the masks the crater stages read."""

    obstacles: list[Obstacle]
    footprints: list[FloatArray]
    rock_mask: np.ndarray  # cells with points above rock height
    near_rock: np.ndarray  # within crater_rock_clearance_m of a kept rock


@dataclass(frozen=True, slots=True)
class CraterEvidence:
    """What says "crater" per cell, after the rock clearance and the range limit."""

    below: np.ndarray  # points below crater depth
    void: np.ndarray  # crossed below the ground by a beam
    far_wall: np.ndarray  # groups of far-wall returns (:func:`~marted.perception.craters.far_walls`)
    low: np.ndarray  # a return bowl_edge_depth_m or more below the ground
    rng_grid_m: FloatArray  # horizontal range of every cell from the sensor


@dataclass(frozen=True, slots=True)
class HiddenGround:
    """Long gaps of ground returns on a line of sight, and where hidden-crater cues may count."""

    gap: np.ndarray  # empty cells inside such a gap
    rockish: np.ndarray  # rock cells and their neighbours (a gap starting there is the rock's shadow)
    off_axis: np.ndarray  # beyond hidden_max_bearing_deg of an ordered sweep's heading
    dust: np.ndarray  # where beams stopped by dust would have met the ground, and their neighbours


@dataclass(frozen=True, slots=True)
class CraterCells:
    """Cells of craters before grouping, and those holding a hidden-crater cue."""

    mask: np.ndarray
    hidden: np.ndarray


def _rocks(pts: FloatArray, res: Residuals, grid: CellGrid, params: DetectParams,
           sensor_xyz_m: tuple[float, float, float]) -> Rocks:
    """Components of cells with points above the ground; fewer than ``min_cluster_points`` is dust."""
    rock_mask = res.above > 0
    rock_lab, n_rock = ndimage.label(rock_mask, structure=EIGHT)
    obstacles: list[Obstacle] = []
    footprints: list[FloatArray] = []
    rock_kept = np.zeros(rock_mask.shape, dtype=bool)
    near_rock = np.zeros(rock_mask.shape, dtype=bool)
    if n_rock:
        pi, pj = grid.cells_of(pts)
        high = res.resid_m > params.rock_min_height_m
        lab_of_high = rock_lab[pi[high], pj[high]]
        high_pts = pts[high]
        high_res = res.resid_m[high]
        sums = label_sums(res.above, rock_lab, n_rock)
        for label in range(1, n_rock + 1):
            if sums[label - 1] < params.min_cluster_points:
                continue  # dust or a stray return
            sel = lab_of_high == label
            ci, cj = np.nonzero(rock_lab == label)
            obstacles.append(_rock(high_pts[sel], high_res[sel], sensor_xyz_m))
            footprints.append(grid.xy(ci, cj))
            rock_kept[ci, cj] = True
        # Next to a rock the ground fit is least sure (its flanks pass for ground where the
        # returns are sparse), so returns below it there are no crater evidence.
        reach = round(params.crater_rock_clearance_m / params.cell_m)
        if reach > 0 and rock_kept.any():
            near_rock = ndimage.maximum_filter(rock_kept, size=2 * reach + 1, mode="constant", cval=0)
    return Rocks(obstacles, footprints, rock_mask, near_rock)


def _crater_evidence(pts: FloatArray, near: FloatArray, hm: HeightMap, res: Residuals, rocks: Rocks,
                     params: DetectParams, sensor_xyz_m: tuple[float, float, float]) -> CraterEvidence:
    """Returns below the ground count as crater evidence away from rocks and, beyond
    ``crater_max_range_m``, not at all: at grazing incidence the attitude error (a few tenths of
    a degree: 15 mm at 3.5 m) moves the ground by as much as a shallow crater's depth. At the
    data's near edge (``NEAR_EDGE_M``, the sweep's lowest lines) the ground is extrapolated: a return counts there only
    ``NEAR_EDGE_DEPTH_FACTOR`` times as deep."""
    g = hm.grid
    cx, cy = g.centres()
    rng_grid = np.hypot(cx[:, None] - sensor_xyz_m[0], cy[None, :] - sensor_xyz_m[1])
    keep = ~rocks.near_rock & ~(rng_grid > params.crater_max_range_m)
    depth = params.crater_min_depth_m
    edge = near_edge_shallow(pts, res.resid_m, sensor_xyz_m[0], sensor_xyz_m[1], near, NEAR_EDGE_M,
                             NEAR_EDGE_RANGE_M, depth, NEAR_EDGE_DEPTH_FACTOR * depth, g.ox_m, g.oy_m,
                             g.cell_m, g.nx, g.ny)
    below = np.where(keep, res.below - edge, 0)
    void = res.void & keep
    far_wall = far_walls(res, rocks.near_rock, rng_grid, params)
    # A centimetre or more below the ground: the top of a far wall seen from afar.
    low = (hm.count > 0) & (res.min_r_m < -params.bowl_edge_depth_m) & keep
    return CraterEvidence(below, void, far_wall, low, rng_grid)


def _hidden_ground(hm: HeightMap, G: FloatArray, rocks: Rocks, rng_grid_m: FloatArray, params: DetectParams,
                   sensor_xyz_m: tuple[float, float, float], sweep: Sweep | None,
                   ground_z_m: float) -> tuple[HiddenGround, tuple[FloatArray, float, float]]:
    """Hidden ground: behind a crater's near rim, or behind a crest of the undulations. From a
    0.35 m sensor the two look alike, so a gap alone is not a crater. Hidden craters count only
    within ``hidden_max_bearing_deg`` of an ordered sweep's heading: further to the side its
    lines meet the ground obliquely, far apart, with the attitude error magnified. Ground behind
    a dust cloud was not seen: no crater cue counts there."""
    g = hm.grid
    sx, sy, _ = sensor_xyz_m
    rockish = ndimage.binary_dilation(rocks.rock_mask, structure=EIGHT)
    lines, hx, hy = scan_lines(sweep, ground_z_m) if sweep is not None else (np.zeros(0), 1.0, 0.0)
    gap = gap_shadow(hm.count, rockish, g.ox_m, g.oy_m, g.cell_m, sx, sy, GAP_MIN_RANGE_M,
                     params.shadow_max_range_m, params.shadow_min_gap_m, GAP_MAX_M, lines, hx, hy)
    if sweep is not None and lines.size:
        cx, cy = g.centres()
        along = (cx[:, None] - sx) * hx + (cy[None, :] - sy) * hy
        off_axis = along < np.cos(np.radians(params.hidden_max_bearing_deg)) * rng_grid_m
    else:
        off_axis = np.zeros(hm.count.shape, dtype=bool)
    dust = np.zeros(hm.count.shape, dtype=bool)
    if sweep is not None and sweep.occluded is not None:
        rays = sweep.occluded_rays()
        if rays[0].shape[0]:
            dust = ndimage.binary_dilation((no_return_cells(rays, G, g, params.max_range_m) > 0) & (hm.count == 0),
                                           structure=EIGHT)
    return HiddenGround(gap, rockish, off_axis, dust), (lines, hx, hy)


def _crater_cells(near: FloatArray, hm: HeightMap, G: FloatArray, ev: CraterEvidence, params: DetectParams,
                  sensor_xyz_m: tuple[float, float, float],
                  missing_rays: tuple[FloatArray, FloatArray] | None, dust: np.ndarray) -> np.ndarray:
    """Cells with points below the ground, crossed below it by a beam, or of a far wall, then
    the empty cells between them and the near rim; lost beams where the ground should be extend
    such a crater (never start one: dust and absorbing patches lose single beams anywhere).
    Neither reaches into ground hidden by dust (``dust``): a beam lost there died in the cloud."""
    g = hm.grid
    seeds = (ev.below > 0) | ev.void | ev.far_wall
    mask = shadow_walk(seeds, hm.count, g.ox_m, g.oy_m, g.cell_m,
                       sensor_xyz_m[0], sensor_xyz_m[1], SHADOW_WALK_M, near)
    mask = (mask & ~dust) | seeds
    if missing_rays is not None and missing_rays[0].shape[0] > 0:
        shadow = (no_return_cells(missing_rays, G, g, params.max_range_m) > 0) & (hm.count == 0) & ~dust
        mask = ndimage.binary_propagation(mask, structure=EIGHT, mask=mask | shadow)
    return np.asarray(mask)


def _hidden_craters(mask: np.ndarray, hm: HeightMap, G: FloatArray, ev: CraterEvidence, rocks: Rocks,
                    hidden: HiddenGround, params: DetectParams, region: Region | None,
                    sweep: Sweep | None) -> CraterCells:
    """Craters hidden behind their rim: rim shadows of an ordered sweep
    (:mod:`~marted.perception.rim`), then hidden bowls in what is left of the hidden ground."""
    g = hm.grid
    rim_ok = ev.far_wall.copy()  # a crater found by its far wall alone is a hidden crater
    mask = mask.copy()
    if sweep is not None and params.rim_shadow_cue:
        box = (-np.inf, np.inf, -np.inf, np.inf) if region is None else \
            (region.x_min_m, region.x_max_m, region.y_min_m, region.y_max_m)
        rim_cells, rim_starts = rim_shadows(
            sweep.rotations, sweep.positions_m, sweep.angles_rad, sweep.ranges_m, G, g.ox_m, g.oy_m, g.cell_m,
            g.block_m, hidden.rockish | rocks.near_rock | hidden.dust, params.rim, box, (ev.below > 0) | ev.void,
            sweep.occluded_mask())
        rim_ok |= rim_shadow_craters(rim_cells, rim_starts, hm.count, hidden.off_axis, ev.low, g, region, params)
        mask |= rim_ok
    holes = hidden.gap & ~mask & ~hidden.off_axis
    # A hole touching ground hidden by dust is not closed there (as next to a rock).
    bowl = hidden_bowls(holes, ev.low, hm.count, rocks.near_rock | hidden.dust, ev.rng_grid_m, g, region, params)
    return CraterCells(mask | bowl, rim_ok | bowl)


def detect_default(points_m: FloatArray, config: PerceptionConfig | DetectParams,
                   sensor_xyz_m: tuple[float, float, float], region: Region | None = None,
                   missing_rays: tuple[FloatArray, FloatArray] | None = None, ground_z_m: float = 0.0,
                   sweep: Sweep | None = None) -> Detection:
    """Rocks and craters in a cloud (arena frame or the CLI's cloud frame, z up).

    ``missing_rays`` (origins, unit directions) are the beams of an ordered sweep that returned
    nothing; ``sweep`` is the ordered sweep the cloud came from (rim shadows). Raises
    :class:`~marted.perception.result.NoGroundError` when there is no ground to compare with.
    """
    params = config if isinstance(config, DetectParams) else DetectParams.from_config(config)
    # Floats whatever the caller passed: integer coordinates are other numba signatures.
    sensor_xyz_m = (float(sensor_xyz_m[0]), float(sensor_xyz_m[1]), float(sensor_xyz_m[2]))
    pts, n_in, rejected = checked_cloud(points_m, sensor_xyz_m, params.max_range_m, region)
    hm = height_map(pts, params)
    # The low-block refit is for bare clouds, whose far craters show only the far-wall cue; on
    # ordered sweeps (rim shadows, lost beams) it grew a true crater by 140 false cells in a
    # mission sweep (world 51), so they keep the single fit.
    G = fit_ground(hm, params, ground_z_m, n_in, rejected, refit_low=sweep is None)
    res = residuals(pts, G, hm.grid, params, sensor_xyz_m)
    rocks = _rocks(pts, res, hm.grid, params, sensor_xyz_m)
    near = nearest_by_bearing(pts, sensor_xyz_m[0], sensor_xyz_m[1], BEARING_BINS)
    ev = _crater_evidence(pts, near, hm, res, rocks, params, sensor_xyz_m)
    hidden, _ = _hidden_ground(hm, G, rocks, ev.rng_grid_m, params, sensor_xyz_m, sweep, ground_z_m)
    mask = _crater_cells(near, hm, G, ev, params, sensor_xyz_m, missing_rays, hidden.dust)
    cells = _hidden_craters(mask, hm, G, ev, rocks, hidden, params, region, sweep)
    craters, crater_fps, accepted = crater_obstacles(cells.mask, ev.below, res.min_r_m, cells.hidden, hm.grid,
                                                     params, hidden.gap)
    g = hm.grid
    unknown = g.xy(*np.nonzero(hidden.gap & ~accepted))
    # Plain ground: a cell one cell away from anything that could be an obstacle, so a rim or a
    # rock's edge is never called ground.
    suspect = ndimage.binary_dilation(rocks.rock_mask | cells.mask | hidden.gap | (res.below > 0) | ev.void,
                                      structure=EIGHT)
    ground = g.xy(*np.nonzero((hm.count > 0) & ~suspect))
    return Detection(
        method="default",
        obstacles=tuple(rocks.obstacles + craters),
        footprints_xy_m=tuple(rocks.footprints + crater_fps),
        points_in=n_in,
        points_rejected=rejected,
        points_used=int(pts.shape[0]),
        sensor_xyz_m=(float(sensor_xyz_m[0]), float(sensor_xyz_m[1]), float(sensor_xyz_m[2])),
        unknown_xy_m=unknown,
        ground_xy_m=ground,
    )


def detect(points_m: FloatArray, config: PerceptionConfig | DetectParams, sensor_xyz_m: tuple[float, float, float],
           region: Region | None = None, missing_rays: tuple[FloatArray, FloatArray] | None = None,
           sweep: Sweep | None = None) -> Detection:
    """Detect in a cloud (``sweep``: the ordered sweep it came from, when there is one)."""
    return detect_default(points_m, config, sensor_xyz_m, region, missing_rays, sweep=sweep)


def detect_sweep(sweep: Sweep, config: PerceptionConfig | DetectParams, region: Region | None = None) -> Detection:
    """Assemble an ordered sweep and detect, with its lost beams and its scan order."""
    return detect(sweep.cloud(), config, sweep.sensor_xyz_m(), region, sweep.missing_rays(), sweep)


def _rock(points: FloatArray, heights: FloatArray, sensor: tuple[float, float, float]) -> Obstacle:
    s = np.array(sensor[:2])
    rel = points[:, :2] - s
    c = rel.mean(axis=0)
    norm = float(np.hypot(c[0], c[1]))
    u = c / norm if norm > 1e-6 else np.array([1.0, 0.0])
    w = np.array([-u[1], u[0]])
    along = rel @ u
    lateral = rel @ w
    half_w = 0.5 * float(lateral.max() - lateral.min())
    # Seen from the front only: the centre lies about one visible half-width behind the front edge.
    centre = s + u * (float(along.min()) + half_w) + w * 0.5 * float(lateral.max() + lateral.min())
    size = max(2.0 * half_w, float(along.max() - along.min()))
    return Obstacle("rock", float(centre[0]), float(centre[1]), size, float(heights.max()), int(points.shape[0]))
