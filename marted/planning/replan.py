"""Replanning after a sweep changes part of the grid.

A :class:`Replanner` keeps each tier's inflated maps (with the grid they belong to) and the
last answer. On a new grid of the same geometry it

1. re-inflates only the 16 x 16 cell tiles that changed, grown by the inflation reach, and only
   for the tiers the plan needs (the result equals a full inflation, since the disc is local);
2. reuses the last answer without searching when the change cannot have altered it: the start
   and goal are the same, no tier up to the one that answered gained free cells or cheaper
   cells (so failed tiers still fail and no path got cheaper), and every state and move of the
   old lattice path is still allowed at the same cost (so its cost, the old optimum, is still
   reachable and still a lower bound); the smoothing is redone on the new maps. Otherwise it
   searches again on the patched maps, skipping the tiers that failed last time and whose
   maps gained no free or cheaper cells (they must fail again). The A* itself starts from
   scratch: when a new rock blocks the path, that search is no faster than a fresh one.

Either way the answer has the cost and tier a fresh plan on the new grid has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.config import PlanningConfig, RoverConfig
from marted.messages import OccupancyGrid, Waypoint
from marted.planning.astar import STRAIGHT, SearchWorkspace
from marted.planning.planner import PlanResult, TierOutcome, assemble, check_grid, plan_over_tiers
from marted.planning.tiers import TierMaps, build_tier_maps

TILE = 16


@dataclass(frozen=True, slots=True)
class _Query:
    start: Waypoint
    goal_xy: tuple[float, float]
    goal_yaw_rad: float | None


@dataclass(frozen=True, slots=True)
class ReplanStats:
    """What the last :meth:`Replanner.plan` call did (for logs and benchmarks)."""

    changed_cells: int
    windows: int
    rebuilt: bool  # maps built from scratch (first grid or new geometry)
    reused: bool  # the previous answer was returned without a search
    skipped_tiers: int = 0  # tiers not searched because they were known to fail still


def changed_windows(old: OccupancyGrid, new: OccupancyGrid) -> tuple[int, list[tuple[int, int, int, int]]]:
    """(number of changed cells, tile windows (r0, r1, c0, c1) holding them)."""
    diff = old.cells != new.cells
    if old.depth_m is not None or new.depth_m is not None:
        a = old.depth_m if old.depth_m is not None else np.full(old.cells.shape, np.nan)
        b = new.depth_m if new.depth_m is not None else np.full(new.cells.shape, np.nan)
        diff |= ~((a == b) | (np.isnan(a) & np.isnan(b)))
    rows, cols = diff.shape
    tr = -(-rows // TILE)
    tc = -(-cols // TILE)
    padded = np.zeros((tr * TILE, tc * TILE), dtype=np.bool_)
    padded[:rows, :cols] = diff
    tiles = padded.reshape(tr, TILE, tc, TILE).any(axis=(1, 3))
    windows = [(int(i) * TILE, min(rows, (int(i) + 1) * TILE), int(j) * TILE, min(cols, (int(j) + 1) * TILE))
               for i, j in zip(*np.nonzero(tiles), strict=True)]
    return int(diff.sum()), windows


def _relaxed(old: TierMaps, new: TierMaps) -> bool:
    """Whether any cell became free or cheaper (a path could have become cheaper)."""
    return bool((new.forward_free & ~old.forward_free).any() or (new.turn_free & ~old.turn_free).any()
                or (new.cost_straight < old.cost_straight).any() or (new.cost_diag < old.cost_diag).any())


def _path_intact(old: TierMaps, new: TierMaps, lattice: npt.NDArray[np.int64]) -> bool:
    """Whether every state and move of the lattice path is allowed at the same cost as before."""
    r, c, h = lattice[:, 0], lattice[:, 1], lattice[:, 2]
    if not new.forward_free[r, c].all():
        return False
    pr, pc = r[:-1], c[:-1]
    r1, c1, h1 = r[1:], c[1:], h[1:]
    turn = (pr == r1) & (pc == c1)
    if not new.turn_free[r1[turn], c1[turn]].all():
        return False
    diag = ~turn & (h1 % 2 == 1)
    straight = ~turn & ~diag
    rd, cd, prd, pcd = r1[diag], c1[diag], pr[diag], pc[diag]
    if not (new.forward_free[prd, cd].all() and new.forward_free[rd, pcd].all()):
        return False
    return bool(np.array_equal(new.cost_diag[rd, cd], old.cost_diag[rd, cd])
                and np.array_equal(new.cost_straight[r1[straight], c1[straight]],
                                   old.cost_straight[r1[straight], c1[straight]]))


class Replanner:
    """Plans on a stream of grids of one geometry, reusing work between them.

    Each tier's maps are kept with the grid they were built for and patched only when a plan
    needs that tier. One replanner serves one caller at a time.
    """

    def __init__(self, rover: RoverConfig, planning: PlanningConfig) -> None:
        self.rover = rover
        self.planning = planning
        self._maps: dict[int, tuple[OccupancyGrid, TierMaps]] = {}
        self._query: _Query | None = None
        self._result: PlanResult | None = None
        self._failures: dict[int, TierOutcome] = {}
        self.stats = ReplanStats(0, 0, True, False)
        self.workspace = SearchWorkspace()

    @staticmethod
    def _same_geometry(a: OccupancyGrid, b: OccupancyGrid) -> bool:
        return (a.cells.shape == b.cells.shape and a.resolution_m == b.resolution_m
                and a.origin_x_m == b.origin_x_m and a.origin_y_m == b.origin_y_m)

    def plan(self, grid: OccupancyGrid, start: Waypoint, goal_xy: tuple[float, float],
             goal_yaw_rad: float | None = None) -> PlanResult:
        check_grid(grid)
        query = _Query(start, goal_xy, goal_yaw_rad)
        cached = {t: v for t, v in self._maps.items() if self._same_geometry(v[0], grid)}
        rebuilt = not cached
        updated: dict[int, TierMaps] = {}
        counts = {"changed": 0 if cached else int(grid.cells.size), "windows": 0}

        def maps_of(tier: int) -> TierMaps:
            if tier not in updated:
                if tier in cached:
                    old_grid, old = cached[tier]
                    changed, windows = changed_windows(old_grid, grid)
                    counts["changed"] = max(counts["changed"], changed)
                    counts["windows"] = max(counts["windows"], len(windows))
                    if not windows:
                        updated[tier] = old
                    elif len(windows) * (3 * TILE) ** 2 >= grid.cells.size:
                        # Patching that many tiles (each grown by the inflation reach) costs
                        # more than inflating the grid once.
                        updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning)
                    else:
                        updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning,
                                                        previous=old, windows=windows)
                else:
                    updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning)
            return updated[tier]

        result: PlanResult | None = None
        last = self._result
        if last is not None and last.ok and query == self._query and all(
                t in cached for t in range(1, last.tier + 1)):
            tiers = range(1, last.tier + 1)
            if not any(_relaxed(cached[t][1], maps_of(t)) for t in tiers) and _path_intact(
                    cached[last.tier][1], maps_of(last.tier), last.lattice):
                # Same lattice path; the smoothing is redone since a shortcut may now be blocked.
                cols = grid.shape[1]
                lat = last.lattice
                states = (lat[:, 0] * cols + lat[:, 1]) * 8 + lat[:, 2]
                states.setflags(write=False)
                cost = round(last.cost * STRAIGHT / grid.resolution_m)
                outcome = TierOutcome(last.tier, cost, 0, states, "")
                result = assemble(grid, maps_of(last.tier), outcome, start, goal_xy, goal_yaw_rad, 0,
                                  [last.reason] if last.reason else [])
        reused = result is not None
        failures: dict[int, TierOutcome] = {}
        known: dict[int, TierOutcome] = {}
        if result is None:
            # A tier that failed for this request still fails if none of its cells got freer
            # or cheaper: infeasibility only grows as free sets shrink.
            known = {t: f for t, f in self._failures.items()
                     if query == self._query and t in cached and not _relaxed(cached[t][1], maps_of(t))}
            result = plan_over_tiers(grid, maps_of, start, goal_xy, goal_yaw_rad, self.planning,
                                     self.workspace, known, failures)
        elif last is not None:
            failures = {t: f for t, f in self._failures.items() if t < last.tier}
        if rebuilt:
            self._maps = {}
        self._maps.update({t: (grid, m) for t, m in updated.items()})
        self._query = query
        self._result = result
        self._failures = failures
        self.stats = ReplanStats(counts["changed"], counts["windows"], rebuilt, reused, len(known))
        return result
