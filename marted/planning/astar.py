"""The modified A* over (cell, heading) with 8 headings (thesis section 5.2).

Lattice: a state is (row, col, h) with heading ``h`` in 45 deg steps counter-clockwise from +x
(h = 0 east, 2 north = +y, 4 west, 6 south). Two kinds of moves:

* **forward** to the neighbour in the current heading; the Forward Grid must be free there, and
  for a diagonal move also at both cells beside the corner it passes, so no move cuts a corner;
* **turn in place** by +-45 deg; the Turn Grid must be free at the cell.

Costs are integers (exact ties, exact comparison with a reference search): a straight step
costs ``1000 * m`` and a diagonal one ``1414 * m`` where ``m >= 1`` is the destination cell's
cost factor (unknown or tier 3 concave cells), a turn costs the turn penalty in the same unit.
The thesis scores a node by the distance travelled unless the rover changes orientation, which
is penalised heavily; this is that score made exact.

Heuristic: the distance cost still to pay plus the turn penalty times a lower bound on the
turns still needed. The distance term is the exact cost-to-go over cells with headings
ignored (:func:`cost_to_go`, one Dijkstra from the goal until the start is settled: it knows
walls, detours and costly cells, which octile distance does not); any path pays at least that in distance and at least
the turn bound in turns, and the two add because they bound separate parts of the cost. The
bound: the headings a path uses form a contiguous arc containing the current heading (turns go
one step at a time) whose cone must contain the displacement to the goal, and the arc must
include the goal heading when one is asked for; the fewest turn steps that sweep such an arc is
tabulated over 8 headings x 17 displacement classes x 9 goal headings. A forward move keeps
the displacement in every cone that contained it before (the bound never drops) and a turn
changes it by at most one step, and the cost-to-go is an exact shortest-path distance, so the
heuristic is consistent and the first goal state popped is optimal.
The thesis used the Chebyshev distance, which is admissible but ignores turns.
A replanner may pass a :class:`HeuristicMemory`: the heuristic is then the max of the above
(with the distance bounds of earlier searches to the same goal) and the values learned by
earlier searches (Adaptive A*); the max of consistent heuristics is consistent.

Ties are broken by the larger cost so far (deeper first), then by the smaller state index, so
the result is deterministic.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

Int64Array = npt.NDArray[np.int64]
UInt8Array = npt.NDArray[np.uint8]
Int32Array = npt.NDArray[np.int32]

STRAIGHT = 1000
DIAGONAL = 1414
# Heading h moves by (DX[h], DY[h]) cells; rows run along y, so the row step is DY.
DX = np.array([1, 1, 0, -1, -1, -1, 0, 1], dtype=np.int64)
DY = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
ANY_HEADING = -1
CAPPED = -2  # search() cost when it stopped at max_expansions
# The first, octile-only attempt of plan_search stops after this many expansions.
QUICK_EXPANSIONS = 8192
UNREACHABLE = np.iinfo(np.int64).max // 4
_ZERO_CLASS = 16


@njit(cache=True, nogil=True)
def displacement_class(dx: int, dy: int) -> int:
    """0-7: on the ray of heading k; 8 + j: strictly between headings j and j + 1; 16: zero."""
    if dx == 0 and dy == 0:
        return 16
    if dy == 0:
        return 0 if dx > 0 else 4
    if dx == 0:
        return 2 if dy > 0 else 6
    if dx == dy:
        return 1 if dx > 0 else 5
    if dx == -dy:
        return 3 if dy > 0 else 7
    if dy > 0:
        if dx > 0:
            return 8 if dx > dy else 9
        return 10 if -dx < dy else 11
    if dx < 0:
        return 12 if dx < dy else 13
    return 14 if dx < -dy else 15


def _arc_contains(lo: int, hi: int, h: int, cls: int) -> bool:
    """Whether the cone of headings h+lo .. h+hi contains displacements of class ``cls``."""
    if cls == _ZERO_CLASS or hi - lo >= 5:  # 6+ consecutive headings span the whole plane
        return True
    arc = {(h + k) % 8 for k in range(lo, hi + 1)}
    if cls < 8:
        return cls in arc
    j = cls - 8
    return j in arc and (j + 1) % 8 in arc


def _sweep_turns(lo: int, hi: int, end: int | None) -> int:
    """Fewest +-1 steps from 0 that visit lo and hi (lo <= 0 <= hi), ending at ``end`` if given."""
    if end is None:
        return (hi - lo) + min(-lo, hi)
    return min(-lo + (hi - lo) + (hi - end), hi + (hi - lo) + (end - lo))


def turn_bound_table() -> Int64Array:
    """``T[h, class, goal_h]`` (goal_h = 8: any heading): a lower bound on the 45 deg turns left."""
    table = np.zeros((8, 17, 9), dtype=np.int64)
    for h in range(8):
        for cls in range(17):
            for ge in range(9):
                best = 10**6
                for lo in range(-7, 1):
                    for hi in range(0, 8 + lo):
                        if not _arc_contains(lo, hi, h, cls):
                            continue
                        if ge == 8:
                            best = min(best, _sweep_turns(lo, hi, None))
                            continue
                        rel = (ge - h) % 8
                        for end in (rel, rel - 8):
                            if lo <= end <= hi:
                                best = min(best, _sweep_turns(lo, hi, end))
                table[h, cls, ge] = best
    return table


TURN_BOUND = turn_bound_table()


@njit(cache=True, nogil=True)
def _less(hf: Int64Array, hg: Int64Array, hs: Int64Array, i: int, j: int) -> bool:
    if hf[i] != hf[j]:
        return bool(hf[i] < hf[j])
    if hg[i] != hg[j]:
        return bool(hg[i] > hg[j])
    return bool(hs[i] < hs[j])


@njit(cache=True, nogil=True)
def _swap(hf: Int64Array, hg: Int64Array, hs: Int64Array, i: int, j: int) -> None:
    hf[i], hf[j] = hf[j], hf[i]
    hg[i], hg[j] = hg[j], hg[i]
    hs[i], hs[j] = hs[j], hs[i]


@njit(cache=True, nogil=True)
def _push(hf: Int64Array, hg: Int64Array, hs: Int64Array, n: int, f: int, g: int, s: int) -> int:
    hf[n] = f
    hg[n] = g
    hs[n] = s
    i = n
    while i > 0:
        p = (i - 1) >> 1
        if _less(hf, hg, hs, i, p):
            _swap(hf, hg, hs, i, p)
            i = p
        else:
            break
    return n + 1


@njit(cache=True, nogil=True)
def _pop(hf: Int64Array, hg: Int64Array, hs: Int64Array, n: int) -> int:
    """Move the top entry to index n - 1 and restore the heap over [0, n - 1)."""
    n -= 1
    _swap(hf, hg, hs, 0, n)
    i = 0
    while True:
        a = 2 * i + 1
        if a >= n:
            break
        b = a + 1
        m = a
        if b < n and _less(hf, hg, hs, b, a):
            m = b
        if _less(hf, hg, hs, m, i):
            _swap(hf, hg, hs, i, m)
            i = m
        else:
            break
    return n


@njit(cache=True, nogil=True)
def _heuristic(r: int, c: int, h: int, gr: int, gc: int, ge: int, turn_cost: int,
               table: Int64Array, dist_lb: Int64Array, learned: Int64Array, s: int) -> int:
    cls = displacement_class(gc - c, gr - r)
    base = dist_lb[r, c] + turn_cost * table[h, cls, ge]
    # The max of two consistent heuristics is consistent (Adaptive A*: ``learned`` holds
    # g(goal) - g(s) from earlier searches to this goal, 0 where nothing was learned).
    return int(max(base, learned[s]))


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
def learn(learned: Int64Array, order: Int64Array, expansions: int, g: Int64Array, cost: int) -> None:
    """Adaptive A* update after a search that reached the goal at ``cost``: every expanded state
    s gets h(s) = cost - g(s) (its g is final, and cost <= g(s) + h*(s), so this never exceeds the
    true cost-to-goal; the updated heuristic stays consistent, Koenig and Likhachev 2005)."""
    for k in range(expansions):
        s = order[k]
        v = cost - g[s]
        if v > learned[s]:
            learned[s] = v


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
               gr: int, gc: int, sr: int, sc: int, budget: int = -1) -> tuple[Int64Array, int, bool]:
    """Cheapest distance cost from cells to the goal cell, headings ignored (Dijkstra from the
    goal over the same 8-connected moves, corner rule and cell costs).

    Stops once the start cell (sr, sc) is settled, or ``budget`` cells are (-1: no limit).
    Returns (cost, floor, complete): ``cost`` is exact where >= 0 and -1 where not settled;
    unsettled cells cost at least ``floor`` (the last settled cost); ``complete`` means the
    search ran out first, so unsettled cells cannot reach the goal at all. Any lattice path
    pays at least this in distance, and an exact shortest-path distance (or the floor beyond
    it) is consistent for every forward move.
    """
    rows, cols = fwd_free.shape
    shift = 1
    while (1 << shift) < rows * cols:
        shift += 1
    mask = (1 << shift) - 1
    dist = np.full((rows, cols), -1, dtype=np.int64)
    tent = np.full((rows, cols), UNREACHABLE, dtype=np.int64)
    heap = np.empty(1024, dtype=np.int64)
    tent[gr, gc] = 0
    n = cell_heap_push(heap, 0, gr * cols + gc)  # key = cost << shift | cell
    floor = 0
    settled = 0
    while n > 0:
        key, n = cell_heap_pop(heap, n)
        cell = key & mask
        d = key >> shift
        r = cell // cols
        c = cell % cols
        if dist[r, c] >= 0 or d != tent[r, c]:
            continue
        dist[r, c] = d
        floor = d
        settled += 1
        if (r == sr and c == sc) or settled == budget:
            return dist, floor, False
        if n + 8 > heap.shape[0]:
            heap = _grow(heap)
        # Predecessors a of this cell b: the move a -> b costs b's step cost.
        for k in range(8):
            ar = r - DY[k]
            ac = c - DX[k]
            if ar < 0 or ar >= rows or ac < 0 or ac >= cols or not fwd_free[ar, ac] or dist[ar, ac] >= 0:
                continue
            if k % 2 == 1:
                if not (fwd_free[ar, c] and fwd_free[r, ac]):
                    continue
                nd = d + cost_diag[r, c]
            else:
                nd = d + cost_straight[r, c]
            if nd < tent[ar, ac]:
                tent[ar, ac] = nd
                n = cell_heap_push(heap, n, (nd << shift) | (ar * cols + ac))
    return dist, floor, True


@njit(cache=True, nogil=True)
def _grow(a: Int64Array) -> Int64Array:
    b = np.empty(2 * a.shape[0], dtype=np.int64)
    b[: a.shape[0]] = a
    return b


@njit(cache=True, nogil=True)
def search(fwd_free: UInt8Array, turn_free: UInt8Array, cost_straight: Int64Array,
           cost_diag: Int64Array, turn_cost: int, sr: int, sc: int, sh: int,
           gr: int, gc: int, gh: int, table: Int64Array, g: Int64Array, parent: Int64Array,
           seen: Int32Array, closed: Int32Array, stamp: int, to_go: Int64Array,
           complete: bool, dist_lb: Int64Array, learned: Int64Array, order: Int64Array,
           max_expansions: int) -> tuple[int, int, Int64Array]:
    """A* from (sr, sc, sh) to the goal cell (gr, gc) at heading gh (-1: any).

    ``g``, ``parent``, ``seen`` and ``closed`` are workspace arrays of one entry a state, reused
    between searches: an entry counts only where ``seen`` (``closed``) equals ``stamp``, so
    nothing is cleared per search. ``to_go, complete`` come from :func:`cost_to_go` for this
    goal and start (when complete, cells that cannot reach the goal are never entered).
    The heuristic is ``max(dist_lb[cell] + turn bound, learned[state])``: ``dist_lb`` a
    consistent per-cell distance bound (see :func:`absorb_cost_to_go`), ``learned`` a
    consistent per-state bound from earlier searches (zeros: none). Expanded states are written
    to ``order`` in expansion order (for :func:`learn`). It stops with cost CAPPED after
    ``max_expansions`` (-1: no limit). Returns (cost, expansions, states) with states the path's
    state indices from start to goal (``((row * cols) + col) * 8 + h``); cost -1 and no states
    when no path exists.
    """
    rows, cols = fwd_free.shape
    cap = 1024
    hf = np.empty(cap, dtype=np.int64)
    hg = np.empty(cap, dtype=np.int64)
    hs = np.empty(cap, dtype=np.int64)
    ge = gh if gh >= 0 else 8
    s0 = (sr * cols + sc) * 8 + sh
    g[s0] = 0
    parent[s0] = -1
    seen[s0] = stamp
    n = _push(hf, hg, hs, 0, _heuristic(sr, sc, sh, gr, gc, ge, turn_cost, table, dist_lb, learned, s0),
              0, s0)
    expansions = 0
    found = -1
    while n > 0:
        n = _pop(hf, hg, hs, n)
        s = hs[n]
        gs = hg[n]
        if closed[s] == stamp or gs != g[s]:
            continue
        if expansions == max_expansions:
            return CAPPED, expansions, np.empty(0, dtype=np.int64)
        closed[s] = stamp
        order[expansions] = s
        expansions += 1
        h = s % 8
        cell = s // 8
        r = cell // cols
        c = cell % cols
        if r == gr and c == gc and (gh < 0 or h == gh):
            found = s
            break
        if n + 3 > hf.shape[0]:
            hf = _grow(hf)
            hg = _grow(hg)
            hs = _grow(hs)
        # Forward move in the current heading.
        nr = r + DY[h]
        nc = c + DX[h]
        if 0 <= nr < rows and 0 <= nc < cols and fwd_free[nr, nc]:
            ok = True
            step = cost_straight[nr, nc]
            if h % 2 == 1:
                ok = fwd_free[r, nc] != 0 and fwd_free[nr, c] != 0
                step = cost_diag[nr, nc]
            if ok:
                t = (nr * cols + nc) * 8 + h
                ng = gs + step
                reachable = not complete or to_go[nr, nc] >= 0
                if reachable and closed[t] != stamp and (seen[t] != stamp or ng < g[t]):
                    g[t] = ng
                    seen[t] = stamp
                    parent[t] = s
                    ht = _heuristic(nr, nc, h, gr, gc, ge, turn_cost, table, dist_lb, learned, t)
                    n = _push(hf, hg, hs, n, ng + ht, ng, t)
        # Turns in place, +-45 deg.
        if turn_free[r, c]:
            for dh in (1, 7):
                nh = (h + dh) % 8
                t = cell * 8 + nh
                ng = gs + turn_cost
                if closed[t] != stamp and (seen[t] != stamp or ng < g[t]):
                    g[t] = ng
                    seen[t] = stamp
                    parent[t] = s
                    ht = _heuristic(r, c, nh, gr, gc, ge, turn_cost, table, dist_lb, learned, t)
                    n = _push(hf, hg, hs, n, ng + ht, ng, t)
    if found < 0:
        return -1, expansions, np.empty(0, dtype=np.int64)
    length = 1
    s = found
    while parent[s] >= 0:
        s = parent[s]
        length += 1
    states = np.empty(length, dtype=np.int64)
    s = found
    for k in range(length - 1, -1, -1):
        states[k] = s
        s = parent[s]
    return g[found], expansions, states


class SearchWorkspace:
    """Per-state arrays reused between searches on grids of one size (one per planner; not
    shared between threads)."""

    def __init__(self) -> None:
        self._n = -1
        self._stamp = 0
        self.g = np.empty(0, dtype=np.int64)
        self.parent = np.empty(0, dtype=np.int64)
        self.seen = np.empty(0, dtype=np.int32)
        self.closed = np.empty(0, dtype=np.int32)
        self.order = np.empty(0, dtype=np.int64)
        self.no_learning = np.zeros(0, dtype=np.int64)  # all zeros: a search that learned nothing

    def next_stamp(self, n_states: int) -> int:
        """A fresh stamp for a search over ``n_states`` states (arrays resized when needed)."""
        if n_states != self._n or self._stamp >= np.iinfo(np.int32).max - 1:
            self.g = np.empty(n_states, dtype=np.int64)
            self.parent = np.empty(n_states, dtype=np.int64)
            self.seen = np.zeros(n_states, dtype=np.int32)
            self.closed = np.zeros(n_states, dtype=np.int32)
            self.order = np.empty(n_states, dtype=np.int64)
            self.no_learning = np.zeros(n_states, dtype=np.int64)
            self._n = n_states
            self._stamp = 0
        self._stamp += 1
        return self._stamp


class HeuristicMemory:
    """What earlier searches to one goal over one set of maps taught (Adaptive A*).

    ``learned[state]`` is g(goal) - g(state) from the searches that expanded the state, and
    ``dist_lb[cell]`` the max of every cost-to-go bound computed (see
    :func:`absorb_cost_to_go`). Both stay admissible and consistent while cells only get blocked
    or dearer: the owner must drop the memory when any cell of the maps gets freer or cheaper,
    or the goal state changes. The start may move freely (every value is a bound to the goal).
    """

    def __init__(self, shape: tuple[int, int], goal: tuple[int, int, int]) -> None:
        self.shape = shape
        self.goal = goal
        self.learned = np.zeros(shape[0] * shape[1] * 8, dtype=np.int64)
        self.dist_lb = np.zeros(shape, dtype=np.int64)
        self.searches = 0  # searches that taught this memory

    def fits(self, shape: tuple[int, int], goal: tuple[int, int, int]) -> bool:
        return self.shape == shape and self.goal == goal


def plan_search(ws: SearchWorkspace, fwd_free: UInt8Array, turn_free: UInt8Array,
                cost_straight: Int64Array, cost_diag: Int64Array, turn_cost: int,
                start: tuple[int, int, int], goal: tuple[int, int, int],
                quick_expansions: int = QUICK_EXPANSIONS,
                memory: HeuristicMemory | None = None) -> tuple[int, int, Int64Array, bool]:
    """:func:`search` with a workspace: start (row, col, h), goal (row, col, h or -1).

    The cost-to-go first runs from the goal on a small budget of cells: enough to find a
    small enclosure of the goal at once and to sharpen the heuristic around it. A search on
    that partial cost-to-go (unsettled cells fall back to the octile distance) answers easy
    requests within ``quick_expansions``; only when it runs out is the full cost-to-go
    computed (it also tells a large enclosure apart) and the search run again without limit.
    Every partial cost-to-go is a consistent heuristic, so the optimum is the same either way.
    With ``memory`` (for this goal, on maps that only got more blocked or dearer since it was
    taught) the heuristic also uses what earlier searches learned, and this search teaches it.
    Returns (cost or -1, expansions over both attempts, states, enclosed): ``enclosed`` when
    no cell route at all joins start and goal.
    """
    rows, cols = fwd_free.shape
    sr, sc = start[0], start[1]
    gr, gc = goal[0], goal[1]
    if memory is not None and not memory.fits((rows, cols), goal):
        raise ValueError(f"heuristic memory is for goal {memory.goal} on {memory.shape}, "
                         f"not goal {goal} on {(rows, cols)}")
    dist, floor, complete = cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc,
                                       max(1024, rows * cols // 16))
    if complete and dist[sr, sc] < 0:
        return -1, 0, np.empty(0, dtype=np.int64), True
    exact = complete or dist[sr, sc] >= 0
    stamp = ws.next_stamp(rows * cols * 8)
    if memory is None:
        dist_lb = np.zeros((rows, cols), dtype=np.int64)
        learned = ws.no_learning
    else:
        dist_lb = memory.dist_lb
        learned = memory.learned
    absorb_cost_to_go(dist_lb, dist, floor, gr, gc)
    cost, spent, states = search(fwd_free, turn_free, cost_straight, cost_diag, turn_cost,
                                 sr, sc, start[2], gr, gc, goal[2],
                                 TURN_BOUND, ws.g, ws.parent, ws.seen, ws.closed, stamp,
                                 dist, complete, dist_lb, learned, ws.order,
                                 -1 if exact else quick_expansions)
    total = int(spent)
    if cost == CAPPED:
        dist, floor, complete = cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc)
        if dist[sr, sc] < 0:
            return -1, total, np.empty(0, dtype=np.int64), True
        absorb_cost_to_go(dist_lb, dist, floor, gr, gc)
        stamp = ws.next_stamp(rows * cols * 8)
        cost, spent, states = search(fwd_free, turn_free, cost_straight, cost_diag, turn_cost,
                                     sr, sc, start[2], gr, gc, goal[2],
                                     TURN_BOUND, ws.g, ws.parent, ws.seen, ws.closed, stamp,
                                     dist, complete, dist_lb, learned, ws.order, -1)
        total += int(spent)
    if memory is not None and cost >= 0:
        learn(memory.learned, ws.order, int(spent), ws.g, int(cost))
        memory.searches += 1
    return int(cost), total, states, False


def run_search(ws: SearchWorkspace, fwd_free: UInt8Array, turn_free: UInt8Array,
               cost_straight: Int64Array, cost_diag: Int64Array, turn_cost: int,
               start: tuple[int, int, int], goal: tuple[int, int, int],
               quick_expansions: int = QUICK_EXPANSIONS,
               memory: HeuristicMemory | None = None) -> tuple[int, int, Int64Array]:
    """(cost or -1, expansions, states) of :func:`plan_search`."""
    cost, expansions, states, _ = plan_search(ws, fwd_free, turn_free, cost_straight, cost_diag,
                                              turn_cost, start, goal, quick_expansions, memory)
    return cost, expansions, states
