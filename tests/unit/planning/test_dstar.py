"""D* Lite over the (cell, heading) lattice: the optimum of an exhaustive search after every
change (cells blocked, freed, dearer, cheaper) and start move, valid paths, real reuse."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from lattice_reference import dijkstra

from marted.bench.peers.dstar import DStarLite
from marted.planning.lattice import DIAGONAL, DX, DY, STRAIGHT, TURN_BOUND, displacement_class


def path_cost(fwd, turn, cs, cd, turn_cost, states, cols):
    """The cost of a state sequence, checking every move is allowed on these maps."""
    total = 0
    for a, b in itertools.pairwise(int(s) for s in states):
        (ca, ha), (cb, hb) = divmod(a, 8), divmod(b, 8)
        r, c = divmod(ca, cols)
        if ca == cb:
            assert turn[r, c] and (hb - ha) % 8 in (1, 7), (a, b)
            total += turn_cost
            continue
        nr, nc = r + int(DY[ha]), c + int(DX[ha])
        assert ha == hb and cb == nr * cols + nc and fwd[nr, nc], (a, b)
        if ha % 2:
            assert fwd[r, nc] and fwd[nr, c], (a, b)
            total += int(cd[nr, nc])
        else:
            total += int(cs[nr, nc])
    return total


def test_turn_bound_satisfies_the_triangle_inequality():
    # D* Lite needs h(a, c) <= h(a, b) + h(b, c); octile is a metric, this is the turn part.
    span = range(-3, 4)
    vectors = list(itertools.product(span, span))
    cls = {v: displacement_class(*v) for v in itertools.product(range(-6, 7), range(-6, 7))}
    worst = 0
    for (ax, ay), (bx, by) in itertools.product(vectors, vectors):
        c1, c2, c12 = cls[(ax, ay)], cls[(bx, by)], cls[(ax + bx, ay + by)]
        lhs = TURN_BOUND[:, c12, :8]  # [h1, h3]
        rhs = (TURN_BOUND[:, c1, :8][:, :, None] + TURN_BOUND[:, c2, :8][None, :, :]).min(axis=1)
        worst = max(worst, int((lhs - rhs).max()))
    assert worst <= 0


def random_maps(rng, rows, cols):
    fwd = rng.random((rows, cols)) > 0.12
    turn = fwd & (rng.random((rows, cols)) > 0.3)
    factor = np.where(rng.random((rows, cols)) < 0.15, 3.0, 1.0)
    cs = np.rint(STRAIGHT * factor).astype(np.int64)
    cd = np.rint(DIAGONAL * factor).astype(np.int64)
    return fwd, turn, cs, cd


def test_equals_exhaustive_search_while_the_maps_change_and_the_start_moves():
    rng = np.random.default_rng(3)
    steps = repaired = 0
    while steps < 160:
        rows, cols = int(rng.integers(6, 16)), int(rng.integers(6, 16))
        fwd, turn, cs, cd = random_maps(rng, rows, cols)
        turn_cost = int(rng.choice([300, 2000, 8000]))
        fwd[0, 0] = turn[0, 0] = fwd[rows - 1, cols - 1] = True
        start = (0, 0, int(rng.integers(8)))
        goal = (rows - 1, cols - 1, int(rng.integers(-1, 8)))
        dstar = DStarLite((rows, cols), goal, turn_cost)
        for _ in range(8):
            ref = dijkstra(fwd, turn, cs, cd, turn_cost, start, goal)
            maps = (fwd.view(np.uint8).copy(), turn.view(np.uint8).copy(), cs.copy(), cd.copy())
            cost, _, states = dstar.plan(*maps, start)
            steps += 1
            repaired += dstar.searches > 1
            assert cost == ref, (steps, start, goal)
            if ref < 0:
                break
            assert path_cost(fwd, turn, cs, cd, turn_cost, states, cols) == cost
            assert tuple(divmod(int(states[0]) // 8, cols)) == start[:2]
            # The rover drives along; the sweep blocks, frees, and re-prices some cells.
            cell, h = divmod(int(states[int(rng.integers(0, max(1, len(states) // 2)))]), 8)
            start = (cell // cols, cell % cols, h)
            for _ in range(int(rng.integers(1, 4))):
                r, c = int(rng.integers(rows)), int(rng.integers(cols))
                if (r, c) in (start[:2], goal[:2]):
                    continue
                kind = int(rng.integers(5))
                if kind == 0:
                    fwd[r, c] = turn[r, c] = False
                elif kind == 1:
                    turn[r, c] = False
                elif kind == 2:
                    fwd[r, c] = True
                    turn[r, c] = bool(rng.random() < 0.5)
                elif kind == 3:
                    cs[r, c], cd[r, c] = 3 * STRAIGHT, 3 * DIAGONAL
                else:
                    cs[r, c], cd[r, c] = STRAIGHT, DIAGONAL
    assert repaired >= 80


def test_a_repair_reuses_the_search():
    rows, cols = 30, 40
    fwd = np.ones((rows, cols), dtype=np.uint8)
    cs = np.full((rows, cols), STRAIGHT, dtype=np.int64)
    cd = np.full((rows, cols), DIAGONAL, dtype=np.int64)
    fwd[5:25, 20] = 0  # a wall to go round
    goal = (15, 35, -1)
    dstar = DStarLite((rows, cols), goal, 4000)
    first, fresh, _ = dstar.plan(fwd, fwd.copy(), cs, cd, (15, 3, 0))
    assert first > 0 and fresh > 0
    # Nothing changed: nothing to repair.
    same, processed, _ = dstar.plan(fwd.copy(), fwd.copy(), cs.copy(), cd.copy(), (15, 3, 0))
    assert (same, processed, dstar.changed_cells) == (first, 0, 0)
    # A cell behind the rover gets blocked: the optimum stands and little is redone.
    behind = fwd.copy()
    behind[15, 0] = 0
    again, processed, _ = dstar.plan(behind, behind.copy(), cs.copy(), cd.copy(), (15, 3, 0))
    assert again == first and dstar.changed_cells == 1 and processed < fresh // 4


def test_maps_of_another_shape_are_rejected():
    fwd = np.ones((6, 6), dtype=np.uint8)
    cs = np.full((6, 6), STRAIGHT, dtype=np.int64)
    dstar = DStarLite((5, 6), (4, 5, -1), 100)
    with pytest.raises(ValueError, match=r"D\* Lite state is for maps of shape \(5, 6\), not \(6, 6\)"):
        dstar.plan(fwd, fwd, cs, cs, (0, 0, 0))


def test_bad_starts_and_goals_are_rejected():
    fwd = np.ones((6, 6), dtype=np.uint8)
    cs = np.full((6, 6), STRAIGHT, dtype=np.int64)
    with pytest.raises(ValueError, match=r"D\* Lite goal \(6, 0, -1\) is not a cell of \(6, 6\)"):
        DStarLite((6, 6), (6, 0, -1), 100)
    dstar = DStarLite((6, 6), (5, 5, -1), 100)
    for start in ((0, 6, 0), (-1, 0, 0), (0, 0, 8)):
        with pytest.raises(ValueError, match=r"D\* Lite start .* is not a state of maps \(6, 6\)"):
            dstar.plan(fwd, fwd, cs, cs, start)
    cd = np.full((6, 6), DIAGONAL, dtype=np.int64)
    assert dstar.plan(fwd, fwd, cs, cd, (0, 0, 1))[0] == 5 * DIAGONAL
