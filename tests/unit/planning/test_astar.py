"""The modified A*: optimal under its cost (against exhaustive Dijkstra), fewest turns, ties."""

from __future__ import annotations

import numpy as np
import pytest
from lattice_reference import dijkstra

from marted.planning.astar import SearchWorkspace, run_search
from marted.planning.cost_to_go import cost_to_go
from marted.planning.lattice import DIAGONAL, DX, DY, STRAIGHT, TURN_BOUND, displacement_class


def path_cost(states, fwd, turn, cs, cd, turn_cost, cols):
    """Re-derive a returned path's cost, checking every move is legal."""
    total = 0
    prev = None
    for s in states.tolist():
        cell, h = divmod(s, 8)
        r, c = divmod(cell, cols)
        assert fwd[r, c]
        if prev is not None:
            pr, pc, ph = prev
            if (pr, pc) == (r, c):
                assert turn[r, c] and (h - ph) % 8 in (1, 7)
                total += turn_cost
            else:
                assert h == ph and (r - pr, c - pc) == (int(DY[h]), int(DX[h]))
                if h % 2:
                    assert fwd[pr, c] and fwd[r, pc]
                    total += int(cd[r, c])
                else:
                    total += int(cs[r, c])
        prev = (r, c, h)
    return total


def random_case(rng):
    rows, cols = int(rng.integers(5, 16)), int(rng.integers(5, 16))
    fwd = rng.random((rows, cols)) > rng.uniform(0.05, 0.35)
    turn = fwd & (rng.random((rows, cols)) > rng.uniform(0.0, 0.7))
    factor = np.where(rng.random((rows, cols)) < 0.2, rng.uniform(1.0, 4.0), 1.0)
    cs = np.rint(STRAIGHT * factor).astype(np.int64)
    cd = np.rint(DIAGONAL * factor).astype(np.int64)
    turn_cost = int(rng.choice([0, 300, 1000, 5000, 40000]))
    free = np.argwhere(fwd)
    if len(free) < 2:
        return None
    a, b = free[rng.choice(len(free), 2, replace=False)]
    start = (int(a[0]), int(a[1]), int(rng.integers(8)))
    gh = int(rng.integers(-1, 8))
    goal = (int(b[0]), int(b[1]), gh if gh >= 0 else -1)
    return fwd, turn, cs, cd, turn_cost, start, goal


def test_cost_equals_exhaustive_dijkstra_on_200_random_grids():
    rng = np.random.default_rng(2024)
    ws = SearchWorkspace()
    checked = found = 0
    while checked < 200:
        case = random_case(rng)
        if case is None:
            continue
        fwd, turn, cs, cd, turn_cost, start, goal = case
        ref = dijkstra(fwd, turn, cs, cd, turn_cost, start, goal)
        cost, expansions, states = run_search(ws, fwd.view(np.uint8), turn.view(np.uint8), cs, cd,
                                              turn_cost, start, goal)
        assert cost == ref, (checked, start, goal)
        if ref >= 0:
            found += 1
            assert path_cost(states, fwd, turn, cs, cd, turn_cost, fwd.shape[1]) == cost
            first = divmod(int(states[0]), 8)
            last = divmod(int(states[-1]), 8)
            assert (*divmod(first[0], fwd.shape[1]), first[1]) == start
            assert divmod(last[0], fwd.shape[1]) == goal[:2]
            if goal[2] >= 0:
                assert last[1] == goal[2]
        else:
            assert states.shape == (0,)
        assert expansions > 0 or ref < 0
        checked += 1
    # The campaign must exercise both outcomes to mean anything.
    assert 60 <= found <= 195


def _turns(states):
    cells = states // 8
    return int((cells[1:] == cells[:-1]).sum())


def test_fewest_turns_beats_the_shortest_path():
    # A one-cell staircase corridor climbs from (0, 0) to (10, 20): the shortest route (10
    # diagonals + 10 straights) turns at every step. The L along column 0 and row 10 is longer
    # (30 straights) but turns only 4 times (45 deg steps).
    rows, cols = 11, 22
    fwd = np.zeros((rows, cols), dtype=np.bool_)
    for k in range(rows):
        fwd[k, max(0, 2 * k - 1):2 * k + 3] = True
    fwd[:, 0] = True
    fwd[10, :] = True
    cs = np.full((rows, cols), STRAIGHT, dtype=np.int64)
    cd = np.full((rows, cols), DIAGONAL, dtype=np.int64)
    u8 = fwd.view(np.uint8)
    ws = SearchWorkspace()
    short_cost, _, short = run_search(ws, u8, u8, cs, cd, 0, (0, 0, 0), (10, 20, -1))
    few_cost, _, few = run_search(ws, u8, u8, cs, cd, 20 * STRAIGHT, (0, 0, 0), (10, 20, -1))
    assert short_cost == 10 * DIAGONAL + 10 * STRAIGHT and _turns(short) >= 18
    assert _turns(few) == 4
    assert path_cost(few, fwd, fwd, cs, cd, 0, cols) == 30 * STRAIGHT  # longer, far fewer turns
    assert few_cost == 30 * STRAIGHT + 4 * 20 * STRAIGHT


def test_unreachable_goal_and_blocked_corner():
    fwd = np.ones((5, 5), dtype=np.bool_)
    fwd[1, 2] = fwd[2, 1] = False  # diagonal (1,1)->(2,2) would cut between them
    fwd[3, :] = False
    turn = fwd.copy()
    cs = np.full((5, 5), STRAIGHT, dtype=np.int64)
    cd = np.full((5, 5), DIAGONAL, dtype=np.int64)
    ws = SearchWorkspace()
    cost, expansions, states = run_search(ws, fwd.view(np.uint8), turn.view(np.uint8), cs, cd, 100,
                                          (0, 0, 0), (4, 4, -1))
    # The cell-level cost-to-go already shows the goal cannot be reached: no search at all.
    assert cost == -1 and states.shape == (0,) and expansions == 0
    to_go, floor, complete = cost_to_go(fwd.view(np.uint8), cs, cd, 4, 4, 0, 0, -1)
    assert complete and to_go[0, 0] == -1 and to_go[4, 0] == 4 * STRAIGHT
    fwd[3, :] = True
    to_go, floor, complete = cost_to_go(fwd.view(np.uint8), cs, cd, 4, 4, 0, 0, -1)
    # (0, 0) -> (4, 4): around the blocked corner at (1, 2)/(2, 1) costs more than 4 diagonals;
    # the search stopped there, in the bucket (one cheapest step wide) starting at ``floor``,
    # and every cell it did not settle is at least ``floor`` away (checked on a full run).
    assert not complete and to_go[0, 0] > 4 * DIAGONAL and floor <= to_go[0, 0] < floor + STRAIGHT
    full, _, done = cost_to_go(fwd.view(np.uint8), cs, cd, 4, 4, -1, -1, -1)
    assert done and np.array_equal(full[to_go >= 0], to_go[to_go >= 0])
    assert np.all(full[(to_go < 0) & (full >= 0)] >= floor)
    # (1,1) -> (2,2) only around: the corner between (1,2) and (2,1) is never cut.
    cost, _, states = run_search(ws, fwd.view(np.uint8), fwd.view(np.uint8), cs, cd, 0, (1, 1, 1), (2, 2, -1))
    cells = [divmod(int(s) // 8, 5) for s in states]
    assert cells[1] != (2, 2) and cost > DIAGONAL


def test_deterministic_tie_breaking():
    fwd = np.ones((9, 9), dtype=np.bool_)
    cs = np.full((9, 9), STRAIGHT, dtype=np.int64)
    cd = np.full((9, 9), DIAGONAL, dtype=np.int64)
    runs = {tuple(run_search(SearchWorkspace(), fwd.view(np.uint8), fwd.view(np.uint8), cs, cd, 500,
                             (0, 0, 0), (6, 8, -1))[2].tolist()) for _ in range(3)}
    assert len(runs) == 1


def test_workspace_reuse_matches_fresh_workspace():
    rng = np.random.default_rng(7)
    shared = SearchWorkspace()
    for _ in range(30):
        case = random_case(rng)
        if case is None:
            continue
        fwd, turn, cs, cd, turn_cost, start, goal = case
        a = run_search(shared, fwd.view(np.uint8), turn.view(np.uint8), cs, cd, turn_cost, start, goal)
        b = run_search(SearchWorkspace(), fwd.view(np.uint8), turn.view(np.uint8), cs, cd, turn_cost,
                       start, goal)
        assert a[0] == b[0] and a[1] == b[1] and a[2].tolist() == b[2].tolist()


def _exact_turns(h: int, dx: int, dy: int, ge: int, size: int = 6) -> int:
    """Fewest turns on an open lattice from heading h to displacement (dx, dy) (reference search
    with free distance, so only turns count)."""
    n = 2 * size + 1
    fwd = np.ones((n, n), dtype=np.bool_)
    zero = np.zeros((n, n), dtype=np.int64)
    return dijkstra(fwd, fwd, zero, zero, 1, (size, size, h), (size + dy, size + dx, ge))


@pytest.mark.parametrize("dx,dy", [(0, 0), (3, 0), (3, 1), (2, 2), (-1, 3), (-3, 0), (-2, -3), (1, -4), (0, -2)])
def test_turn_bound_is_exact_on_open_ground(dx, dy):
    # On open ground the tabulated bound is exactly the fewest turns; elsewhere it is a lower bound.
    for h in range(8):
        for ge in (-1, 0, 3, 6):
            bound = TURN_BOUND[h, displacement_class(dx, dy), ge if ge >= 0 else 8]
            assert bound == _exact_turns(h, dx, dy, ge), (h, dx, dy, ge)


def test_cost_equals_dijkstra_on_inflated_random_occupancy_grids():
    # The same comparison on maps built the way the planner builds them (inflation, unknown and
    # tier 3 crater costs), with a small rover so the grids stay small.
    from marted.config import PlanningConfig, RoverConfig
    from marted.messages import Cell, OccupancyGrid
    from marted.planning.tiers import build_tier_maps

    rover = RoverConfig(length_m=0.09, width_m=0.05, track_m=0.04, wheelbase_m=0.07, wheel_clearance_m=0.05)
    planning = PlanningConfig(margin_m=0.01, turn_penalty_m=0.05)
    rng = np.random.default_rng(99)
    ws = SearchWorkspace()
    found = 0
    for _ in range(40):
        cells = rng.choice(np.array([0, 1, 2, 3], dtype=np.uint8), size=(16, 22), p=[0.9, 0.02, 0.02, 0.06])
        depth = np.where(cells == Cell.CONCAVE, rng.uniform(0.01, 0.1, cells.shape), np.nan)
        grid = OccupancyGrid(0.0, 0.0, 0.02, cells, depth)
        maps = build_tier_maps(grid, int(rng.integers(1, 4)), rover, planning)
        free = np.argwhere(maps.forward_free)
        if len(free) < 2:
            continue
        a, b = free[rng.choice(len(free), 2, replace=False)]
        start, goal = (int(a[0]), int(a[1]), int(rng.integers(8))), (int(b[0]), int(b[1]), -1)
        turn_cost = round(planning.turn_penalty_m / grid.resolution_m * STRAIGHT)
        ref = dijkstra(maps.forward_free, maps.turn_free, maps.cost_straight, maps.cost_diag, turn_cost,
                       start, goal)
        cost, _, _ = run_search(ws, maps.forward_free.view(np.uint8), maps.turn_free.view(np.uint8),
                                maps.cost_straight, maps.cost_diag, turn_cost, start, goal)
        assert cost == ref
        found += ref >= 0
    assert found >= 10
