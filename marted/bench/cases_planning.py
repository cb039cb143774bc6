"""Planning benchmarks: the full arena (7.38 x 3.78 m) with random RMC layouts.

Each timed call is a whole plan from a grid: inflation of the tiers it needs, the A* runs and
the post-processing. Calls cycle through several seeded layouts, so the median and p99 cover
more than one obstacle field. Goals (issue 6): clear path <= 2 ms median, boxed-in goal with
all three tiers <= 10 ms worst (compare the p99), both at 50 mm; 25 mm is reported.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np

from marted.bench import BenchCase
from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.layout import boxed_goal, random_rmc_layout
from marted.planning.planner import Planner, warm_up
from marted.planning.replan import Replanner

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


def _stream(on_path: bool, incremental: bool) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        warm_up()
        rover, planning = RoverConfig(), PlanningConfig()
        grids = _sweeps(on_path)
        planner: Planner | Replanner = Replanner(rover, planning) if incremental else Planner(rover, planning)
        planner.plan(grids[0], START, GOAL)
        it = itertools.cycle(grids[1:])

        def call() -> object:
            return planner.plan(next(it), START, GOAL)

        return call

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
    BenchCase("planning.sweep_far_scratch_50mm", "ms", _stream(False, False), repeats=SWEEPS - 1,
              note="each sweep adds a rock away from the path; plan from scratch"),
    BenchCase("planning.sweep_far_replan_50mm", "ms", _stream(False, True), repeats=SWEEPS - 1,
              note="the same sweeps through the Replanner (maps patched, old path certified)"),
    BenchCase("planning.sweep_on_path_scratch_50mm", "ms", _stream(True, False), repeats=SWEEPS - 1,
              note="each sweep adds a rock on the current path; plan from scratch"),
    BenchCase("planning.sweep_on_path_replan_50mm", "ms", _stream(True, True), repeats=SWEEPS - 1,
              note="the same sweeps through the Replanner (maps patched, search again)"),
]
