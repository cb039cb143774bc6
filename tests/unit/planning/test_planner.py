"""The planner facade on RMC arena layouts: valid paths, smoothing, tiers, errors."""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.lattice import DX, DY
from marted.planning.layout import boxed_goal, random_rmc_layout
from marted.planning.planner import (
    TURN_MIN_RAD,
    GoalBlockedError,
    GridError,
    OffGridError,
    Planner,
    PlanResult,
    StartBlockedError,
)
from marted.planning.smooth import line_free
from marted.planning.tiers import build_tier_maps, tier_radii

ROVER = RoverConfig()
PLANNING = PlanningConfig()


def open_grid(rows=76, cols=148, res=0.05):
    return OccupancyGrid(0.0, 0.0, res, np.zeros((rows, cols), dtype=np.uint8))


def check_result(grid, result: PlanResult, start: Waypoint, goal_yaw_rad=None, planning=PLANNING):
    """Every lattice move legal; every straight leg clear when sampled finely; every turn at a
    Turn-Grid-free cell."""
    assert result.ok and result.tier in (1, 2, 3)
    maps = build_tier_maps(grid, result.tier, ROVER, planning)
    fwd, turn = maps.forward_free, maps.turn_free
    lat = result.lattice
    for k in range(len(lat)):
        r, c, h = (int(v) for v in lat[k])
        assert fwd[r, c]
        if k:
            pr, pc, ph = (int(v) for v in lat[k - 1])
            if (pr, pc) == (r, c):
                assert turn[r, c], "lattice turn outside the Turn Grid"
            else:
                assert (r - pr, c - pc) == (int(DY[h]), int(DX[h])) and h == ph
                if h % 2:
                    assert fwd[pr, c] and fwd[r, pc]
    wps = result.waypoints
    assert len(wps) >= 2
    assert (wps[0].x_m, wps[0].y_m) == (start.x_m, start.y_m)
    cells = [grid.cell_of(w.x_m, w.y_m) for w in wps]
    res = grid.resolution_m
    length = 0.0
    for (r0, c0), (r1, c1), a, b in zip(cells, cells[1:], wps, wps[1:], strict=False):
        assert line_free(fwd.view(np.uint8), r0, c0, r1, c1)
        # Independent check: sample the centre-to-centre segment finely; every cell it passes,
        # including both cells beside a corner it grazes, is Forward-free.
        n = max(2, int(math.hypot(r1 - r0, c1 - c0) * 40))
        for t in np.linspace(0.0, 1.0, n):
            y = r0 + 0.5 + t * (r1 - r0)
            x = c0 + 0.5 + t * (c1 - c0)
            for ex in (-1e-6, 1e-6):
                for ey in (-1e-6, 1e-6):
                    assert fwd[math.floor(y + ey), math.floor(x + ex)], "leg cuts a blocked cell"
        length += math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
    assert result.length_m == pytest.approx(length)
    heading = start.yaw_rad
    turns = 0
    tol = math.radians(planning.align_tolerance_deg)
    for k, (w, (r, c)) in enumerate(zip(wps, cells, strict=True)):
        delta = abs((w.yaw_rad - heading + math.pi) % (2 * math.pi) - math.pi)
        if delta > TURN_MIN_RAD:
            turns += 1
            # Outside the Turn Grid only a small alignment at the start or goal point is allowed.
            assert turn[r, c] or (k in (0, len(wps) - 1) and delta <= tol), f"turn at waypoint {k}"
        if k + 1 < len(wps):
            nxt = wps[k + 1]
            if math.hypot(nxt.x_m - w.x_m, nxt.y_m - w.y_m) > 1e-9:
                assert w.yaw_rad == pytest.approx(math.atan2(nxt.y_m - w.y_m, nxt.x_m - w.x_m))
        heading = w.yaw_rad
    assert turns == result.turns
    if goal_yaw_rad is not None:
        assert wps[-1].yaw_rad == pytest.approx(goal_yaw_rad)
    assert res > 0


@pytest.mark.parametrize("seed", range(16))
def test_random_rmc_layouts_give_valid_smoothed_paths(seed):
    rng = np.random.default_rng(100 + seed)
    layout = random_rmc_layout(seed, 0.05)
    planner = Planner(ROVER, PLANNING)
    start = Waypoint(float(rng.uniform(0.8, 1.2)), float(rng.uniform(0.8, 3.0)),
                     float(rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2])))
    goal_yaw = None if seed % 2 else float(rng.uniform(-math.pi, math.pi))
    # A goal with a yaw must be where the rover can turn (else it may be legitimately unreachable).
    turn_free = build_tier_maps(layout.grid, 1, ROVER, PLANNING).turn_free
    while True:
        goal = (float(rng.uniform(4.8, 6.5)), float(rng.uniform(0.8, 3.0)))
        if turn_free[layout.grid.cell_of(*goal)]:
            break
    result = planner.plan(layout.grid, start, goal, goal_yaw)
    check_result(layout.grid, result, start, goal_yaw)
    # Smoothing only removes waypoints: never more legs than the lattice path has turn cells.
    lat = result.lattice
    lattice_turns = int(np.all(lat[1:, :2] == lat[:-1, :2], axis=1).sum())
    assert len(result.waypoints) <= lattice_turns + 2
    assert result.cost >= math.hypot(goal[0] - start.x_m, goal[1] - start.y_m) - 0.1


def test_smoothing_removes_stair_steps():
    grid = open_grid()
    start = Waypoint(1.025, 1.025, 0.0)
    result = Planner(ROVER, PLANNING).plan(grid, start, (6.025, 2.525))
    check_result(grid, result, start)
    # Open ground: the lattice needs a 45 deg leg plus a straight one; the line test joins them
    # into one straight leg (turn at the start, none on the way).
    lat = result.lattice
    assert len(lat) > 100 and int(np.all(lat[1:, :2] == lat[:-1, :2], axis=1).sum()) == 1
    assert len(result.waypoints) == 2
    assert result.turns == 1
    assert result.length_m == pytest.approx(math.hypot(5.0, 1.5))


def test_smoothing_never_cuts_an_obstacle_corner():
    cells = np.zeros((76, 148), dtype=np.uint8)
    cells[30:76, 60:64] = Cell.CONVEX  # a wall from the top, the route must go round its end
    grid = OccupancyGrid(0.0, 0.0, 0.05, cells)
    start = Waypoint(1.0, 3.0, 0.0)
    result = Planner(ROVER, PLANNING).plan(grid, start, (6.0, 3.0), 0.0)
    check_result(grid, result, start, 0.0)
    assert result.turns >= 2
    # Every leg keeps the Forward clearance from the wall's corner cell (sampled continuously).
    maps = build_tier_maps(grid, result.tier, ROVER, PLANNING)
    corner_x, corner_y = 60 * 0.05, 30 * 0.05
    wps = result.waypoints
    for a, b in itertools.pairwise(wps):
        for t in np.linspace(0, 1, 400):
            x = a.x_m + t * (b.x_m - a.x_m)
            y = a.y_m + t * (b.y_m - a.y_m)
            d = math.hypot(max(corner_x - x, 0, x - 64 * 0.05), max(corner_y - y, 0))
            assert d >= maps.forward_radius_m - 0.05 * math.sqrt(2) / 2 - 1e-9


def test_boxed_in_goal_triggers_tier_3():
    layout = boxed_goal(random_rmc_layout(3, 0.05), (6.0, 1.9))
    start = Waypoint(0.75, 1.0, 0.0)
    result = Planner(ROVER, PLANNING).plan(layout.grid, start, (6.0, 1.9))
    check_result(layout.grid, result, start)
    assert result.tier == 3
    assert "tier 1: goal enclosed" in result.reason and "tier 2: goal enclosed" in result.reason
    # The path crosses the shallow crater floor of the opening.
    lat = result.lattice
    assert (layout.grid.cells[lat[:, 0], lat[:, 1]] == Cell.CONCAVE).any()


def test_narrow_gap_triggers_tier_2():
    # A gap between two walls wide enough for the reduced margin only: with an even number n of
    # free rows, the best row centre is (n/2 - 1/2) cells from each wall.
    res = 0.05
    r1 = tier_radii(1, ROVER, PLANNING)[0]
    r2 = tier_radii(2, ROVER, PLANNING)[0]
    gap_cells = 2 * math.ceil(r2 / res + 0.5)
    assert (gap_cells / 2 - 0.5) * res < r1  # tier 1 cannot pass by construction
    cells = np.zeros((76, 148), dtype=np.uint8)
    bottom = 38 - gap_cells // 2
    cells[bottom + gap_cells:, 70:74] = Cell.CONVEX
    cells[:bottom, 70:74] = Cell.CONVEX
    grid = OccupancyGrid(0.0, 0.0, res, cells)
    y = (bottom + gap_cells / 2) * res
    start = Waypoint(1.0, y, 0.0)
    result = Planner(ROVER, PLANNING).plan(grid, start, (6.0, y), 0.0)
    check_result(grid, result, start, 0.0)
    assert result.tier == 2 and result.reason.startswith("tier 1:")
    assert len(result.waypoints) <= 3


def test_lower_tiers_keep_tier_1_margin_to_the_walls():
    # Tiers 2 and 3 squeeze past detected obstacles, never closer to a wall: a turn in place a
    # few centimetres further from the start wall than the half-diagonal touched it on the move.
    res = 0.05
    cells = np.zeros((76, 148), dtype=np.uint8)
    cells[30:34, 70:74] = Cell.CONVEX
    grid = OccupancyGrid(0.0, 0.0, res, cells)
    one = build_tier_maps(grid, 1, ROVER, PLANNING)
    fwd_r, turn_r = tier_radii(1, ROVER, PLANNING)
    centres = (np.arange(148) + 0.5) * res
    for tier in (2, 3):
        maps = build_tier_maps(grid, tier, ROVER, PLANNING)
        assert np.array_equal(maps.turn_free[:, 0:40], one.turn_free[:, 0:40])
        assert centres[np.argmax(maps.turn_free[38])] >= turn_r
        assert centres[np.argmax(maps.forward_free[38])] >= fwd_r
        # Around the rock the smaller margin still frees cells tier 1 blocks.
        assert maps.turn_free.sum() > one.turn_free.sum()


def test_enclosed_goal_is_an_explicit_no_path():
    cells = np.zeros((76, 148), dtype=np.uint8)
    yy, xx = np.mgrid[0:76, 0:148]
    ring = np.abs(np.hypot(xx - 120, yy - 38) - 16) < 2
    cells[ring] = Cell.CONVEX
    grid = OccupancyGrid(0.0, 0.0, 0.05, cells)
    result = Planner(ROVER, PLANNING).plan(grid, Waypoint(1.0, 1.9, 0.0), (6.025, 1.925))
    assert not result.ok and result.tier == 0 and result.waypoints == ()
    assert result.reason.startswith("no path in any tier: tier 1: goal enclosed")
    assert "tier 3:" in result.reason and math.isinf(result.cost)


def test_bad_requests_raise_clear_errors():
    planner = Planner(ROVER, PLANNING)
    layout = random_rmc_layout(0, 0.05)
    grid = layout.grid
    with pytest.raises(OffGridError, match=r"goal \(8.000, 1.000\) m is off the grid"):
        planner.plan(grid, Waypoint(1.0, 1.0, 0.0), (8.0, 1.0))
    with pytest.raises(OffGridError, match=r"start .* is not a finite point"):
        planner.plan(grid, Waypoint(float("nan"), 1.0, 0.0), (5.0, 1.0))
    rock_x, rock_y, _ = layout.rocks[0]
    with pytest.raises(GoalBlockedError, match=r"goal .* inside the inflated obstacles even in tier 3"):
        planner.plan(grid, Waypoint(1.0, 1.9, 0.0), (rock_x, rock_y))
    with pytest.raises(StartBlockedError, match=r"start .* inside the inflated obstacles even in tier 3"):
        planner.plan(grid, Waypoint(0.1, 0.1, 0.0), (6.0, 1.9))
    with pytest.raises(GridError, match="uint8"):
        planner.plan(OccupancyGrid(0, 0, 0.05, np.zeros((10, 10), dtype=np.int32)), Waypoint(0.2, 0.2, 0), (0.3, 0.3))
    with pytest.raises(GridError, match="not a Cell class"):
        planner.plan(OccupancyGrid(0, 0, 0.05, np.full((10, 10), 7, dtype=np.uint8)), Waypoint(0.2, 0.2, 0), (0.3, 0.3))
    with pytest.raises(GridError, match="resolution"):
        planner.plan(OccupancyGrid(0, 0, float("nan"), np.zeros((10, 10), dtype=np.uint8)), Waypoint(0.2, 0.2, 0),
                     (0.3, 0.3))


def test_start_outside_turn_grid_needs_alignment():
    grid = open_grid()
    planner = Planner(ROVER, PLANNING)
    # Between the Forward and the Turn radius from the right-hand wall.
    fwd_r, turn_r = tier_radii(1, ROVER, PLANNING)
    y = (fwd_r + tier_radii(3, ROVER, PLANNING)[1]) / 2
    assert fwd_r < y < turn_r
    aligned = Waypoint(1.0, y, math.radians(5.0))
    result = planner.plan(grid, aligned, (6.0, y))
    assert result.ok and result.tier == 1 and result.turns == 1  # the 5 deg alignment
    skewed = Waypoint(1.0, y, math.radians(20.0))
    result = planner.plan(grid, skewed, (6.0, y))
    # Tier 2's smaller margin still leaves the start outside the Turn Grid: no tier can serve it.
    assert not result.ok
    assert "start outside the Turn Grid and its yaw 20.0 deg off" in result.reason


def test_unknown_cells_policy():
    cells = np.zeros((76, 148), dtype=np.uint8)
    cells[:, 70:74] = Cell.UNKNOWN  # an unseen band across the arena
    grid = OccupancyGrid(0.0, 0.0, 0.05, cells)
    start = Waypoint(1.0, 1.9, 0.0)
    crossing = Planner(ROVER, PLANNING).plan(grid, start, (6.0, 1.9))
    assert crossing.ok and crossing.turns == 0
    # Four unknown cells cost unknown_cost_factor each instead of 1.
    free = Planner(ROVER, PLANNING).plan(open_grid(), start, (6.0, 1.9))
    assert crossing.cost == pytest.approx(free.cost + 4 * 0.05 * (PLANNING.unknown_cost_factor - 1.0))
    blocked = Planner(ROVER, PLANNING.model_copy(update={"unknown_policy": "blocked"})).plan(
        grid, start, (6.0, 1.9))
    assert not blocked.ok and "goal enclosed" in blocked.reason


def test_thesis_turn_radius_frees_more_turning_room():
    grid = random_rmc_layout(4, 0.05).grid
    diag = build_tier_maps(grid, 1, ROVER, PLANNING)
    thesis = build_tier_maps(grid, 1, ROVER, PLANNING.model_copy(update={"turn_radius": "half_length"}))
    assert thesis.turn_free.sum() > diag.turn_free.sum()
    assert np.all(thesis.turn_free >= diag.turn_free)
    assert np.array_equal(thesis.forward_free, diag.forward_free)


def test_same_cell_start_and_goal_turns_in_place():
    grid = open_grid()
    start = Waypoint(3.0, 1.9, 0.0)
    result = Planner(ROVER, PLANNING).plan(grid, start, (3.0, 1.9), math.pi / 2)
    assert result.ok and result.turns == 1 and result.cost == pytest.approx(2 * PLANNING.turn_penalty_m)
    assert result.waypoints[-1].yaw_rad == pytest.approx(math.pi / 2)


_WARM_CHECK = """
import importlib, json
from marted.planning.warm import warm_up
warm_up()
mods = [importlib.import_module('marted.planning.' + m) for m in
        ('lattice', 'cost_to_go', 'turn_field', 'search', 'astar', 'replan', 'tiers', 'inflate', 'smooth',
         'planner', 'footprint')]
def signatures():
    return {m.__name__ + '.' + k: len(v.signatures) for m in mods for k, v in vars(m).items()
            if hasattr(v, 'signatures')}
before = signatures()
from marted.bench.cases_planning import BOXED_GOAL, GOAL, START, _moving_sweeps
from marted.config import PlanningConfig, RoverConfig
from marted.planning.layout import boxed_goal, random_rmc_layout
from marted.planning.planner import Planner
from marted.planning.replan import Replanner
rover, planning = RoverConfig(), PlanningConfig()
replanner, scratch = Replanner(rover, planning), Planner(rover, planning)
for grid, start in _moving_sweeps()[:30]:  # rocks on the path: long searches, repaired fields
    replanner.plan(grid, start, GOAL)
    scratch.plan(grid, start, GOAL)
boxed = boxed_goal(random_rmc_layout(0, 0.05), BOXED_GOAL).grid  # all three tiers
replanner.plan(boxed, START, BOXED_GOAL)
scratch.plan(boxed, START, BOXED_GOAL)
after = signatures()
print(json.dumps({k: [before.get(k, 0), v] for k, v in after.items() if before.get(k, 0) != v}))
"""


def test_warm_up_compiles_every_kernel_a_plan_or_replan_uses(tmp_path):
    """The daemon reports READY after warm_up(): no plan may compile a kernel later (a compile
    costs 0.1-1 s). Run in a fresh process with an empty kernel cache, so no earlier test has
    compiled anything for it."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", _WARM_CHECK], env=env, capture_output=True, text=True,
                         timeout=600, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}
