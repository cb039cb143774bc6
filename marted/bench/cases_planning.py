"""Planning benchmarks: the full arena (7.38 x 3.78 m) with random RMC layouts.

Each timed call is a whole plan from a grid: inflation of the tiers it needs, the A* runs and
the post-processing. Calls cycle through several seeded layouts, so the median and p99 cover
more than one obstacle field. Goals (issue 6): clear path <= 2 ms median, boxed-in goal with
all three tiers <= 10 ms worst (compare the p99), both at 50 mm; 25 mm is reported.

The sweep cases time replanning on streams of grids (a rock per sweep, far from or on the
path, with a fixed or a moving start). The Replanner and a scratch Planner are timed on the
same call one after the other (:func:`paired_times`): on this shared 2-core machine separate
runs of one case moved by up to 1.5x, which swamped the difference. Calls where the
replanner saw a new field of obstacles (a stream that got too crowded restarts from a fresh
layout) are reported apart, as ``new_field``. D* Lite (:class:`DStarPlanner`, kept for
comparison; the Replanner does not use it) is timed on its own.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import time
from collections.abc import Callable

import numpy as np

from marted.bench import BenchCase
from marted.bench.peers.dstar import DStarLite
from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.lattice import STRAIGHT
from marted.planning.layout import boxed_goal, random_rmc_layout
from marted.planning.planner import Planner, PlanResult, TierOutcome, assemble, lattice_heading, locate
from marted.planning.replan import Replanner, changed_windows
from marted.planning.tiers import TierMaps, build_tier_maps
from marted.planning.warm import warm_up

START = Waypoint(0.75, 1.2, 0.0)
GOAL = (6.0, 2.0)
BOXED_GOAL = (6.0, 1.9)
LAYOUTS = 8


def _cycle(planner: Planner, cases: list[tuple[OccupancyGrid, tuple[float, float]]]) -> Callable[[], object]:
    it = itertools.cycle(cases)

    def call() -> object:
        grid, goal = next(it)
        return planner.plan(grid, START, goal)

    return call


def _clear(resolution_m: float) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        warm_up()
        planner = Planner(RoverConfig(), PlanningConfig())
        cases = []
        for seed in itertools.count():
            grid = random_rmc_layout(seed, resolution_m).grid
            result = planner.plan(grid, START, GOAL)
            if result.ok and result.tier == 1:  # a clear path: tier 1 answers
                cases.append((grid, GOAL))
            if len(cases) == LAYOUTS:
                break
        return _cycle(planner, cases)

    return setup


def _boxed(resolution_m: float) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        warm_up()
        planner = Planner(RoverConfig(), PlanningConfig())
        cases = []
        for seed in range(LAYOUTS):
            grid = boxed_goal(random_rmc_layout(seed, resolution_m), BOXED_GOAL).grid
            result = planner.plan(grid, START, BOXED_GOAL)
            if not (result.ok and result.tier == 3):
                raise RuntimeError(f"boxed layout {seed} did not need tier 3: {result.reason}")
            cases.append((grid, BOXED_GOAL))
        return _cycle(planner, cases)

    return setup


SWEEPS = 70


def _sweeps(on_path: bool) -> list[OccupancyGrid]:
    """A stream of sweeps, each adding one small rock to the last grid: on the current best
    path (every sweep forces a new search) or away from it (the old path can stand)."""
    rover, planning = RoverConfig(), PlanningConfig()
    planner = Planner(rover, planning)
    grid = random_rmc_layout(1, 0.05).grid
    rng = np.random.default_rng(7)
    grids = [grid]
    while len(grids) <= SWEEPS:
        result = planner.plan(grid, START, GOAL)
        cells = grid.cells.copy()
        if on_path and result.ok:
            # A rock a third of the way along the path, where sweeps see new obstacles first.
            r, c = (int(v) for v in result.lattice[len(result.lattice) // 3, :2])
            size = 2
        else:
            r, c = int(rng.integers(60, 76)), int(rng.integers(130, 148))  # a far mining-area corner
            size = 1
        cells[r - size:r + size, c - size:c + size] = Cell.CONVEX
        new = OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, grid.depth_m,
                            grid.t_s + 1.0)
        if planner.plan(new, START, GOAL).ok:
            grid = new
            grids.append(grid)
        else:
            # The field got too crowded to cross: carry on from a fresh layout.
            grid = random_rmc_layout(len(grids), 0.05).grid
            grids.append(grid)
    return grids


ADVANCE = 4  # lattice states the rover drives between sweeps (about 0.2 m)
LOOKAHEAD = 30  # the new rock lands this many states ahead on the path (about 1.5 m)


def _moving_sweeps() -> list[tuple[OccupancyGrid, Waypoint]]:
    """The daemon's pattern: the rover drives along its plan, each sweep adds a rock on the path
    ahead and the goal stays; near the goal (or when boxed in) a new field starts."""
    planner = Planner(RoverConfig(), PlanningConfig())
    seed = 1
    grid = random_rmc_layout(seed, 0.05).grid
    start = START
    out: list[tuple[OccupancyGrid, Waypoint]] = [(grid, start)]
    while len(out) <= SWEEPS:
        lat = planner.plan(grid, start, GOAL).lattice
        if len(lat) < ADVANCE + LOOKAHEAD + 20:
            seed += 1
            grid, start = random_rmc_layout(seed, 0.05).grid, START
            out.append((grid, start))
            continue
        r, c, h = (int(v) for v in lat[ADVANCE])
        x, y = grid.centre_of(r, c)
        moved = Waypoint(x, y, h * math.pi / 4.0)
        rr, cc = (int(v) for v in lat[ADVANCE + LOOKAHEAD, :2])
        cells = grid.cells.copy()
        cells[rr - 2:rr + 2, cc - 2:cc + 2] = Cell.CONVEX
        new = OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, grid.depth_m,
                            grid.t_s + 1.0)
        if planner.plan(new, moved, GOAL).ok:
            grid, start = new, moved
        else:
            seed += 1
            grid, start = random_rmc_layout(seed, 0.05).grid, START
        out.append((grid, start))
    return out


def _replay_stream(planner: Planner | Replanner | DStarPlanner,
                   stream: list[tuple[OccupancyGrid, Waypoint]]) -> Callable[[], object]:
    """Plan the first grid of ``stream`` untimed, then one grid (and start) per timed call."""
    planner.plan(stream[0][0], stream[0][1], GOAL)
    it = itertools.cycle(stream[1:])

    def call() -> object:
        grid, start = next(it)
        return planner.plan(grid, start, GOAL)

    return call


PASSES = 3  # passes over a stream for the paired sweep cases


def paired_times(stream: list[tuple[OccupancyGrid, Waypoint, tuple[float, float], float | None]],
                 rover: RoverConfig, planning: PlanningConfig,
                 passes: int = PASSES) -> dict[str, list[float]]:
    """Each query of ``stream`` planned by a Replanner and by a scratch Planner back to back,
    the order alternating call by call, ``passes`` times over with fresh planners (the first
    query of a pass untimed). Timing the two on the same call cancels the drift of a shared
    machine, which moved separate runs of one case by up to 1.5x here.

    Returns ms samples under ``replan_sweep``, ``scratch_sweep`` (a sweep changed part of the
    grid, the replanner's case), ``replan_new_field``, ``scratch_new_field`` (the replanner
    saw a new field of obstacles and started over) and ``ratio_sweep`` (replan / scratch per
    sweep call).
    """
    from marted.planning.planner import PlanningError

    out: dict[str, list[float]] = {k: [] for k in ("replan_sweep", "scratch_sweep", "replan_new_field",
                                                   "scratch_new_field", "ratio_sweep")}
    calls = 0
    for _ in range(passes):
        replanner, scratch = Replanner(rover, planning), Planner(rover, planning)
        for i, (grid, start, goal, yaw) in enumerate(stream):
            took = [0.0, 0.0]
            for k in ((0, 1) if calls % 2 else (1, 0)):
                planner: Planner | Replanner = (replanner, scratch)[k]
                t0 = time.perf_counter()
                with contextlib.suppress(PlanningError):  # a query the mission saw fail too
                    planner.plan(grid, start, goal, yaw)
                took[k] = (time.perf_counter() - t0) * 1e3
            calls += 1
            if i == 0:
                continue
            kind = "new_field" if replanner.stats.rebuilt else "sweep"
            out[f"replan_{kind}"].append(took[0])
            out[f"scratch_{kind}"].append(took[1])
            if kind == "sweep":
                out["ratio_sweep"].append(took[0] / took[1])
    return out


@functools.cache
def _paired(name: str) -> dict[str, list[float]]:
    warm_up()
    rover, planning = RoverConfig(), PlanningConfig()
    if name == "moving":
        stream = _moving_sweeps()
    else:
        stream = [(grid, START) for grid in _sweeps(name == "on_path")]
    return paired_times([(grid, start, GOAL, None) for grid, start in stream], rover, planning)


def _samples(name: str, key: str) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        if name == "new_field":  # both streams that start over
            return lambda: _paired("on_path")[key] + _paired("moving")[key]
        return lambda: _paired(name)[key]

    return setup


class DStarPlanner:
    """Tier 1 through D* Lite, for comparison with the Replanner's A* on the same streams.

    The maps are patched as the Replanner patches them when one window changed (each sweep of
    these streams adds one rock); more windows mean a new field here, and the maps and the D*
    Lite state start afresh. Where tier 1 has no path the scratch planner answers.
    """

    def __init__(self, rover: RoverConfig, planning: PlanningConfig) -> None:
        self.rover, self.planning = rover, planning
        self.fallback = Planner(rover, planning)
        self._grid: OccupancyGrid | None = None
        self._maps: TierMaps | None = None
        self.dstar: DStarLite | None = None

    def plan(self, grid: OccupancyGrid, start: Waypoint, goal_xy: tuple[float, float]) -> PlanResult:
        old_grid, old = self._grid, self._maps
        windows = changed_windows(old_grid, grid)[1] if old_grid is not None and old is not None else None
        if old is not None and windows is not None and len(windows) == 0:
            maps = old
        elif old is not None and windows is not None and len(windows) == 1:
            maps = build_tier_maps(grid, 1, self.rover, self.planning, previous=old, windows=windows)
        else:
            maps = build_tier_maps(grid, 1, self.rover, self.planning)
            self.dstar = None  # a new field: start afresh
        self._grid, self._maps = grid, maps
        sr, sc = locate(grid, start.x_m, start.y_m, "start")
        gr, gc = locate(grid, goal_xy[0], goal_xy[1], "goal")
        turn_cost = round(self.planning.turn_penalty_m / grid.resolution_m * STRAIGHT)
        if self.dstar is None or not self.dstar.fits(grid.shape, (gr, gc, -1), turn_cost):
            self.dstar = DStarLite(grid.shape, (gr, gc, -1), turn_cost)
        cost, processed, states = self.dstar.plan(maps.forward_free.view(np.uint8), maps.turn_free.view(np.uint8),
                                                  maps.cost_straight, maps.cost_diag,
                                                  (sr, sc, lattice_heading(start.yaw_rad)[0]))
        if cost < 0 or not maps.forward_free[sr, sc]:
            self.dstar = None
            return self.fallback.plan(grid, start, goal_xy)
        states.setflags(write=False)
        return assemble(grid, maps, TierOutcome(1, cost, processed, states, ""), start, goal_xy, None,
                        processed, [])


def _dstar(moving: bool) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        warm_up()
        rover, planning = RoverConfig(), PlanningConfig()
        stream = _moving_sweeps() if moving else [(grid, START) for grid in _sweeps(True)]
        planner = DStarPlanner(rover, planning)
        for grid, start in stream[:3]:  # compiles the kernels, then starts the stream afresh
            planner.plan(grid, start, GOAL)
        return _replay_stream(DStarPlanner(rover, planning), stream)

    return setup


CASES: list[BenchCase] = [
    BenchCase("planning.clear_50mm", "ms", _clear(0.05), repeats=80, goal=2.0,
              note="148 x 76 x 8 states, random RMC layouts, tier 1"),
    BenchCase("planning.boxed_3tiers_50mm", "ms", _boxed(0.05), repeats=40, goal=10.0,
              note="boxed-in goal, tiers 1 and 2 fail, tier 3 crosses a shallow crater; goal is the worst (p99)"),
    BenchCase("planning.clear_25mm", "ms", _clear(0.025), repeats=40,
              note="295 x 151 x 8 states, tier 1 (reported)"),
    BenchCase("planning.boxed_3tiers_25mm", "ms", _boxed(0.025), repeats=20,
              note="boxed-in goal at 25 mm (reported)"),
    BenchCase("planning.sweep_far_scratch_50mm", "ms", _samples("far", "scratch_sweep"), samples=True,
              note="each sweep adds a rock away from the path; from scratch (timed paired with the next)"),
    BenchCase("planning.sweep_far_replan_50mm", "ms", _samples("far", "replan_sweep"), samples=True,
              note="the same sweeps through the Replanner (maps patched, old path certified)"),
    BenchCase("planning.sweep_on_path_scratch_50mm", "ms", _samples("on_path", "scratch_sweep"), samples=True,
              note="each sweep adds a rock on the current path; from scratch (paired with the next)"),
    BenchCase("planning.sweep_on_path_replan_50mm", "ms", _samples("on_path", "replan_sweep"), samples=True,
              note="the same sweeps through the Replanner (maps patched, turn field repaired)"),
    BenchCase("planning.sweep_on_path_ratio", "x", _samples("on_path", "ratio_sweep"), samples=True,
              note="replan / scratch time of each on-path sweep (< 1: the replanner is faster)"),
    BenchCase("planning.sweep_moving_scratch_50mm", "ms", _samples("moving", "scratch_sweep"), samples=True,
              note="rover drives 4 states per sweep, a rock lands 30 states ahead on its path; scratch"),
    BenchCase("planning.sweep_moving_replan_50mm", "ms", _samples("moving", "replan_sweep"), samples=True,
              note="the same drive through the Replanner (maps patched, turn field repaired)"),
    BenchCase("planning.sweep_moving_ratio", "x", _samples("moving", "ratio_sweep"), samples=True,
              note="replan / scratch time of each sweep of the drive"),
    BenchCase("planning.new_field_scratch_50mm", "ms", _samples("new_field", "scratch_new_field"), samples=True,
              note="the streams' fresh layouts (the old field got too crowded to cross); scratch"),
    BenchCase("planning.new_field_replan_50mm", "ms", _samples("new_field", "replan_new_field"), samples=True,
              note="the same through the Replanner, which sees a new field and starts over"),
    BenchCase("planning.sweep_on_path_dstar_50mm", "ms", _dstar(False), repeats=SWEEPS - 1,
              note="the on-path sweeps through D* Lite, tier 1 (comparison; the Replanner uses A*)"),
    BenchCase("planning.sweep_moving_dstar_50mm", "ms", _dstar(True), repeats=SWEEPS - 1,
              note="the moving drive through D* Lite, tier 1 (comparison; the Replanner uses A*)"),
]
