"""Crater cues of the default detector that read the whole grid: far walls, rim-shadow groups,
hidden bowls, and the crater obstacles themselves (steps 4-5).

From a low sensor a crater 2.5-3.5 m out shows little more than the top of its far wall, 1-3 cm
below the ground (thesis section 4.3 loses it there). Each cue here turns such weak evidence
into a crater only where several returns or several lines of sight agree; where nothing agrees
a hole in the ground returns stays hidden ground (grid UNKNOWN).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from marted.messages import FloatArray, Obstacle
from marted.perception.heightmap import EIGHT, CellGrid, Residuals
from marted.perception.params import REGION_EDGE_M, DetectParams
from marted.perception.result import Region


def label_sums(values: np.ndarray | None, labels: np.ndarray, n: int) -> FloatArray:
    """Sums of ``values`` (None: cell counts) over the cells of labels 1..n, as
    ``ndimage.sum_labels`` with index 1..n but in one bincount over the labelled cells."""
    m = labels > 0
    w = None if values is None else values[m].astype(np.float64)
    return np.bincount(labels[m], weights=w, minlength=n + 1)[1:].astype(np.float64)


def label_minima(values: np.ndarray, labels: np.ndarray, n: int) -> FloatArray:
    """Minimum of ``values`` over the cells of each label 1..n (every label has a cell)."""
    m = labels > 0
    out = np.full(n + 1, np.inf)
    np.minimum.at(out, labels[m], values[m])
    return out[1:]


def at_region_edge(grid: CellGrid, region: Region) -> np.ndarray:
    """Cells within ``REGION_EDGE_M`` of the region's edge: toward a wall's foot."""
    cx, cy = grid.centres()
    e = REGION_EDGE_M
    return ((cx[:, None] < region.x_min_m + e) | (cx[:, None] > region.x_max_m - e)
            | (cy[None, :] < region.y_min_m + e) | (cy[None, :] > region.y_max_m - e))


def far_walls(res: Residuals, near_rock: np.ndarray, rng_grid: FloatArray, params: DetectParams) -> np.ndarray:
    """Cells of connected groups of returns a centimetre or more below the ground, far out.

    A crater 2.5-3.5 m out shows only the top of its far wall, too shallow for
    ``crater_min_depth_m``; a group of several such returns is one (far out the ground's own
    noise leaves groups of 1-3, the attitude error broad groups only just below the edge depth).
    """
    far_wall = np.zeros(res.low_count.shape, dtype=bool)
    if params.far_wall_min_points <= 0:
        return far_wall
    far_out = (rng_grid >= params.far_wall_min_range_m) & (rng_grid <= params.shadow_max_range_m)
    wall_lab, n_wall = ndimage.label((res.low_count > 0) & ~near_rock & far_out, structure=EIGHT)
    if n_wall:
        cell = params.cell_m
        n_low = label_sums(res.low_count, wall_lab, n_wall)
        depth_low = label_sums(res.low_depth_m, wall_lab, n_wall)
        area = label_sums(None, wall_lab, n_wall) * cell * cell
        keep = (n_low >= params.far_wall_min_points) & (depth_low >= params.far_wall_min_mean_depth_m * n_low) \
            & (area <= params.far_wall_max_area_m2)
        far_wall = np.concatenate([[False], keep])[wall_lab]
    return far_wall


def rim_shadow_craters(rim_cells: np.ndarray, rim_starts: np.ndarray, count: np.ndarray, off_axis: np.ndarray,
                       low: np.ndarray, grid: CellGrid, region: Region | None, params: DetectParams) -> np.ndarray:
    """Cells of the rim-shadow stretches that several lines of sight agree on.

    One raised return before a gap happens on any terrain; a rim ridge casts one on every line
    crossing it. A stretch reaching the region's edge runs toward a wall's foot: a wall hides
    nothing. Half as many lines do when the stretch ends on returns below the ground (the top
    of the far wall, see ``bowl_edge_depth_m``): two cues of a bowl agreeing.
    """
    rim_mask = (rim_cells > 0) & (count == 0) & ~off_axis
    rim_lab, n_rim = ndimage.label(rim_mask, structure=EIGHT)
    if n_rim and region is not None:
        touching = np.unique(rim_lab[at_region_edge(grid, region) & rim_mask])
        rim_mask &= ~np.isin(rim_lab, touching[touching > 0])
        rim_lab, n_rim = ndimage.label(rim_mask, structure=EIGHT)
    if not n_rim:
        return np.zeros(count.shape, dtype=bool)
    lines = label_sums(rim_starts, rim_lab, n_rim)
    keep = np.concatenate([[False], lines >= params.rim_min_lines])
    weak = np.concatenate([[False], (lines >= (params.rim_min_lines + 1) // 2) & ~keep[1:]])
    if params.bowl_edge_cells > 0 and weak.any():
        grown_rim = ndimage.grey_dilation(rim_lab, footprint=EIGHT)
        n_low_rim = label_sums(low & (rim_lab == 0), grown_rim, n_rim)
        keep |= weak & np.concatenate([[False], n_low_rim >= params.bowl_edge_cells])
    return np.asarray(keep[rim_lab] & rim_mask)


def hidden_bowls(holes: np.ndarray, low: np.ndarray, count: np.ndarray, near_rock: np.ndarray,
                 rng_grid: FloatArray, grid: CellGrid, region: Region | None, params: DetectParams) -> np.ndarray:
    """Holes of hidden ground whose far edge sinks below the ground: shallow bowls far out.

    A bowl far out hides all but the top of its far wall; behind a crest of the undulations
    the returns resume at ground level instead. A hole against the region's edge, or next to a
    rock (its own shadow), is not closed on that side. Returns the bowl cells (hole and edge).
    """
    none = np.zeros(count.shape, dtype=bool)
    if params.bowl_edge_cells <= 0 or \
            int((low & ndimage.binary_dilation(holes, structure=EIGHT)).sum()) < params.bowl_edge_cells:
        return none
    hole_lab, n_hole = ndimage.label(holes, structure=EIGHT)
    if not n_hole:
        return none
    grown = ndimage.grey_dilation(hole_lab, footprint=EIGHT)
    # The far edge only (beyond the hole's mean range): there the far wall shows.
    hole_mean_m = label_sums(rng_grid, hole_lab, n_hole) / label_sums(None, hole_lab, n_hole)
    hole_range = np.concatenate([[0.0], hole_mean_m])
    edge = (hole_lab == 0) & (grown > 0) & (count > 0) & (rng_grid > hole_range[grown])
    if region is not None:
        touching = np.unique(hole_lab[at_region_edge(grid, region) & holes])
        low = low & ~np.isin(grown, touching[touching > 0])
    touching = np.unique(hole_lab[near_rock & holes])
    low = low & ~np.isin(grown, touching[touching > 0])
    n_edge = label_sums(edge, grown, n_hole)
    n_low = label_sums(edge & low, grown, n_hole)
    area = label_sums(holes, hole_lab, n_hole) * params.cell_m * params.cell_m
    keep = np.concatenate([[False], (n_low >= params.bowl_edge_cells)
                           & (n_low >= params.bowl_edge_fraction * n_edge)
                           & (area <= params.bowl_max_area_m2)])
    return np.asarray(keep[hole_lab] | (edge & low & keep[grown]))


def crater_obstacles(crater_mask: np.ndarray, below: np.ndarray, min_r_m: FloatArray, rim_ok: np.ndarray,
                     grid: CellGrid, params: DetectParams, shadow: np.ndarray | None = None
                     ) -> tuple[list[Obstacle], list[FloatArray], np.ndarray]:
    """Step 5 for craters: components seen by enough returns below the ground, or holding a
    hidden-crater cue (``rim_ok``). Returns (obstacles, footprints, accepted per label).

    Far out a small crater shows its far wall to one or two lines of sight only: fewer than
    ``min_cluster_points`` returns below the ground. Half as many count when the component also
    holds hidden ground (``shadow``) at least ``shadow_min_gap_m`` long: the near rim's shadow
    in front of the returns below the ground, two cues of one bowl agreeing (a stray return has
    ground returns in front of it; a crest's shadow ends on returns at ground level). Such a
    crater, like a hidden one, gives no trustworthy depth."""
    crater_lab, n_crater = ndimage.label(crater_mask, structure=EIGHT)
    accepted = np.zeros(n_crater + 1, dtype=bool)
    obstacles: list[Obstacle] = []
    footprints: list[FloatArray] = []
    if n_crater:
        nbelow = label_sums(below, crater_lab, n_crater)
        ncells = label_sums(None, crater_lab, n_crater)
        depth = label_minima(np.where(np.isfinite(min_r_m), min_r_m, 0.0), crater_lab, n_crater)
        rim_hits = label_sums(rim_ok, crater_lab, n_crater)
        shadowed = np.zeros(n_crater, dtype=bool)
        if shadow is not None:
            gap_cells = label_sums(shadow, crater_lab, n_crater)
            shadowed = (gap_cells >= round(params.shadow_min_gap_m / params.cell_m)) \
                & (nbelow >= (params.min_cluster_points + 1) // 2)
        for label in range(1, n_crater + 1):
            seen = nbelow[label - 1] >= params.min_cluster_points
            hidden = rim_hits[label - 1] > 0 or shadowed[label - 1]
            if not (seen or hidden) or ncells[label - 1] < 2:
                continue
            accepted[label] = True
            ci, cj = np.nonzero(crater_lab == label)
            cells_xy = grid.xy(ci, cj)
            depth_m = float(-depth[label - 1])
            if not seen:
                # Hidden behind its rim, the bowl gives no depth: assume the configured one
                # (default the deepest crater of the rules) so no planner tier drives through it.
                depth_m = max(depth_m, params.hidden_crater_depth_m)
            obstacles.append(_crater(cells_xy, depth_m, int(nbelow[label - 1]), grid.cell_m))
            footprints.append(cells_xy)
    return obstacles, footprints, accepted[crater_lab]


def _crater(cells_xy: FloatArray, depth_m: float, points: int, cell: float) -> Obstacle:
    lo = cells_xy.min(axis=0)
    hi = cells_xy.max(axis=0)
    size = float(max(hi[0] - lo[0], hi[1] - lo[1])) + cell
    c = cells_xy.mean(axis=0)
    return Obstacle("crater", float(c[0]), float(c[1]), size, depth_m, points)
