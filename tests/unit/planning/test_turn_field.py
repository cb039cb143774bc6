"""The turn field: exact fewest turns over the lattice, and the A* that uses it stays optimal."""

from __future__ import annotations

import numpy as np
from lattice_reference import dijkstra
from test_astar import path_cost, random_case

from marted.config import PlanningConfig, RoverConfig
from marted.planning.astar import NO_ROUTE, STRAIGHT, SearchWorkspace, pad, run_search, turn_field
from marted.planning.layout import random_rmc_layout
from marted.planning.planner import lattice_heading, locate
from marted.planning.tiers import build_tier_maps

DX = (1, 1, 0, -1, -1, -1, 0, 1)
DY = (0, 1, 1, 1, 0, -1, -1, -1)


def fewest_turns(fwd, turn, gr, gc, gh):
    """Reference: relax T(s) = min(T(forward), T(turn) + 1) to a fixed point (no levels, no rays)."""
    rows, cols = fwd.shape
    t = np.full((rows, cols, 8), NO_ROUTE, dtype=np.int64)
    for h in range(8):
        if gh < 0 or h == gh:
            t[gr, gc, h] = 0
    changed = True
    while changed:
        changed = False
        for r in range(rows):
            for c in range(cols):
                if not fwd[r, c]:
                    continue
                for h in range(8):
                    if (r, c) == (gr, gc) and (gh < 0 or h == gh):
                        continue
                    best = t[r, c, h]
                    nr, nc = r + DY[h], c + DX[h]
                    if (0 <= nr < rows and 0 <= nc < cols and fwd[nr, nc]
                            and (h % 2 == 0 or (fwd[r, nc] and fwd[nr, c]))):
                        best = min(best, t[nr, nc, h])
                    if turn[r, c]:
                        best = min(best, t[r, c, (h + 1) % 8] + 1, t[r, c, (h + 7) % 8] + 1)
                    if best < t[r, c, h]:
                        t[r, c, h] = best
                        changed = True
    return t


def test_turn_field_equals_a_fixed_point_reference_on_150_random_grids():
    rng = np.random.default_rng(5)
    reachable = 0
    for trial in range(150):
        rows, cols = (int(v) for v in rng.integers(3, 14, size=2))
        fwd = rng.random((rows, cols)) > rng.uniform(0.05, 0.4)
        # Turn cells outside the Forward Grid too: a state exists only in a Forward-free cell.
        turn = rng.random((rows, cols)) > rng.uniform(0.0, 0.7)
        if trial % 2:
            turn &= fwd
        gr, gc = int(rng.integers(rows)), int(rng.integers(cols))
        gh = int(rng.integers(-1, 8))
        width = cols + 2
        t = turn_field(pad(fwd.view(np.uint8)), pad(turn.view(np.uint8)), width, (gr + 1) * width + gc + 1, gh)
        ref = fewest_turns(fwd, turn, gr, gc, gh)
        got = t.reshape(rows + 2, cols + 2, 8)
        assert np.array_equal(got[1:-1, 1:-1], ref), trial
        assert (got[0] == NO_ROUTE).all() and (got[-1] == NO_ROUTE).all()  # the padding
        reachable += int((ref < NO_ROUTE).sum())
    assert reachable > 10_000


def test_search_through_the_turn_field_equals_exhaustive_dijkstra():
    """quick_expansions=0 stops the first attempt at once, so every search runs with the field."""
    rng = np.random.default_rng(77)
    ws = SearchWorkspace()
    checked = found = 0
    while checked < 200:
        case = random_case(rng)
        if case is None:
            continue
        fwd, turn, cs, cd, turn_cost, start, goal = case
        ref = dijkstra(fwd, turn, cs, cd, turn_cost, start, goal)
        cost, _, states = run_search(ws, fwd.view(np.uint8), turn.view(np.uint8), cs, cd,
                                     turn_cost, start, goal, quick_expansions=0)
        assert cost == ref, (checked, start, goal)
        if ref >= 0:
            assert path_cost(states, fwd, turn, cs, cd, turn_cost, fwd.shape[1]) == cost
        found += ref >= 0
        checked += 1
    assert found >= 100


def test_the_field_cuts_a_detour_search_and_keeps_its_cost():
    """A rock on the straight line: the tabulated bound expands every state within the extra
    turns' slack; the field knows the turns and leaves far fewer."""
    rover, planning = RoverConfig(), PlanningConfig()
    grid = random_rmc_layout(3, 0.05).grid
    cells = grid.cells.copy()
    sr, sc = locate(grid, 0.8, 1.9, "start")
    gr, gc = locate(grid, 6.2, 1.9, "goal")
    cells[:, :] = 0
    cells[sr - 3:sr + 4, (sc + gc) // 2 - 3:(sc + gc) // 2 + 4] = 1  # one convex rock between them
    grid = type(grid)(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, None, 0.0)
    maps = build_tier_maps(grid, 1, rover, planning)
    fwd, turn = maps.forward_free.view(np.uint8), maps.turn_free.view(np.uint8)
    turn_cost = round(planning.turn_penalty_m / grid.resolution_m * STRAIGHT)
    start = (sr, sc, lattice_heading(0.0)[0])
    ws = SearchWorkspace()
    plain = run_search(ws, fwd, turn, maps.cost_straight, maps.cost_diag, turn_cost, start, (gr, gc, -1),
                       quick_expansions=10**9)
    fielded = run_search(ws, fwd, turn, maps.cost_straight, maps.cost_diag, turn_cost, start, (gr, gc, -1),
                         quick_expansions=0)
    assert plain[0] == fielded[0] > 0
    assert fielded[1] < plain[1] / 3, (fielded[1], plain[1])
