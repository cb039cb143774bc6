"""Fallback tiers: the inflated grids and cell costs each A* run searches over.

The thesis ran A* up to three times with differing obstacle traversal when the goal was boxed
in (chapter 5). Tier 1: convex and concave cells are obstacles, full safety margin. Tier 2: the
same obstacles, the margin scaled by ``tier2_margin_scale`` (the body radius never shrinks: a
smaller one would plan a collision). Tier 3: as tier 2, but concave cells of known depth
shallower than the wheel clearance are crossed at ``tier3_concave_cost`` per metre; concave
cells of unknown depth stay obstacles. The walls keep tier 1's margin in every tier: their place
is known, and a lower tier squeezes past detected obstacles, never closer to a wall.

Unknown cells are traversable at ``unknown_cost_factor`` per metre by default (the obstacle
area is only partly visible from the start and the rover replans after every sweep, so
blocking them would close the mining area until seen); ``unknown_policy = "blocked"`` treats
them as convex. Each tier's free sets contain the previous tier's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid
from marted.planning.inflate import cached_spans, forward_radius_m, inflate, kernel_reach, turn_radius_m
from marted.planning.lattice import DIAGONAL, STRAIGHT

BoolArray = npt.NDArray[np.bool_]
Int64Array = npt.NDArray[np.int64]

TIERS = (1, 2, 3)
_CONVEX = int(Cell.CONVEX)
_CONCAVE = int(Cell.CONCAVE)
_UNKNOWN = int(Cell.UNKNOWN)


@dataclass(frozen=True, slots=True)
class TierMaps:
    """What one A* run searches over (all arrays ``[row, col]``, never modified once built:
    maps patched from these may share the arrays a change did not touch)."""

    tier: int
    forward_radius_m: float
    turn_radius_m: float
    obstacle: BoolArray  # cells inflated as obstacles in this tier
    shallow: BoolArray  # concave cells crossed at a cost (tier 3 only; else all False)
    shallow_zone: BoolArray  # cells whose Forward footprint touches a shallow concave cell
    forward_free: BoolArray
    turn_free: BoolArray
    cost_straight: Int64Array
    cost_diag: Int64Array


def tier_radii(tier: int, rover: RoverConfig, planning: PlanningConfig) -> tuple[float, float]:
    """(forward radius, turn radius) in metres for a tier."""
    margin = planning.margin_m if tier == 1 else planning.margin_m * planning.tier2_margin_scale
    return (forward_radius_m(rover.width_m, margin),
            turn_radius_m(rover.length_m, rover.width_m, planning.turn_radius, margin))


def tier_masks(grid: OccupancyGrid, tier: int, rover: RoverConfig,
               planning: PlanningConfig) -> tuple[BoolArray, BoolArray, BoolArray]:
    """(obstacle, shallow concave, unknown-at-a-cost) masks for a tier."""
    return _masks(grid.cells, grid.depth_m, tier, rover, planning)


def _masks(cells: npt.NDArray[np.uint8], depth_m: npt.NDArray[np.float64] | None, tier: int,
           rover: RoverConfig, planning: PlanningConfig) -> tuple[BoolArray, BoolArray, BoolArray]:
    """:func:`tier_masks` of any block of cells (each cell's class depends on that cell alone)."""
    convex = cells == Cell.CONVEX
    concave = cells == Cell.CONCAVE
    unknown = cells == Cell.UNKNOWN
    shallow = np.zeros(cells.shape, dtype=np.bool_)
    if tier == 3 and depth_m is not None:
        with np.errstate(invalid="ignore"):
            # A crater's depth in the grid is the deepest point the LIDAR saw: from a 0.35 m
            # sensor that is a lower bound, so tier 3 crosses only where the depth times a
            # safety factor is still shallower than the wheel clearance.
            depth = depth_m * planning.tier3_depth_safety_factor
            shallow = concave & np.isfinite(depth) & (depth < rover.wheel_clearance_m)
    obstacle = convex | (concave & ~shallow)
    if planning.unknown_policy == "blocked":
        obstacle = obstacle | unknown
        unknown = np.zeros(cells.shape, dtype=np.bool_)
    return obstacle, shallow, unknown


def _costs(unknown: BoolArray, shallow_zone: BoolArray, planning: PlanningConfig) -> tuple[Int64Array, Int64Array]:
    factor = np.ones(unknown.shape, dtype=np.float64)
    factor[unknown] = planning.unknown_cost_factor
    np.maximum(factor, np.where(shallow_zone, planning.tier3_concave_cost, 1.0), out=factor)
    return (np.rint(STRAIGHT * factor).astype(np.int64), np.rint(DIAGONAL * factor).astype(np.int64))


def build_tier_maps(grid: OccupancyGrid, tier: int, rover: RoverConfig, planning: PlanningConfig,
                    previous: TierMaps | None = None,
                    windows: list[tuple[int, int, int, int]] | None = None) -> TierMaps:
    """The maps of one tier; with ``previous`` and ``windows`` only those windows are re-inflated.

    Each window is given in grid cells ``(r0, r1, c0, c1)`` around changed cells; it is grown by
    the inflation reach here, so the result equals a full rebuild. ``previous`` must be this
    tier's maps of a grid of the same shape under the same radii, else the maps are rebuilt.
    """
    if tier not in TIERS:
        raise ValueError(f"tier must be one of {TIERS}, got {tier}")
    res = grid.resolution_m
    r_fwd, r_turn = tier_radii(tier, rover, planning)
    border = planning.border_blocked
    spans_f = cached_spans(r_fwd, res)
    spans_t = cached_spans(r_turn, res)
    if (previous is None or windows is None or previous.tier != tier
            or previous.forward_free.shape != grid.cells.shape
            or (previous.forward_radius_m, previous.turn_radius_m) != (r_fwd, r_turn)):
        obstacle, shallow, unknown = tier_masks(grid, tier, rover, planning)
        wall_f, wall_t = tier_radii(1, rover, planning)
        blocked_fwd = inflate(obstacle, r_fwd, res, border, spans=spans_f, border_radius_m=wall_f)
        blocked_turn = inflate(obstacle, r_turn, res, border, spans=spans_t, border_radius_m=wall_t)
        shallow_zone = (inflate(shallow, r_fwd, res, False, spans=spans_f) if shallow.any()
                        else np.zeros_like(shallow))
        cost_straight, cost_diag = _costs(unknown, shallow_zone, planning)
    else:
        obstacle, shallow, blocked_fwd, blocked_turn, shallow_zone, cost_straight, cost_diag = _patch(
            grid, tier, rover, planning, previous, windows, spans_f, spans_t)
    return TierMaps(tier=tier, forward_radius_m=r_fwd, turn_radius_m=r_turn, obstacle=obstacle,
                    shallow=shallow, shallow_zone=shallow_zone, forward_free=~blocked_fwd,
                    turn_free=~blocked_turn, cost_straight=cost_straight, cost_diag=cost_diag)


@njit(cache=True, nogil=True)
def _window_masks(cells: npt.NDArray[np.uint8], depth: npt.NDArray[np.float64], use_depth: bool,
                  blocked_unknown: bool, safety: float, clearance_m: float, obstacle: BoolArray,
                  shallow: BoolArray, r0: int, r1: int, c0: int, c1: int) -> None:
    """:func:`_masks` (obstacle, shallow) written in place over one window, cell by cell with
    the same arithmetic, so a patch equals a rebuild bit for bit."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            v = cells[r, c]
            sh = False
            if v == _CONCAVE and use_depth:
                d = depth[r, c] * safety
                sh = bool(np.isfinite(d) and d < clearance_m)
            shallow[r, c] = sh
            obstacle[r, c] = (v == _CONVEX or (v == _CONCAVE and not sh)
                              or (blocked_unknown and v == _UNKNOWN))


@njit(cache=True, nogil=True)
def _window_cost(cells: npt.NDArray[np.uint8], shallow_zone: BoolArray, blocked_unknown: bool,
                 unknown_factor: float, concave_cost: float, r: int, c: int) -> tuple[int, int]:
    """:func:`_costs` of one cell (the same arithmetic): (straight, diagonal)."""
    factor = 1.0
    if not blocked_unknown and cells[r, c] == _UNKNOWN:
        factor = unknown_factor
    if shallow_zone[r, c]:
        factor = max(factor, concave_cost)
    return int(np.rint(STRAIGHT * factor)), int(np.rint(DIAGONAL * factor))


@njit(cache=True, nogil=True)
def _window_costs_differ(cells: npt.NDArray[np.uint8], shallow_zone: BoolArray, blocked_unknown: bool,
                         unknown_factor: float, concave_cost: float, cost_straight: Int64Array,
                         cost_diag: Int64Array, r0: int, r1: int, c0: int, c1: int) -> bool:
    """Whether any cell of the window would get another cost than the arrays hold."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            straight, diag = _window_cost(cells, shallow_zone, blocked_unknown, unknown_factor,
                                          concave_cost, r, c)
            if straight != cost_straight[r, c] or diag != cost_diag[r, c]:
                return True
    return False


@njit(cache=True, nogil=True)
def _window_costs(cells: npt.NDArray[np.uint8], shallow_zone: BoolArray, blocked_unknown: bool,
                  unknown_factor: float, concave_cost: float, cost_straight: Int64Array,
                  cost_diag: Int64Array, r0: int, r1: int, c0: int, c1: int) -> None:
    """:func:`_costs` written in place over one window."""
    for r in range(r0, r1):
        for c in range(c0, c1):
            cost_straight[r, c], cost_diag[r, c] = _window_cost(cells, shallow_zone, blocked_unknown,
                                                                unknown_factor, concave_cost, r, c)


def _patch(grid: OccupancyGrid, tier: int, rover: RoverConfig, planning: PlanningConfig,
           previous: TierMaps, windows: list[tuple[int, int, int, int]], spans_f: Int64Array,
           spans_t: Int64Array) -> tuple[BoolArray, BoolArray, BoolArray, BoolArray, BoolArray,
                                         Int64Array, Int64Array]:
    """The previous maps with only the windows recomputed; everything outside a window grown
    by the inflation reach is unchanged, so the work scales with the change, not the grid.

    A cell's masks depend on that cell alone: they are recomputed on the windows themselves.
    Blocked cells and the shallow zone change at most ``reach`` cells further out; the costs
    follow the unknown cells (in the window) and the shallow zone (in the grown window).
    """
    res = grid.resolution_m
    r_fwd, r_turn = previous.forward_radius_m, previous.turn_radius_m
    border = planning.border_blocked
    rows, cols = grid.cells.shape
    obstacle = previous.obstacle.copy()
    shallow = previous.shallow.copy()
    blocked_fwd = ~previous.forward_free
    blocked_turn = ~previous.turn_free
    cost_straight = previous.cost_straight
    cost_diag = previous.cost_diag
    wall_f, wall_t = tier_radii(1, rover, planning)
    reach_f = kernel_reach(spans_f) + 1
    reach_t = kernel_reach(spans_t) + 1
    depth = grid.depth_m
    use_depth = tier == 3 and depth is not None
    depth_arr = np.ascontiguousarray(depth, dtype=np.float64) if use_depth else np.zeros((1, 1))
    blocked_unknown = planning.unknown_policy == "blocked"
    for r0, r1, c0, c1 in windows:
        _window_masks(grid.cells, depth_arr, use_depth, blocked_unknown, planning.tier3_depth_safety_factor,
                      rover.wheel_clearance_m, obstacle, shallow, max(0, r0), min(rows, r1), max(0, c0),
                      min(cols, c1))
    # Tiers 1 and 2 never have shallow cells; tier 3 only near craters.
    zoned = bool(shallow.any() or previous.shallow.any())
    shallow_zone = previous.shallow_zone.copy() if zoned else previous.shallow_zone
    cost_windows = []
    for r0, r1, c0, c1 in windows:
        win_f = (r0 - reach_f, r1 + reach_f, c0 - reach_f, c1 + reach_f)
        inflate(obstacle, r_fwd, res, border, out=blocked_fwd, window=win_f, spans=spans_f, border_radius_m=wall_f)
        inflate(obstacle, r_turn, res, border, out=blocked_turn,
                window=(r0 - reach_t, r1 + reach_t, c0 - reach_t, c1 + reach_t), spans=spans_t,
                border_radius_m=wall_t)
        if zoned:
            inflate(shallow, r_fwd, res, False, out=shallow_zone, window=win_f, spans=spans_f)
        cost_windows.append((max(0, win_f[0]), min(rows, win_f[1]), max(0, win_f[2]), min(cols, win_f[3])))
    # Costs follow the unknown cells and the shallow zone, both settled inside win_f now. A rock
    # on free ground changes neither: the previous cost arrays are then shared (maps are never
    # modified once built).
    args = (grid.cells, shallow_zone, blocked_unknown, planning.unknown_cost_factor, planning.tier3_concave_cost)
    if any(_window_costs_differ(*args, cost_straight, cost_diag, *box) for box in cost_windows):
        cost_straight, cost_diag = cost_straight.copy(), cost_diag.copy()
        for box in cost_windows:
            _window_costs(*args, cost_straight, cost_diag, *box)
    return obstacle, shallow, blocked_fwd, blocked_turn, shallow_zone, cost_straight, cost_diag
