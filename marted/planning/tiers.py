"""Fallback tiers: the inflated grids and cell costs each A* run searches over.

The thesis ran A* up to three times with differing obstacle traversal when the goal was boxed
in. Here:

* tier 1: convex and concave cells are obstacles, full safety margin;
* tier 2: the same obstacles, the margin scaled by ``tier2_margin_scale`` (the body radius
  itself never shrinks: a smaller radius would plan a collision);
* tier 3: as tier 2, but concave cells with a known depth shallower than the wheel clearance
  are crossed; cells whose Forward footprint touches them cost ``tier3_concave_cost`` per metre.
  Concave cells of unknown depth stay obstacles.

Unknown cells are traversable at ``unknown_cost_factor`` per metre by default: the arena is
mostly free ground, the obstacle area is only partly visible from the start, and the rover
replans after every sweep, so blocking unknown cells would close the mining area until it has
been seen. ``unknown_policy = "blocked"`` treats them as convex obstacles instead.
Each tier's free sets contain the previous tier's, so a later tier can only find more paths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid
from marted.planning.astar import DIAGONAL, STRAIGHT
from marted.planning.inflate import forward_radius_m, inflate, kernel_reach, kernel_spans, turn_radius_m

BoolArray = npt.NDArray[np.bool_]
Int64Array = npt.NDArray[np.int64]

TIERS = (1, 2, 3)


@dataclass(frozen=True, slots=True)
class TierMaps:
    """What one A* run searches over (all arrays ``[row, col]``)."""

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
    cells = grid.cells
    convex = cells == Cell.CONVEX
    concave = cells == Cell.CONCAVE
    unknown = cells == Cell.UNKNOWN
    shallow = np.zeros(cells.shape, dtype=np.bool_)
    if tier == 3 and grid.depth_m is not None:
        with np.errstate(invalid="ignore"):
            # A crater's depth in the grid is the deepest point the LIDAR saw: from a 0.35 m
            # sensor that is a lower bound, so tier 3 crosses only where the depth times a
            # safety factor is still shallower than the wheel clearance.
            depth = grid.depth_m * planning.tier3_depth_safety_factor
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
    the inflation reach here, so the result equals a full rebuild.
    """
    if tier not in TIERS:
        raise ValueError(f"tier must be one of {TIERS}, got {tier}")
    res = grid.resolution_m
    r_fwd, r_turn = tier_radii(tier, rover, planning)
    obstacle, shallow, unknown = tier_masks(grid, tier, rover, planning)
    border = planning.border_blocked
    spans_f = kernel_spans(r_fwd, res)
    spans_t = kernel_spans(r_turn, res)
    if previous is None or windows is None:
        blocked_fwd = inflate(obstacle, r_fwd, res, border, spans=spans_f)
        blocked_turn = inflate(obstacle, r_turn, res, border, spans=spans_t)
        shallow_zone = (inflate(shallow, r_fwd, res, False, spans=spans_f) if shallow.any()
                        else np.zeros_like(shallow))
    else:
        blocked_fwd = ~previous.forward_free
        blocked_turn = ~previous.turn_free
        shallow_zone = previous.shallow_zone.copy()
        reach_f = kernel_reach(spans_f) + 1
        reach_t = kernel_reach(spans_t) + 1
        for r0, r1, c0, c1 in windows:
            win_f = (r0 - reach_f, r1 + reach_f, c0 - reach_f, c1 + reach_f)
            inflate(obstacle, r_fwd, res, border, out=blocked_fwd, window=win_f, spans=spans_f)
            inflate(obstacle, r_turn, res, border, out=blocked_turn,
                    window=(r0 - reach_t, r1 + reach_t, c0 - reach_t, c1 + reach_t), spans=spans_t)
            inflate(shallow, r_fwd, res, False, out=shallow_zone, window=win_f, spans=spans_f)
    cost_straight, cost_diag = _costs(unknown, shallow_zone, planning)
    return TierMaps(tier=tier, forward_radius_m=r_fwd, turn_radius_m=r_turn, obstacle=obstacle,
                    shallow=shallow, shallow_zone=shallow_zone, forward_free=~blocked_fwd,
                    turn_free=~blocked_turn, cost_straight=cost_straight, cost_diag=cost_diag)
