"""Replanning with a learned heuristic (Adaptive A*): still optimal, and it actually learns."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lattice_reference import dijkstra

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.astar import HeuristicMemory, SearchWorkspace, run_search
from marted.planning.lattice import DIAGONAL, STRAIGHT
from marted.planning.layout import random_rmc_layout
from marted.planning.planner import Planner, PlanningError
from marted.planning.replan import Replanner
from marted.planning.search import EPOCH_SHIFT, MAX_EPOCH

ROVER = RoverConfig()
PLANNING = PlanningConfig()


def test_learned_heuristic_stays_optimal_while_cells_get_blocked_and_the_start_moves():
    rng = np.random.default_rng(5)
    ws = SearchWorkspace()
    fresh_ws = SearchWorkspace()
    steps = learned_exp = fresh_exp = 0
    while steps < 120:
        rows, cols = int(rng.integers(10, 20)), int(rng.integers(10, 20))
        fwd = rng.random((rows, cols)) > 0.12
        turn = fwd & (rng.random((rows, cols)) > 0.3)
        factor = np.where(rng.random((rows, cols)) < 0.15, 3.0, 1.0)
        cs = np.rint(STRAIGHT * factor).astype(np.int64)
        cd = np.rint(DIAGONAL * factor).astype(np.int64)
        turn_cost = int(rng.choice([300, 2000, 8000]))
        fwd[0, 0] = turn[0, 0] = fwd[rows - 1, cols - 1] = True
        start, goal = (0, 0, int(rng.integers(8))), (rows - 1, cols - 1, int(rng.integers(-1, 8)))
        memory = HeuristicMemory((rows, cols), goal)
        for _ in range(8):
            u8 = fwd.view(np.uint8), turn.view(np.uint8)
            ref = dijkstra(fwd, turn, cs, cd, turn_cost, start, goal)
            cost, expansions, states = run_search(ws, *u8, cs, cd, turn_cost, start, goal, memory=memory)
            plain, plain_exp, _ = run_search(fresh_ws, *u8, cs, cd, turn_cost, start, goal)
            assert cost == ref == plain, (steps, start, goal)
            steps += 1
            if ref < 0:
                break
            learned_exp += expansions
            fresh_exp += plain_exp
            # The rover drives a few states along the path; the sweep then blocks cells or makes
            # them dearer (never freer: that would call for a new memory).
            k = int(rng.integers(0, max(1, len(states) // 2)))
            cell, h = divmod(int(states[k]), 8)
            start = (cell // cols, cell % cols, h)
            for _ in range(int(rng.integers(1, 4))):
                r, c = int(rng.integers(rows)), int(rng.integers(cols))
                if (r, c) in (start[:2], goal[:2]):
                    continue
                kind = int(rng.integers(3))
                if kind == 0:
                    fwd[r, c] = turn[r, c] = False
                elif kind == 1:
                    turn[r, c] = False
                else:
                    cs[r, c] = max(cs[r, c], 3 * STRAIGHT)
                    cd[r, c] = max(cd[r, c], 3 * DIAGONAL)
    # The learned values sharpen the heuristic: fewer expansions over the campaign.
    assert learned_exp < 0.9 * fresh_exp, (learned_exp, fresh_exp)


def test_on_an_unchanged_grid_a_moved_start_needs_fewer_expansions():
    rng = np.random.default_rng(8)
    ws = SearchWorkspace()
    checked = total = total_plain = 0
    while checked < 20:
        rows, cols = 24, 30
        fwd = rng.random((rows, cols)) > 0.15
        fwd[2, 2] = fwd[rows - 3, cols - 3] = True
        u8 = fwd.view(np.uint8)
        cs = np.full((rows, cols), STRAIGHT, dtype=np.int64)
        cd = np.full((rows, cols), DIAGONAL, dtype=np.int64)
        goal = (rows - 3, cols - 3, -1)
        memory = HeuristicMemory((rows, cols), goal)
        cost, _, states = run_search(ws, u8, u8, cs, cd, 3000, (2, 2, 0), goal, memory=memory)
        if cost < 0 or len(states) < 10:
            continue
        # The rover moved along the path: the learned values are exact along the rest of it,
        # so the search expands that rest plus states tied with it, fewer than a fresh search.
        k = len(states) // 3
        cell, h = divmod(int(states[k]), 8)
        again, expansions, rest = run_search(ws, u8, u8, cs, cd, 3000, (cell // cols, cell % cols, h), goal,
                                             memory=memory)
        plain, plain_exp, _ = run_search(SearchWorkspace(), u8, u8, cs, cd, 3000,
                                         (cell // cols, cell % cols, h), goal)
        assert 0 <= again == plain <= cost
        assert expansions >= len(rest)
        total += expansions
        total_plain += plain_exp
        checked += 1
    assert total < 0.75 * total_plain, (total, total_plain)


def test_a_memory_for_another_goal_is_rejected():
    fwd = np.ones((6, 6), dtype=np.uint8)
    cs = np.full((6, 6), STRAIGHT, dtype=np.int64)
    cd = np.full((6, 6), DIAGONAL, dtype=np.int64)
    memory = HeuristicMemory((6, 6), (5, 5, -1))
    with pytest.raises(ValueError, match=r"heuristic memory is for goal \(5, 5, -1\) on \(6, 6\), "
                                         r"not goal \(4, 5, -1\) on \(6, 6\)"):
        run_search(SearchWorkspace(), fwd, fwd, cs, cd, 100, (0, 0, 0), (4, 5, -1), memory=memory)


def test_a_forgotten_memory_keeps_no_value_of_its_old_goal():
    """Forgetting is a new epoch, not a cleared array: values learned toward a far goal (too high
    for a near one) must not count in searches toward the new goal."""
    rng = np.random.default_rng(9)
    ws = SearchWorkspace()
    checked = 0
    while checked < 30:
        rows, cols = 16, 24
        fwd = rng.random((rows, cols)) > 0.1
        fwd[1, 1] = fwd[rows - 2, cols - 2] = True
        u8 = fwd.view(np.uint8)
        cs = np.full((rows, cols), STRAIGHT, dtype=np.int64)
        cd = np.full((rows, cols), DIAGONAL, dtype=np.int64)
        far = (rows - 2, cols - 2, -1)
        memory = HeuristicMemory((rows, cols), far)
        cost, _, states = run_search(ws, u8, u8, cs, cd, 2000, (1, 1, 0), far, memory=memory)
        if cost < 0 or len(states) < 12:
            continue
        cell = int(states[len(states) // 2]) // 8
        near = (cell // cols, cell % cols, -1)
        memory.forget(near)
        fresh = run_search(SearchWorkspace(), u8, u8, cs, cd, 2000, (1, 1, 0), near)
        first = run_search(ws, u8, u8, cs, cd, 2000, (1, 1, 0), near, memory=memory)
        again = run_search(ws, u8, u8, cs, cd, 2000, (1, 1, 0), near, memory=memory)
        assert first[0] == again[0] == fresh[0] == dijkstra(fwd, fwd, cs, cd, 2000, (1, 1, 0), near)
        assert first[1] == fresh[1]  # nothing learned counts before the first search of an epoch
        # Values of an old epoch anywhere (here random, far above any true cost) count for nothing.
        old_epoch = memory.epoch - 1
        stale = (old_epoch << EPOCH_SHIFT) | rng.integers(10**5, 10**7, size=memory.learned.size)
        untaught = memory.learned >> EPOCH_SHIFT != memory.epoch
        memory.learned[untaught] = stale[untaught]
        other = (int(rng.integers(rows)), int(rng.integers(cols)), int(rng.integers(8)))
        if fwd[other[:2]]:
            assert (run_search(ws, u8, u8, cs, cd, 2000, other, near, memory=memory)[0]
                    == dijkstra(fwd, fwd, cs, cd, 2000, other, near))
        checked += 1


def sweep(grid, rng, path, free_again):
    """A new sweep: rocks on the path ahead, sometimes cells seen FREE (unknown or old rocks)."""
    cells = grid.cells.copy()
    depth = grid.depth_m.copy()
    if len(path) > 4:
        r, c = (int(v) for v in path[int(rng.integers(len(path) // 3, len(path) - 2)), :2])
        cells[r:r + 2, c:c + 2] = Cell.CONVEX
        depth[r:r + 2, c:c + 2] = np.nan
    if free_again:
        rows, cols = cells.shape
        r, c = int(rng.integers(0, rows - 6)), int(rng.integers(0, cols - 6))
        cells[r:r + 6, c:c + 6] = Cell.FREE
        depth[r:r + 6, c:c + 6] = np.nan
    return OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, depth, grid.t_s + 1.0)


def test_replan_equals_a_fresh_plan_with_a_moving_start_and_cells_freed_again():
    rng = np.random.default_rng(23)
    goal = (6.2, 2.0)
    replanner = Replanner(ROVER, PLANNING)
    fresh = Planner(ROVER, PLANNING)
    learned = freed = compared = layouts = 0
    grid, start = None, None
    for _ in range(40):
        if grid is None:
            grid = random_rmc_layout(100 + layouts, 0.05).grid
            start = Waypoint(0.9, 1.6, 0.0)
            layouts += 1
        try:
            b = fresh.plan(grid, start, goal, 0.0)
        except PlanningError as err:
            with pytest.raises(type(err)) as caught:
                replanner.plan(grid, start, goal, 0.0)
            assert str(caught.value) == str(err)
            grid = None
            continue
        a = replanner.plan(grid, start, goal, 0.0)
        assert (a.ok, a.tier, a.cost) == (b.ok, b.tier, b.cost)
        compared += 1
        learned += replanner.stats.learned_tiers > 0
        if not a.ok or len(a.lattice) < 12:
            grid = None  # blocked, or arrived: the next mission leg on a new field
            continue
        # Drive a few cells along the plan, then sweep.
        r, c, h = (int(v) for v in a.lattice[int(rng.integers(2, 6))])
        x, y = grid.centre_of(r, c)
        start = Waypoint(x, y, h * math.pi / 4.0)
        free_again = bool(rng.random() < 0.3)
        grid = sweep(grid, rng, a.lattice, free_again)
        freed += free_again
    assert compared >= 30 and learned >= 10 and freed >= 5


def test_the_epoch_count_wraps_by_clearing_the_learned_values():
    memory = HeuristicMemory((4, 5), (3, 4, -1))
    memory.learned[:] = (memory.epoch << EPOCH_SHIFT) | 7
    memory.epoch = MAX_EPOCH - 1
    memory.forget((0, 0, -1))
    assert memory.epoch == 1 and not memory.learned.any() and memory.goal == (0, 0, -1)
