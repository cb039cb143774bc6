"""Replanning after a sweep changes part of the grid: same answer as a fresh plan, less work.

A :class:`Replanner` keeps each tier's inflated maps and the last answer. On a new grid of the
same geometry it (1) patches only windows round the changed cells, for the tiers the plan
needs (bit for bit a rebuild; rebuilt instead past ``REBUILD_SHARE``); (2) reuses the last
answer without a search when the change cannot have altered it (same request, no tier up to
the answering one gained free or cheaper cells, every state and move of the old path still
allowed at the same cost), redoing only the smoothing; otherwise (3) searches again, skipping
tiers known to fail still, with each tier's :class:`~marted.planning.astar.HeuristicMemory`
(Adaptive A*, Koenig and Likhachev 2005, and the repaired turn field), which stays consistent
while cells only get blocked or dearer and is forgotten when a tier's maps gain a free or
cheaper cell or the goal changes. A grid differing in more than ``NEW_FIELD_SHARE`` of its
cells is a new field: it starts over. Either way the answer has the cost and tier a fresh plan
on the new grid has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.astar import HeuristicMemory, SearchWorkspace
from marted.planning.inflate import cached_spans, kernel_reach
from marted.planning.lattice import STRAIGHT
from marted.planning.planner import PlanResult, TierOutcome, assemble, check_grid, plan_over_tiers
from marted.planning.tiers import TierMaps, build_tier_maps

TILE = 16
_CONCAVE = int(Cell.CONCAVE)
UInt8Array = npt.NDArray[np.uint8]
Int64Array = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
# Changed boxes closer than this (cells) are patched as one window.
MERGE_GAP = 8
# Windows (grown by the inflation reach) covering this share of the grid are rebuilt instead
# (measured: a patch costs about twice a rebuild per cell, as the grown windows overlap).
REBUILD_SHARE = 0.5
# A grid differing from the cached one in more than this share of cells is a new field: the
# replanner starts over (a sweep's new marks change 0-140 cells of the 50 mm arena's 11 700 in
# the recorded missions, a fresh layout 270-400).
NEW_FIELD_SHARE = 0.02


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
    rebuilt: bool  # maps built from scratch (first grid, new geometry or a new field)
    reused: bool  # the previous answer was returned without a search
    skipped_tiers: int = 0  # tiers not searched because they were known to fail still
    learned_tiers: int = 0  # tiers searched with a heuristic learned by earlier searches
    patched_tiers: int = 0  # tiers whose maps were patched in windows rather than rebuilt


@njit(cache=True, nogil=True)
def _tile_boxes(old_cells: UInt8Array, new_cells: UInt8Array, old_depth: FloatArray,
                new_depth: FloatArray, use_depth: bool, tile: int) -> tuple[int, Int64Array]:
    """(changed cells, per-tile tight boxes [tile_row, tile_col] -> (r0, r1, c0, c1), r0 = -1
    for an unchanged tile) in one pass. A cell changed when its class did or, for a concave
    cell, its depth (the only cells whose depth the tiers read); NaN equals NaN."""
    rows, cols = old_cells.shape
    tr = (rows + tile - 1) // tile
    tc = (cols + tile - 1) // tile
    boxes = np.full((tr, tc, 4), -1, dtype=np.int64)
    count = 0
    for r in range(rows):
        for c in range(cols):
            changed = old_cells[r, c] != new_cells[r, c]
            # Depth is read for concave cells only (tier 3 crosses the shallow ones).
            if not changed and use_depth and new_cells[r, c] == _CONCAVE:
                a = old_depth[r, c]
                b = new_depth[r, c]
                changed = not (a == b or (np.isnan(a) and np.isnan(b)))
            if not changed:
                continue
            count += 1
            box = boxes[r // tile, c // tile]
            if box[0] < 0:
                box[0], box[1], box[2], box[3] = r, r + 1, c, c + 1
            else:
                box[1] = max(box[1], r + 1)
                box[2] = min(box[2], c)
                box[3] = max(box[3], c + 1)
    return count, boxes


def changed_windows(old: OccupancyGrid, new: OccupancyGrid) -> tuple[int, list[tuple[int, int, int, int]]]:
    """(number of changed cells, windows (r0, r1, c0, c1) holding them).

    The changed cells are found per 16 x 16 tile; each window is the tight box of a tile's
    changed cells, and boxes closer than ``MERGE_GAP`` cells are merged: the maps patch each
    window grown by the inflation reach, so a rock straddling tiles is re-inflated once and a
    small rock costs a small window rather than whole tiles.
    """
    use_depth = old.depth_m is not None or new.depth_m is not None
    # A missing depth layer reads as all unknown (allocated only then).
    nan: FloatArray = (np.full(old.cells.shape, np.nan) if use_depth and (old.depth_m is None or new.depth_m is None)
                       else np.zeros((1, 1)))
    old_depth = old.depth_m if old.depth_m is not None else nan
    new_depth = new.depth_m if new.depth_m is not None else nan
    count, tiles = _tile_boxes(old.cells, new.cells, np.asarray(old_depth, dtype=np.float64),
                               np.asarray(new_depth, dtype=np.float64), use_depth, TILE)
    flat = tiles.reshape(-1, 4)
    boxes: list[list[int]] = flat[flat[:, 0] >= 0].tolist()
    merged = len(boxes) > 1
    while merged:
        merged = False
        for a_i in range(len(boxes)):
            for b_i in range(a_i + 1, len(boxes)):
                p, q = boxes[a_i], boxes[b_i]
                if (p[0] - MERGE_GAP < q[1] and q[0] - MERGE_GAP < p[1]
                        and p[2] - MERGE_GAP < q[3] and q[2] - MERGE_GAP < p[3]):
                    boxes[a_i] = [min(p[0], q[0]), max(p[1], q[1]), min(p[2], q[2]), max(p[3], q[3])]
                    del boxes[b_i]
                    merged = True
                    break
            if merged:
                break
    return count, [(r0, r1, c0, c1) for r0, r1, c0, c1 in boxes]


@njit(cache=True, nogil=True)
def _any_relaxed(old_fwd: UInt8Array, new_fwd: UInt8Array, old_turn: UInt8Array, new_turn: UInt8Array,
                 old_cs: Int64Array, new_cs: Int64Array, old_cd: Int64Array, new_cd: Int64Array,
                 r0: int, r1: int, c0: int, c1: int) -> bool:
    for r in range(max(0, r0), min(old_fwd.shape[0], r1)):
        for c in range(max(0, c0), min(old_fwd.shape[1], c1)):
            if ((new_fwd[r, c] and not old_fwd[r, c]) or (new_turn[r, c] and not old_turn[r, c])
                    or new_cs[r, c] < old_cs[r, c] or new_cd[r, c] < old_cd[r, c]):
                return True
    return False


def _relaxed(old: TierMaps, new: TierMaps, windows: list[tuple[int, int, int, int]] | None = None,
             reach: int = 0) -> bool:
    """Whether any cell became free or cheaper (a path could have become cheaper); with
    ``windows`` only those grown by ``reach`` are looked at (the maps differ nowhere else)."""
    rows, cols = old.forward_free.shape
    boxes = [(0, rows, 0, cols)] if windows is None else [
        (r0 - reach, r1 + reach, c0 - reach, c1 + reach) for r0, r1, c0, c1 in windows]
    arrays = (old.forward_free.view(np.uint8), new.forward_free.view(np.uint8),
              old.turn_free.view(np.uint8), new.turn_free.view(np.uint8),
              old.cost_straight, new.cost_straight, old.cost_diag, new.cost_diag)
    return any(bool(_any_relaxed(*arrays, *box)) for box in boxes)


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
        self._grid: OccupancyGrid | None = None  # the last grid planned on
        self._result: PlanResult | None = None
        self._failures: dict[int, TierOutcome] = {}
        self.stats = ReplanStats(0, 0, True, False)
        self.workspace = SearchWorkspace()
        # Each tier's heuristic memory; dropped when that tier's maps get freer or cheaper.
        self._memories: dict[int, HeuristicMemory] = {}

    @staticmethod
    def _same_geometry(a: OccupancyGrid, b: OccupancyGrid) -> bool:
        return (a.cells.shape == b.cells.shape and a.resolution_m == b.resolution_m
                and a.origin_x_m == b.origin_x_m and a.origin_y_m == b.origin_y_m)

    def plan(self, grid: OccupancyGrid, start: Waypoint, goal_xy: tuple[float, float],
             goal_yaw_rad: float | None = None) -> PlanResult:
        check_grid(grid)
        query = _Query(start, goal_xy, goal_yaw_rad)
        cached = {t: v for t, v in self._maps.items() if self._same_geometry(v[0], grid)}
        if cached and self._grid is not None and np.count_nonzero(
                self._grid.cells != grid.cells) > NEW_FIELD_SHARE * grid.cells.size:
            # A new field of obstacles, not a sweep's update: start over as a fresh plan does
            # (diffing, patching and the reuse checks would only add to a rebuild).
            cached = {}
        rebuilt = not cached
        updated: dict[int, TierMaps] = {}
        relaxed: dict[int, bool] = {}  # tier -> some cell got freer or cheaper since its cached maps
        if rebuilt:
            for memory in self._memories.values():
                memory.forget(memory.goal)
        counts = {"changed": 0 if cached else int(grid.cells.size), "windows": 0, "patched": 0}
        diffs: dict[int, tuple[int, list[tuple[int, int, int, int]]]] = {}

        def maps_of(tier: int) -> TierMaps:
            if tier not in updated:
                if tier in cached:
                    old_grid, old = cached[tier]
                    if id(old_grid) not in diffs:  # tiers cached from one grid share its diff
                        diffs[id(old_grid)] = changed_windows(old_grid, grid)
                    changed, windows = diffs[id(old_grid)]
                    counts["changed"] = max(counts["changed"], changed)
                    counts["windows"] = max(counts["windows"], len(windows))
                    if not windows:
                        updated[tier] = old
                        relaxed[tier] = False
                    else:
                        reach = max(kernel_reach(cached_spans(r, grid.resolution_m))
                                    for r in (old.forward_radius_m, old.turn_radius_m)) + 1
                        if sum((r1 - r0 + 2 * reach) * (c1 - c0 + 2 * reach)
                               for r0, r1, c0, c1 in windows) >= REBUILD_SHARE * grid.cells.size:
                            # Patching that much (each window grown by the inflation reach)
                            # costs more than inflating the grid once.
                            updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning)
                            relaxed[tier] = _relaxed(old, updated[tier])
                        else:
                            updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning,
                                                            previous=old, windows=windows)
                            relaxed[tier] = _relaxed(old, updated[tier], windows, reach)
                            counts["patched"] += 1
                else:
                    updated[tier] = build_tier_maps(grid, tier, self.rover, self.planning)
                    relaxed[tier] = True
                if relaxed[tier] and tier in self._memories:
                    # A cheaper move can make learned values (and the turn field) overestimate.
                    self._memories[tier].forget(self._memories[tier].goal)
            return updated[tier]

        def is_relaxed(tier: int) -> bool:
            maps_of(tier)
            return relaxed[tier]

        result: PlanResult | None = None
        last = self._result
        if last is not None and last.ok and query == self._query and all(
                t in cached for t in range(1, last.tier + 1)):
            tiers = range(1, last.tier + 1)
            if not any(is_relaxed(t) for t in tiers) and _path_intact(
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
        learned = 0
        failures: dict[int, TierOutcome] = {}
        known: dict[int, TierOutcome] = {}
        if result is None:
            taught = {t: (m.epoch, m.searches) for t, m in self._memories.items() if m.searches > 0}
            # A tier that failed for this request still fails if none of its cells got freer
            # or cheaper: infeasibility only grows as free sets shrink.
            known = {t: f for t, f in self._failures.items()
                     if query == self._query and t in cached and not is_relaxed(t)}
            result = plan_over_tiers(grid, maps_of, start, goal_xy, goal_yaw_rad, self.planning,
                                     self.workspace, known, failures, self._memories)
            learned = sum(1 for t, (e, n) in taught.items()
                          if self._memories[t].epoch == e and self._memories[t].searches > n)
        elif last is not None:
            failures = {t: f for t, f in self._failures.items() if t < last.tier}
        if rebuilt:
            self._maps = {}
        self._maps.update({t: (grid, m) for t, m in updated.items()})
        self._query = query
        self._grid = grid
        self._result = result
        self._failures = failures
        self.stats = ReplanStats(counts["changed"], counts["windows"], rebuilt, reused, len(known), learned,
                                 counts["patched"])
        return result
