"""The distance part of the A* heuristic: the cheapest cost-to-go over cells, headings ignored.

One Dijkstra from the goal over the lattice's 8-connected moves, corner rule and cell costs
(:func:`cost_to_go`) until the start is settled: it knows walls, detours and costly cells, which
the thesis' Chebyshev distance does not (thesis section 5.2). An exact shortest-path distance
(or the floor beyond the settled cells) is a consistent bound for every forward move, and so is
the max of several (:func:`absorb_cost_to_go`). The small cell heap serves other searches over
the same cells.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.planning.lattice import DIAGONAL, DX, DY, STRAIGHT, UNREACHABLE, Int64Array, UInt8Array


@njit(cache=True, nogil=True)
def absorb_cost_to_go(dist_lb: Int64Array, to_go: Int64Array, floor: int, gr: int, gc: int) -> None:
    """``dist_lb = max(dist_lb, bound)`` with ``bound`` the distance lower bound that
    :func:`cost_to_go` gives every cell: exact where settled, else the last settled cost (Dijkstra
    order) or the octile distance, whichever is larger. Each bound is consistent, and so is the
    max of several (computed on these or on cheaper maps)."""
    rows, cols = to_go.shape
    for r in range(rows):
        ar = abs(gr - r)
        for c in range(cols):
            d = to_go[r, c]
            if d < 0:
                ac = abs(gc - c)
                d = max(floor, STRAIGHT * max(ar, ac) + (DIAGONAL - STRAIGHT) * min(ar, ac))
            if d > dist_lb[r, c]:
                dist_lb[r, c] = d

@njit(cache=True, nogil=True)
def cell_heap_push(heap: Int64Array, n: int, key: int) -> int:
    """Push ``key`` onto the min-heap ``heap[:n]`` (room for it assumed); returns the new size."""
    heap[n] = key
    i = n
    while i > 0:
        p = (i - 1) >> 1
        if heap[i] < heap[p]:
            heap[i], heap[p] = heap[p], heap[i]
            i = p
        else:
            break
    return n + 1


@njit(cache=True, nogil=True)
def cell_heap_pop(heap: Int64Array, n: int) -> tuple[int, int]:
    """(smallest key, new size) of the min-heap ``heap[:n]``."""
    top = heap[0]
    n -= 1
    heap[0] = heap[n]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= n:
            break
        m = a
        if a + 1 < n and heap[a + 1] < heap[a]:
            m = a + 1
        if heap[m] < heap[i]:
            heap[i], heap[m] = heap[m], heap[i]
            i = m
        else:
            break
    return top, n


@njit(cache=True, nogil=True)
def cost_to_go(fwd_free: UInt8Array, cost_straight: Int64Array, cost_diag: Int64Array,
               gr: int, gc: int, sr: int, sc: int, budget: int) -> tuple[Int64Array, int, bool]:
    """Cheapest distance cost from cells to the goal cell, headings ignored (Dijkstra from the
    goal over the same 8-connected moves, corner rule and cell costs).

    Stops once the start cell (sr, sc) is settled, or ``budget`` cells are (-1: no limit).
    Returns (cost, floor, complete): ``cost`` is exact where >= 0 and -1 where not settled;
    unsettled cells cost at least ``floor``; ``complete`` means the search ran out first, so
    unsettled cells cannot reach the goal at all. Any lattice path pays at least this in
    distance, and an exact shortest-path distance (or the floor beyond it) is consistent for
    every forward move: a settled cell costs less than ``floor`` plus the cheapest step.

    The queue is Dial's buckets of width ``w`` = the cheapest step: a cell settled from bucket
    k lowers its neighbours into bucket k + 1 or later, so a bucket's cells are final in any
    order and no heap is needed (Dial 1969; delta-stepping with delta = the least edge weight).
    """
    rows, cols = fwd_free.shape
    n = rows * cols
    w = UNREACHABLE
    top = 1
    for r in range(rows):
        for c in range(cols):
            w = min(w, cost_straight[r, c], cost_diag[r, c])
            top = max(top, cost_straight[r, c], cost_diag[r, c])
    w = max(w, 1)
    nb = top // w + 2  # a step never jumps more buckets than this: the ring never wraps onto itself
    dist = np.full(n, -1, dtype=np.int64)
    tent = np.full(n, UNREACHABLE, dtype=np.int64)
    head = np.full(nb, -1, dtype=np.int64)
    # One node per insertion, at most 8 per settled cell (np.empty touches nothing).
    node_cell = np.empty(8 * n + 8, dtype=np.int64)
    node_next = np.empty(8 * n + 8, dtype=np.int64)
    goal = gr * cols + gc
    tent[goal] = 0
    node_cell[0] = goal
    node_next[0] = -1
    head[0] = 0
    nodes = 1
    pending = 1
    start = sr * cols + sc if sr >= 0 else -1
    floor = 0
    settled = 0
    k = 0
    while pending > 0:
        b = k % nb
        node = head[b]
        head[b] = -1
        floor = k * w
        while node >= 0:
            cell = node_cell[node]
            node = node_next[node]
            pending -= 1
            d = tent[cell]
            if dist[cell] >= 0 or d // w != k:
                continue  # settled already, or lowered into an earlier bucket since
            dist[cell] = d
            settled += 1
            if cell == start or settled == budget:
                return dist.reshape(rows, cols), floor, False
            r = cell // cols
            c = cell % cols
            # Predecessors a of this cell: the move a -> cell costs the cell's step cost.
            for h in range(8):
                ar = r - DY[h]
                ac = c - DX[h]
                if ar < 0 or ar >= rows or ac < 0 or ac >= cols or not fwd_free[ar, ac]:
                    continue
                a = ar * cols + ac
                if dist[a] >= 0:
                    continue
                if h % 2 == 1:
                    if not (fwd_free[ar, c] and fwd_free[r, ac]):
                        continue
                    nd = d + cost_diag[r, c]
                else:
                    nd = d + cost_straight[r, c]
                if nd < tent[a]:
                    tent[a] = nd
                    bb = (nd // w) % nb
                    node_cell[nodes] = a
                    node_next[nodes] = head[bb]
                    head[bb] = nodes
                    nodes += 1
                    pending += 1
        k += 1
    return dist.reshape(rows, cols), floor, True
