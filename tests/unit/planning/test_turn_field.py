"""The turn field: exact fewest turns over the lattice, and the A* that uses it stays optimal."""

from __future__ import annotations

import numpy as np
from lattice_reference import dijkstra
from test_astar import path_cost, random_case

from marted.config import PlanningConfig, RoverConfig
from marted.planning import astar
from marted.planning.astar import HeuristicMemory, SearchWorkspace, run_search
from marted.planning.lattice import DIAGONAL, NO_ROUTE, STRAIGHT, TURN_BOUND, displacement_class
from marted.planning.layout import random_rmc_layout
from marted.planning.planner import lattice_heading, locate
from marted.planning.tiers import build_tier_maps
from marted.planning.turn_field import pad, repair_turn_field, turn_field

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


def _random_maps(rng, rows, cols):
    fwd = rng.random((rows, cols)) > rng.uniform(0.05, 0.3)
    turn = fwd & (rng.random((rows, cols)) > rng.uniform(0.0, 0.6))
    return fwd, turn


def _blocked_more(rng, fwd, turn, keep):
    """The maps after a sweep: some cells blocked, some only lost their Turn bit."""
    fwd2 = fwd & ~(rng.random(fwd.shape) < 0.15)
    turn2 = turn & fwd2 & ~(rng.random(fwd.shape) < 0.1)
    fwd2[keep] = fwd[keep]
    turn2[keep] = turn[keep] & fwd2[keep]
    return fwd2, turn2


def windowed_reference(fwd, turn, outside, r0, r1, c0, c1, gr, gc, gh):
    """Reference for repair_turn_field: a fixed point of T(s) = min(T(forward), T(turn) + 1) over
    the window's states, where a forward move out of the window is worth max(outside value,
    tabulated bound) there; values outside are ``outside`` unchanged (padded coordinates)."""
    t = outside.copy()
    t[r0:r1, c0:c1, :] = NO_ROUTE
    ge = gh if gh >= 0 else 8
    if r0 <= gr < r1 and c0 <= gc < c1:
        for h in range(8):
            if gh < 0 or h == gh:
                t[gr, gc, h] = 0
    changed = True
    while changed:
        changed = False
        for r in range(r0, r1):
            for c in range(c0, c1):
                if not fwd[r, c]:
                    continue
                for h in range(8):
                    best = t[r, c, h]
                    nr, nc = r + DY[h], c + DX[h]
                    if fwd[nr, nc] and (h % 2 == 0 or (fwd[r, nc] and fwd[nr, c])):
                        if r0 <= nr < r1 and c0 <= nc < c1:
                            best = min(best, t[nr, nc, h])
                        else:
                            bound = TURN_BOUND[h, displacement_class(gc - nc, gr - nr), ge]
                            best = min(best, max(int(outside[nr, nc, h]), int(bound)))
                    if turn[r, c]:
                        best = min(best, t[r, c, (h + 1) % 8] + 1, t[r, c, (h + 7) % 8] + 1)
                    if best < t[r, c, h]:
                        t[r, c, h] = best
                        changed = True
    return t


def test_a_repair_over_the_whole_grid_equals_a_fresh_field():
    rng = np.random.default_rng(11)
    for trial in range(150):
        _, cols, gr, gc, gh, fp, tp, _, _, repaired = _repair_case(rng, 1, whole=True)
        width = cols + 2
        assert np.array_equal(repaired, turn_field(fp, tp, width, (gr + 1) * width + gc + 1, gh)), trial


def _repair_case(rng, trial, whole=False):
    """Random maps, blocked further, and a random window of them (the whole grid if ``whole``)
    repaired: odd trials from the old maps' field, even ones from a field of zeros (the
    tabulated bound alone outside)."""
    rows, cols = (int(v) for v in rng.integers(3, 14, size=2))
    fwd, turn = _random_maps(rng, rows, cols)
    gr, gc, gh = int(rng.integers(rows)), int(rng.integers(cols)), int(rng.integers(-1, 8))
    fwd[gr, gc] = True
    width = cols + 2
    goal_cell = (gr + 1) * width + gc + 1
    old = (turn_field(pad(fwd.view(np.uint8)), pad(turn.view(np.uint8)), width, goal_cell, gh)
           if trial % 2 else np.zeros((rows + 2) * width * 8, dtype=np.int32))
    fwd2, turn2 = _blocked_more(rng, fwd, turn, (gr, gc))
    fp, tp = pad(fwd2.view(np.uint8)), pad(turn2.view(np.uint8))
    if whole:
        r0, r1, c0, c1 = 1, rows + 1, 1, cols + 1
    else:
        r0 = int(rng.integers(1, rows + 1))
        r1 = int(rng.integers(r0 + 1, rows + 2))
        c0 = int(rng.integers(1, cols + 1))
        c1 = int(rng.integers(c0 + 1, cols + 2))
    repaired = old.copy()
    n = repair_turn_field(fp, tp, width, repaired, r0, r1, c0, c1, goal_cell, gh, TURN_BOUND)
    assert n == (r1 - r0) * (c1 - c0) * 8
    return rows, cols, gr, gc, gh, fp, tp, old, (r0, r1, c0, c1), repaired


def test_a_repaired_window_solves_its_states_exactly_from_the_values_at_its_exits():
    rng = np.random.default_rng(12)
    for trial in range(150):
        rows, cols, gr, gc, gh, fp, tp, old, (r0, r1, c0, c1), repaired = _repair_case(rng, trial)
        width = cols + 2
        ref = windowed_reference(fp.reshape(rows + 2, width).astype(bool), tp.reshape(rows + 2, width).astype(bool),
                                 old.reshape(rows + 2, width, 8).astype(np.int64), r0, r1, c0, c1,
                                 gr + 1, gc + 1, gh)
        got = repaired.reshape(rows + 2, width, 8)
        live = fp.reshape(rows + 2, width).astype(bool)
        # States of blocked cells never exist; everywhere else the repair is the reference.
        assert np.array_equal(got[live], ref[live]), trial
        outside = np.ones((rows + 2, width), dtype=bool)
        outside[r0:r1, c0:c1] = False
        assert np.array_equal(got[outside], old.reshape(rows + 2, width, 8)[outside]), trial


def test_a_repaired_field_is_a_consistent_lower_bound_on_the_new_maps():
    """What lets the search use it: never above the fresh field, never below the old one, and
    no move drops it by more than the move's turns (consistency)."""
    rng = np.random.default_rng(13)
    for trial in range(150):
        rows, cols, gr, gc, gh, fp, tp, old, _, t = _repair_case(rng, trial)
        width = cols + 2
        fresh = turn_field(fp, tp, width, (gr + 1) * width + gc + 1, gh).reshape(rows + 2, width, 8)
        got = t.reshape(rows + 2, width, 8)
        live = fp.reshape(rows + 2, width).astype(bool)
        tb = tp.reshape(rows + 2, width).astype(bool)
        assert (got[live] <= fresh[live]).all() and (got[live] >= old.reshape(rows + 2, width, 8)[live]).all()
        for r in range(1, rows + 1):
            for c in range(1, cols + 1):
                if not live[r, c]:
                    continue
                for h in range(8):
                    nr, nc = r + DY[h], c + DX[h]
                    bound = max(int(got[r, c, h]),
                                int(TURN_BOUND[h, displacement_class(gc + 1 - c, gr + 1 - r), gh if gh >= 0 else 8]))
                    if live[nr, nc] and (h % 2 == 0 or (live[r, nc] and live[nr, c])):
                        nxt = max(int(got[nr, nc, h]),
                                  int(TURN_BOUND[h, displacement_class(gc + 1 - nc, gr + 1 - nr),
                                                 gh if gh >= 0 else 8]))
                        assert bound <= nxt, (trial, r, c, h)
                    if tb[r, c]:
                        for nh in ((h + 1) % 8, (h + 7) % 8):
                            nxt = max(int(got[r, c, nh]),
                                      int(TURN_BOUND[nh, displacement_class(gc + 1 - c, gr + 1 - r),
                                                     gh if gh >= 0 else 8]))
                            assert bound <= nxt + 1, (trial, r, c, h)


def test_replans_through_repaired_fields_equal_exhaustive_dijkstra(monkeypatch):
    """A memory's replans (cells blocked between searches, the start moving) repair its field
    and keep the optimum. The windows are shrunk to fit these small grids."""
    monkeypatch.setattr(astar, "REPAIR_MARGIN", 2)
    monkeypatch.setattr(astar, "REPAIR_SHARE", 0.8)
    rng = np.random.default_rng(14)
    ws = SearchWorkspace()
    repairs = steps = 0
    while steps < 150:
        rows, cols = int(rng.integers(10, 22)), int(rng.integers(10, 22))
        fwd = rng.random((rows, cols)) > 0.1
        turn = fwd & (rng.random((rows, cols)) > 0.25)
        cs = np.full((rows, cols), STRAIGHT, dtype=np.int64)
        cd = np.full((rows, cols), DIAGONAL, dtype=np.int64)
        fwd[0, 0] = turn[0, 0] = fwd[rows - 1, cols - 1] = True
        start, goal = (0, 0, int(rng.integers(8))), (rows - 1, cols - 1, int(rng.integers(-1, 8)))
        turn_cost = int(rng.choice([1000, 4000, 40000]))
        memory = HeuristicMemory((rows, cols), goal)
        for _ in range(6):
            ref = dijkstra(fwd, turn, cs, cd, turn_cost, start, goal)
            cost, _, states = run_search(ws, fwd.view(np.uint8), turn.view(np.uint8), cs, cd, turn_cost,
                                         start, goal, memory=memory)
            assert cost == ref, (steps, start, goal)
            steps += 1
            if ref < 0:
                break
            assert path_cost(states, fwd, turn, cs, cd, turn_cost, cols) == cost
            # A rock on the path a third of the way along, the rover a few states further on.
            cell = int(states[len(states) // 3]) // 8
            r, c = divmod(cell, cols)
            fwd[max(0, r - 1):r + 2, max(0, c - 1):c + 2] = False
            turn &= fwd
            k = int(rng.integers(0, max(1, len(states) // 4)))
            cell, h = divmod(int(states[k]), 8)
            start = (cell // cols, cell % cols, h)
            fwd[start[:2]] = fwd[goal[:2]] = True
        repairs += memory.field_repairs
    assert repairs >= 50, repairs
