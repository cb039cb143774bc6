"""Compile (or load from the cache) every planning kernel, so the first plan after READY is fast.

:func:`warm_up` runs a small plan and replans that reach every numba kernel of the planner and
the replanner (a compile costs 0.1-1 s); the daemon calls it before it reports READY.
"""

from __future__ import annotations

import numpy as np

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.astar import HeuristicMemory, SearchWorkspace, plan_search
from marted.planning.lattice import STRAIGHT, TURN_BOUND, displacement_class
from marted.planning.planner import Planner
from marted.planning.replan import Replanner
from marted.planning.smooth import line_free
from marted.planning.tiers import TIERS
from marted.planning.turn_field import pad, repair_turn_field, turn_field


def warm_up() -> None:
    """Run every planning kernel once (see the module docstring)."""
    cells = np.zeros((12, 16), dtype=np.uint8)
    cells[5:7, 8] = Cell.CONVEX
    cells[2, 2] = Cell.UNKNOWN
    cells[9, 12] = Cell.CONCAVE
    depth = np.full(cells.shape, np.nan)
    depth[9, 12] = 0.05
    grid = OccupancyGrid(0.0, 0.0, 0.05, cells, depth)
    rover = RoverConfig(length_m=0.2, width_m=0.1, track_m=0.08, wheelbase_m=0.15)
    planner = Planner(rover, PlanningConfig())
    planner.plan(grid, Waypoint(0.2, 0.3, 0.0), (0.7, 0.3), 0.0)
    for tier in TIERS:
        planner.tier_maps(grid, tier)
    # The replanner's kernels: change detection, relaxation check, learned heuristic.
    replanner = Replanner(rover, PlanningConfig())
    replanner.plan(grid, Waypoint(0.2, 0.3, 0.0), (0.7, 0.3), 0.0)
    moved = cells.copy()
    moved[3, 9] = Cell.CONVEX
    replanner.plan(OccupancyGrid(0.0, 0.0, 0.05, moved, depth), Waypoint(0.25, 0.3, 0.0), (0.7, 0.3), 0.0)
    seen = moved.copy()
    seen[2, 2] = Cell.FREE  # an unknown cell seen free: the patch rewrites costs
    replanner.plan(OccupancyGrid(0.0, 0.0, 0.05, seen, depth), Waypoint(0.25, 0.3, 0.0), (0.7, 0.3), 0.0)
    # Kernels the small plan may not reach (smoothing of a path with several turns, the turn
    # field of a long search).
    free = np.ones((4, 4), dtype=np.uint8)
    line_free(free, 0, 0, 3, 2)
    costs = np.full((4, 4), STRAIGHT, dtype=np.int64)
    plan_search(SearchWorkspace(), free, free, costs, costs * 1414 // 1000, STRAIGHT, (0, 0, 0), (3, 2, -1),
                quick_expansions=0)
    # A replan of that goal: the memory's field repaired round a blocked cell (a window too
    # large for the small map would fall back to a fresh field, so it is repaired directly too).
    ws = SearchWorkspace()
    memory = HeuristicMemory((4, 4), (3, 2, -1))
    for blocked in (False, True):
        free[1, 2] = 0 if blocked else 1
        plan_search(ws, free, free, costs, costs * 1414 // 1000, STRAIGHT, (0, 0, 0), (3, 2, -1), memory=memory)
    padded = pad(free)
    repair_turn_field(padded, padded, 6, turn_field(padded, padded, 6, 3 * 6 + 4, -1), 1, 3, 1, 3, 3 * 6 + 4, -1,
                      TURN_BOUND)
    displacement_class(1, 2)
