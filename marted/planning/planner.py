"""The planner facade: tiers of the modified A*, then post-processing, as one call.

``Planner(rover, planning).plan(grid, start, goal)`` returns a :class:`PlanResult`; "no path"
is a result with ``ok=False`` and the reason, never an exception. Bad requests raise
:class:`PlanningError` subclasses: coordinates off the grid, a start or goal inside the
inflated obstacles of even the most permissive tier, a malformed grid.

Waypoints are in the grid's frame (the arena frame). A waypoint's ``yaw_rad`` is the heading to
turn to there before driving on to the next one; the last waypoint carries the goal yaw when
one was asked for, else the arrival heading. The first waypoint is the start position, the last
the goal position; the others are cell centres. Legs were checked between cell centres, so the
margin should be at least half a cell diagonal (35 mm at 50 mm cells, under the 50 mm default).
A yaw is snapped to the nearest 45 deg lattice heading; where the Turn Grid is not free at the
start (or at a goal with a yaw) the snap must stay within ``align_tolerance_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from marted.config import PlanningConfig, RoverConfig
from marted.errors import MartedError
from marted.geometry import wrap_pi
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.astar import HeuristicMemory, SearchWorkspace, plan_search
from marted.planning.lattice import ANY_HEADING, STRAIGHT
from marted.planning.smooth import shortcut, turn_cells
from marted.planning.tiers import TIERS, TierMaps, build_tier_maps

_STEP_RAD = math.pi / 4.0
_MAX_CELL = int(max(Cell))
# Heading changes below this are steering corrections on a leg (e.g. from the start point to
# the next cell centre), not turns in place.
TURN_MIN_RAD = math.radians(1.0)
_NO_STATES = np.zeros(0, dtype=np.int64)
_NO_STATES.setflags(write=False)
Int64Array = npt.NDArray[np.int64]


class PlanningError(MartedError):
    """A planning request that cannot be served as asked."""


class OffGridError(PlanningError):
    """A start or goal outside the grid."""


class StartBlockedError(PlanningError):
    """The start lies inside the inflated obstacles of every tier."""


class GoalBlockedError(PlanningError):
    """The goal lies inside the inflated obstacles of every tier."""


class GridError(PlanningError):
    """The occupancy grid itself is unusable (shape, classes, resolution)."""


@dataclass(frozen=True, slots=True, eq=False)
class PlanResult:
    ok: bool
    tier: int  # 1..3 for the tier that found the path, 0 when none did
    waypoints: tuple[Waypoint, ...]
    length_m: float
    turns: int  # places where the rover turns in place
    cost: float  # lattice cost in metres: distance x cell factors + turn penalties
    expansions: int  # A* states expanded over every tier tried
    reason: str  # why each failed tier failed ("" when tier 1 succeeded)
    # The A* path as rows of (row, col, heading), before post-processing (read-only).
    lattice: Int64Array = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))


@dataclass(frozen=True, slots=True, eq=False)
class TierOutcome:
    """One tier's search: the raw lattice result, or why there is none."""

    tier: int
    cost: int  # -1 when no path
    expansions: int
    states: Int64Array  # lattice state indices ((row * cols) + col) * 8 + h, start to goal
    reason: str


def lattice_heading(yaw_rad: float) -> tuple[int, float]:
    """Nearest lattice heading and the snap error in radians."""
    h = round(yaw_rad / _STEP_RAD)
    return h % 8, abs(wrap_pi(yaw_rad - h * _STEP_RAD))


def check_grid(grid: OccupancyGrid) -> None:
    cells = grid.cells
    if not isinstance(cells, np.ndarray) or cells.ndim != 2 or cells.size == 0:
        raise GridError("grid cells must be a non-empty 2-D array")
    if cells.dtype != np.uint8:
        raise GridError(f"grid cells must be uint8, got {cells.dtype}")
    if int(cells.max()) > _MAX_CELL:
        raise GridError(f"grid cell value {int(cells.max())} is not a Cell class (0..{_MAX_CELL})")
    if not (math.isfinite(grid.resolution_m) and grid.resolution_m > 0.0):
        raise GridError(f"grid resolution must be finite and > 0, got {grid.resolution_m!r}")
    if not (math.isfinite(grid.origin_x_m) and math.isfinite(grid.origin_y_m)):
        raise GridError("grid origin must be finite")
    if grid.depth_m is not None and grid.depth_m.shape != cells.shape:
        raise GridError(f"depth shape {grid.depth_m.shape} does not match cells {cells.shape}")


def locate(grid: OccupancyGrid, x_m: float, y_m: float, what: str) -> tuple[int, int]:
    """(row, col) of a point, or :class:`OffGridError`."""
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise OffGridError(f"{what} ({x_m}, {y_m}) is not a finite point")
    row, col = grid.cell_of(x_m, y_m)
    rows, cols = grid.shape
    if not (0 <= row < rows and 0 <= col < cols):
        x1 = grid.origin_x_m + cols * grid.resolution_m
        y1 = grid.origin_y_m + rows * grid.resolution_m
        raise OffGridError(f"{what} ({x_m:.3f}, {y_m:.3f}) m is off the grid "
                           f"x [{grid.origin_x_m:.3f}, {x1:.3f}) y [{grid.origin_y_m:.3f}, {y1:.3f})")
    return row, col


def search_tier(maps: TierMaps, start_rc: tuple[int, int], start_yaw_rad: float,
                goal_rc: tuple[int, int], goal_yaw_rad: float | None, planning: PlanningConfig,
                resolution_m: float, workspace: SearchWorkspace,
                memories: dict[int, HeuristicMemory] | None = None) -> TierOutcome:
    """Run the modified A* on one tier's maps.

    With ``memories`` the search uses and teaches ``memories[tier]`` (replaced by a new one
    when it was for another goal); the caller drops entries whose maps got freer or cheaper.
    """
    tier = maps.tier
    tol = math.radians(planning.align_tolerance_deg)
    sr, sc = start_rc
    gr, gc = goal_rc
    if not maps.forward_free[sr, sc]:
        return TierOutcome(tier, -1, 0, _NO_STATES, f"tier {tier}: start inside the inflated obstacles")
    if not maps.forward_free[gr, gc]:
        return TierOutcome(tier, -1, 0, _NO_STATES, f"tier {tier}: goal inside the inflated obstacles")
    sh, s_err = lattice_heading(start_yaw_rad)
    if not maps.turn_free[sr, sc] and s_err > tol:
        return TierOutcome(tier, -1, 0, _NO_STATES, f"tier {tier}: start outside the Turn Grid and its yaw "
                           f"{math.degrees(s_err):.1f} deg off the nearest 45 deg heading")
    gh = ANY_HEADING
    if goal_yaw_rad is not None:
        gh, g_err = lattice_heading(goal_yaw_rad)
        if not maps.turn_free[gr, gc] and g_err > tol:
            return TierOutcome(tier, -1, 0, _NO_STATES, f"tier {tier}: goal outside the Turn Grid and its yaw "
                               f"{math.degrees(g_err):.1f} deg off the nearest 45 deg heading")
    fwd = maps.forward_free.view(np.uint8)
    turn_cost = round(planning.turn_penalty_m / resolution_m * STRAIGHT)
    memory = None
    if memories is not None:
        shape = (fwd.shape[0], fwd.shape[1])
        memory = memories.get(tier)
        if memory is None or memory.shape != shape:
            memory = memories[tier] = HeuristicMemory(shape, (gr, gc, gh))
        elif not memory.fits(shape, (gr, gc, gh)):
            memory.forget((gr, gc, gh))
    cost, expansions, states, enclosed = plan_search(workspace, fwd, maps.turn_free.view(np.uint8),
                                                     maps.cost_straight, maps.cost_diag, turn_cost,
                                                     (sr, sc, sh), (gr, gc, gh), memory=memory)
    if enclosed:
        return TierOutcome(tier, -1, expansions, _NO_STATES,
                           f"tier {tier}: goal enclosed, no Forward-free route reaches it")
    if cost < 0:
        return TierOutcome(tier, -1, expansions, _NO_STATES,
                           f"tier {tier}: no path where the rover can turn as needed")
    states.setflags(write=False)
    return TierOutcome(tier, cost, expansions, states, "")


def assemble(grid: OccupancyGrid, maps: TierMaps, outcome: TierOutcome, start: Waypoint,
             goal_xy: tuple[float, float], goal_yaw_rad: float | None, expansions: int,
             reasons: list[str]) -> PlanResult:
    """Post-process one tier's lattice path into the result."""
    cols = grid.shape[1]
    states = outcome.states
    points = turn_cells(states, cols)
    sr, sc = points[0]
    gr, gc = points[-1]
    sh = int(states[0]) % 8
    gh = None if goal_yaw_rad is None else lattice_heading(goal_yaw_rad)[0]
    fwd = maps.forward_free.view(np.uint8)
    kept = shortcut(points, fwd, bool(maps.turn_free[sr, sc]), sh, gh, bool(maps.turn_free[gr, gc]))
    xy = [(start.x_m, start.y_m)] + [grid.centre_of(r, c) for r, c in kept[1:-1]] + [goal_xy]
    waypoints: list[Waypoint] = []
    length = 0.0
    turns = 0
    heading = start.yaw_rad
    for k, (x, y) in enumerate(xy):
        if k + 1 < len(xy):
            nx, ny = xy[k + 1]
            leg = math.hypot(nx - x, ny - y)
            yaw = math.atan2(ny - y, nx - x) if leg > 1e-9 else heading
            length += leg
        else:
            yaw = goal_yaw_rad if goal_yaw_rad is not None else heading
        if abs(wrap_pi(yaw - heading)) > TURN_MIN_RAD:
            turns += 1
        waypoints.append(Waypoint(x, y, wrap_pi(yaw)))
        heading = yaw
    cell = states // 8
    lattice = np.stack([cell // cols, cell % cols, states % 8], axis=1)
    lattice.setflags(write=False)
    return PlanResult(ok=True, tier=outcome.tier, waypoints=tuple(waypoints), length_m=length,
                      turns=turns, cost=outcome.cost * grid.resolution_m / STRAIGHT,
                      expansions=expansions, reason="; ".join(reasons), lattice=lattice)


def plan_over_tiers(grid: OccupancyGrid, maps_of: Callable[[int], TierMaps], start: Waypoint,
                    goal_xy: tuple[float, float], goal_yaw_rad: float | None,
                    planning: PlanningConfig, workspace: SearchWorkspace,
                    known_failures: dict[int, TierOutcome] | None = None,
                    failures: dict[int, TierOutcome] | None = None,
                    memories: dict[int, HeuristicMemory] | None = None) -> PlanResult:
    """Tier 1, then 2, then 3 until one finds a path; ``maps_of(tier)`` supplies the maps.

    ``known_failures`` holds tiers already known to fail for this request (their search is
    skipped); the tiers that failed in this call are written to ``failures``. ``memories``
    holds each tier's heuristic memory (see :func:`search_tier`).
    """
    check_grid(grid)
    if not math.isfinite(start.yaw_rad):
        raise PlanningError(f"start yaw must be finite, got {start.yaw_rad!r}")
    if goal_yaw_rad is not None and not math.isfinite(goal_yaw_rad):
        raise PlanningError(f"goal yaw must be finite or absent, got {goal_yaw_rad!r}")
    start_rc = locate(grid, start.x_m, start.y_m, "start")
    goal_rc = locate(grid, goal_xy[0], goal_xy[1], "goal")
    reasons: list[str] = []
    expansions = 0
    for tier in TIERS:
        maps = maps_of(tier)
        known = None if known_failures is None else known_failures.get(tier)
        if known is not None:
            outcome = TierOutcome(tier, -1, 0, _NO_STATES, known.reason)
        else:
            outcome = search_tier(maps, start_rc, start.yaw_rad, goal_rc, goal_yaw_rad, planning,
                                  grid.resolution_m, workspace, memories)
        expansions += outcome.expansions
        if outcome.cost < 0 and failures is not None:
            failures[tier] = outcome
        if outcome.cost >= 0:
            return assemble(grid, maps, outcome, start, goal_xy, goal_yaw_rad, expansions, reasons)
        reasons.append(outcome.reason)
        if tier == TIERS[-1]:
            if not maps.forward_free[start_rc]:
                raise StartBlockedError(f"start ({start.x_m:.3f}, {start.y_m:.3f}) m is inside the "
                                        f"inflated obstacles even in tier {tier}")
            if not maps.forward_free[goal_rc]:
                raise GoalBlockedError(f"goal ({goal_xy[0]:.3f}, {goal_xy[1]:.3f}) m is inside the "
                                       f"inflated obstacles even in tier {tier}")
    return PlanResult(ok=False, tier=0, waypoints=(), length_m=0.0, turns=0, cost=math.inf,
                      expansions=expansions, reason="no path in any tier: " + "; ".join(reasons))


class Planner:
    """Plans from scratch on each call (see :class:`marted.planning.replan.Replanner` for reuse).

    Holds a search workspace, so one planner serves one caller at a time.
    """

    def __init__(self, rover: RoverConfig, planning: PlanningConfig) -> None:
        self.rover = rover
        self.planning = planning
        self.workspace = SearchWorkspace()

    def tier_maps(self, grid: OccupancyGrid, tier: int) -> TierMaps:
        return build_tier_maps(grid, tier, self.rover, self.planning)

    def plan(self, grid: OccupancyGrid, start: Waypoint, goal_xy: tuple[float, float],
             goal_yaw_rad: float | None = None) -> PlanResult:
        check_grid(grid)
        cache: dict[int, TierMaps] = {}

        def maps_of(tier: int) -> TierMaps:
            if tier not in cache:
                cache[tier] = self.tier_maps(grid, tier)
            return cache[tier]

        return plan_over_tiers(grid, maps_of, start, goal_xy, goal_yaw_rad, self.planning, self.workspace)
