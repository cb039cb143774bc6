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

The turn bound cannot see that a rock on the straight line forces the rover out and back in
(2 m of penalty per turn). A search that runs out of its quick budget (a detour round rocks, a
boxed-in goal) therefore first computes the *turn field* ``T`` (:func:`turn_field`): the
fewest 45 deg turns from every state to the goal over this very lattice (forward moves 0, a
turn 1, the same Forward/Turn Grid and corner rules), by levels: the states that drive
straight into the goal, then those one turn from the last level, each traced back along its
ray. ``T`` is an exact shortest-path distance over the lattice's moves, at least the tabulated
bound, so the distance bound plus the turn penalty times ``T`` is still consistent, and states
it cannot route to the goal are never entered. It touches each reachable state once (about
0.5 ms at 50 mm, what some 1 500 expansions cost) and cuts such searches by 5-30x.
A replanner's :class:`HeuristicMemory` keeps the field for the goal's later searches and
*repairs* it (:func:`repair_turn_field`): after a sweep blocked cells, only a window round the
changed cells and the start is solved again, exactly within the window, with each move out of
it valued at the old field there (or the tabulated bound, where larger). The old values bound
the new ones from below (cells were only blocked), so the result is again consistent and
admissible; a window round a rock ahead costs some 20 000 states (0.2 ms) where a fresh field
costs all 93 000 (0.8 ms), and it sees the rock's extra turns, which is what the search needed.
Before any search to the goal ran long, the field repaired is one of zeros: the tabulated bound
outside the window. Measured and kept out: keeping ``T`` exact across sweeps by a dynamic
shortest-path update (Ramalingam and Reps 1996: it re-solved 5 000-15 000 states for a rock on
the path at 0.7-3 ms, slower than a fresh field), a fresh field for every later search to a
goal (the median replan rose, cheap ones paying 0.8 ms), a short search on the field as it
stood before repairing (ski rental: it lost more on the rocks that need a detour than it saved
on those that do not), a first repair round the rock alone that went on to the start only when
the old path's entry value rose (no gain), windows without the start (the states between start
and rock keep values the rock made too low: on-path replans in the third quartile went from
0.7x to 1.1x of a fresh plan), and a bit-parallel field (exact, 0.67 against 0.8 ms).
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
# The first attempt of plan_search (partial cost-to-go, tabulated turn bound) stops after
# max(QUICK_EXPANSIONS, states // FIELD_STATES_PER_EXPANSION) expansions; the second computes
# the turn field first. The field costs about what one expansion per 60 states does (0.5 ms,
# some 1 500 expansions, for the 50 mm arena's 93 000 states): restarting once the first
# attempt has spent about twice that bounds the loss either way (ski rental).
QUICK_EXPANSIONS = 2048
FIELD_STATES_PER_EXPANSION = 32
# A memory's turn field is computed afresh once this share of cells (Forward or Turn bits) got
# blocked since: a rock changes about 10 % once inflated, and a field a rock or two out of
# date still sees most of the detours.
STALE_SHARE = 0.2
REPAIR_MARGIN = 8
REPAIR_SHARE = 0.5
_AS_IS, _REPAIRED, _FRESH = 0, 1, 2  # the turn field of a replan's attempts
UNREACHABLE = np.iinfo(np.int64).max // 4
# A learned value is stored as (epoch << EPOCH_SHIFT) | value and counts only while its epoch is
# the memory's: forgetting is a new epoch, not a 0.75 MB memset or a fresh array (whose page
# faults measured 0.1-0.2 ms a search). Costs stay far below 2**40 (1 km is 2e7 here).
EPOCH_SHIFT = 40
VALUE_MASK = (1 << EPOCH_SHIFT) - 1
MAX_EPOCH = 1 << (62 - EPOCH_SHIFT)
NO_ROUTE = 1 << 20  # a turn field's value where no lattice path reaches the goal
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
def learn(learned: Int64Array, order: Int64Array, expansions: int, g: Int64Array, cost: int,
          epoch: int) -> None:
    """Adaptive A* update after a search that reached the goal at ``cost``: every expanded state
    s gets h(s) = cost - g(s) (its g is final, and cost <= g(s) + h*(s), so this never exceeds the
    true cost-to-goal; the updated heuristic stays consistent, Koenig and Likhachev 2005).
    Values are stored tagged with ``epoch`` (see :data:`EPOCH_SHIFT`)."""
    tag = epoch << EPOCH_SHIFT
    for k in range(expansions):
        s = order[k]
        v = cost - g[s]
        old = learned[s]
        if (old >> EPOCH_SHIFT) != epoch or v > (old & VALUE_MASK):
            learned[s] = tag | v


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


def pad(a: UInt8Array) -> UInt8Array:
    """The map with one blocked cell all round, flattened (the turn field's layout: state
    ``pcell * 8 + h`` with ``pcell = (row + 1) * (cols + 2) + col + 1``, so no move needs a
    bounds check)."""
    out = np.zeros((a.shape[0] + 2, a.shape[1] + 2), dtype=np.uint8)
    out[1:-1, 1:-1] = a
    return out.reshape(-1)


# The kernel defines its move test as an inner function: numba inlines those, while a call to
# a separate jitted function taking arrays pays reference counting on every call (measured:
# a 4x slower field).


@njit(cache=True, nogil=True)
def _offsets(width: int) -> tuple[Int64Array, Int64Array, Int64Array]:
    """Per heading: the padded-cell step, its column part and its row part."""
    off = np.empty(8, dtype=np.int64)
    side = np.empty(8, dtype=np.int64)
    up = np.empty(8, dtype=np.int64)
    for h in range(8):
        off[h] = DY[h] * width + DX[h]
        side[h] = DX[h]
        up[h] = DY[h] * width
    return off, side, up


@njit(cache=True, nogil=True)
def _solve_levels(fwd: UInt8Array, turn: UInt8Array, width: int, t: Int32Array, inside: UInt8Array,
                  exit_s: Int64Array, exit_l: Int64Array, nexit: int, n: int) -> None:
    """The turn field's level loop, shared by :func:`turn_field` and :func:`repair_turn_field`.

    ``exit_s[:nexit]`` are seed states with their levels ``exit_l``; ``inside`` marks the padded
    cells that may be solved (``t`` there must hold NO_ROUTE), ``n`` bounds their states. Level
    by level: every state that drives straight into a seed shares its level (the ray traced
    back), and the two turns in place of each state solved seed the next level."""
    off, side, up = _offsets(width)

    def forward_ok(q: int, h: int) -> bool:  # the move out of cell q in heading h
        if fwd[q] == 0 or fwd[q + off[h]] == 0:
            return False
        return (h & 1) == 0 or (fwd[q + side[h]] != 0 and fwd[q + up[h]] != 0)

    by_level = np.argsort(exit_l[:nexit], kind="mergesort")
    cur = np.empty(n, dtype=np.int64)
    seeds = np.empty(2 * n + nexit + 8, dtype=np.int64)
    nseed = 0
    k = 0
    level = exit_l[by_level[0]] if nexit > 0 else 0
    while nseed > 0 or k < nexit:
        while k < nexit and exit_l[by_level[k]] == level:
            seeds[nseed] = exit_s[by_level[k]]
            nseed += 1
            k += 1
        ncur = 0
        for i in range(nseed):
            s = seeds[i]
            if t[s] <= level:
                continue
            h = s & 7
            step = off[h] * 8
            p = s >> 3
            while True:
                t[s] = level
                cur[ncur] = s
                ncur += 1
                q = p - off[h]
                if inside[q] == 0 or not forward_ok(q, h):
                    break
                s -= step
                p = q
                if t[s] <= level:
                    break
        nseed = 0
        for i in range(ncur):
            s = cur[i]
            if fwd[s >> 3] != 0 and turn[s >> 3] != 0:
                base = s & ~7
                h = s & 7
                a = base + ((h + 1) & 7)
                b = base + ((h + 7) & 7)
                if t[a] > level + 1:
                    seeds[nseed] = a
                    nseed += 1
                if t[b] > level + 1:
                    seeds[nseed] = b
                    nseed += 1
        level += 1
        if nseed == 0 and k < nexit:
            level = max(level, exit_l[by_level[k]])


@njit(cache=True, nogil=True)
def turn_field(fwd: UInt8Array, turn: UInt8Array, width: int, goal_cell: int, gh: int) -> Int32Array:
    """The fewest turns ``T`` (see the module notes) over the padded maps (:func:`pad`,
    ``width`` = cols + 2) to the goal at padded cell ``goal_cell`` and heading ``gh`` (-1: any
    heading); :data:`NO_ROUTE` where no lattice path reaches it."""
    n = fwd.shape[0] * 8
    t = np.full(n, NO_ROUTE, dtype=np.int32)
    seeds = np.empty(8, dtype=np.int64)
    nseed = 0
    for h in range(8):
        if gh < 0 or h == gh:
            seeds[nseed] = goal_cell * 8 + h
            nseed += 1
    # Every Forward-free cell may be solved (the blocked ring stops every ray).
    _solve_levels(fwd, turn, width, t, fwd, seeds, np.zeros(8, dtype=np.int64), nseed, n)
    return t


@njit(cache=True, nogil=True)
def repair_turn_field(fwd: UInt8Array, turn: UInt8Array, width: int, t: Int32Array, pr0: int, pr1: int,
                      pc0: int, pc1: int, goal_cell: int, gh: int, table: Int64Array) -> int:
    """Recompute ``t`` (a turn field over the padded maps, see :func:`turn_field`) in place over
    the window of padded rows [pr0, pr1) x columns [pc0, pc1), whose cells must all lie inside
    the pad ring; returns the window's state count.

    Inside, ``t`` becomes the fewest turns over these maps' moves that stay in the window and
    end at the goal, or at a forward move out of the window valued at ``t`` there. When ``t``
    outside is a consistent lower bound of the fewest turns (an older field, on maps that have
    only lost free cells since), the result is one too: every move inside is solved exactly, a
    move out of the window costs at least the difference by construction, and a move into it
    too because the old values cannot exceed the new ones (they bound every route the window
    solves). A rock then only costs the window around it, rather than a whole field.
    """
    off, side, up = _offsets(width)

    def forward_ok(q: int, h: int) -> bool:  # the move out of cell q in heading h
        if fwd[q] == 0 or fwd[q + off[h]] == 0:
            return False
        return (h & 1) == 0 or (fwd[q + side[h]] != 0 and fwd[q + up[h]] != 0)

    rows_w = pr1 - pr0
    cols_w = pc1 - pc0
    n = rows_w * cols_w * 8
    # Exits: a forward move from a border cell of the window to a cell outside it.
    exits = 2 * (rows_w + cols_w) * 8 + 8
    exit_s = np.empty(exits, dtype=np.int64)
    exit_l = np.empty(exits, dtype=np.int64)
    nexit = 0
    g_r = goal_cell // width
    g_c = goal_cell - g_r * width
    ge = gh if gh >= 0 else 8
    for r in range(pr0, pr1):
        for c in range(pc0, pc1):
            q = r * width + c
            for h in range(8):
                t[q * 8 + h] = NO_ROUTE
    for r in range(pr0, pr1):
        for c in range(pc0, pc1):
            if pr0 < r < pr1 - 1 and pc0 < c < pc1 - 1:
                continue
            q = r * width + c
            for h in range(8):
                nr = r + DY[h]
                nc = c + DX[h]
                if pr0 <= nr < pr1 and pc0 <= nc < pc1:
                    continue
                if not forward_ok(q, h):
                    continue
                # The exit's value: the field there, or the tabulated turn bound where larger
                # (both are consistent lower bounds; a field of zeros is the bound alone).
                v = max(t[(q + off[h]) * 8 + h],
                        table[h, displacement_class(g_c - nc, g_r - nr), ge])
                if v < NO_ROUTE:
                    exit_s[nexit] = q * 8 + h
                    exit_l[nexit] = v
                    nexit += 1
    if pr0 <= g_r < pr1 and pc0 <= g_c < pc1:
        for h in range(8):
            if gh < 0 or h == gh:
                exit_s[nexit] = goal_cell * 8 + h
                exit_l[nexit] = 0
                nexit += 1
    inside = np.zeros(fwd.shape[0], dtype=np.uint8)
    for r in range(pr0, pr1):
        inside[r * width + pc0:r * width + pc1] = 1
    _solve_levels(fwd, turn, width, t, inside, exit_s, exit_l, nexit, n)
    return n


@njit(cache=True, nogil=True)
def search(fwd_free: UInt8Array, turn_free: UInt8Array, cost_straight: Int64Array,
           cost_diag: Int64Array, turn_cost: int, sr: int, sc: int, sh: int,
           gr: int, gc: int, gh: int, table: Int64Array, g: Int64Array, parent: Int64Array,
           seen: Int32Array, closed: Int32Array, stamp: int, to_go: Int64Array,
           complete: bool, dist_lb: Int64Array, learned: Int64Array, learn_epoch: int,
           turns: Int32Array, turn_width: int, order: Int64Array,
           max_expansions: int) -> tuple[int, int, Int64Array]:
    """A* from (sr, sc, sh) to the goal cell (gr, gc) at heading gh (-1: any).

    ``g``, ``parent``, ``seen`` and ``closed`` are workspace arrays of one entry a state, reused
    between searches: an entry counts only where ``seen`` (``closed``) equals ``stamp``, so
    nothing is cleared per search. ``to_go, complete`` come from :func:`cost_to_go` for this
    goal and start (when complete, cells that cannot reach the goal are never entered).
    The heuristic is ``max(dist_lb[cell] + turn bound, learned[state])``: ``dist_lb`` a
    consistent per-cell distance bound (see :func:`absorb_cost_to_go`), ``learned`` a
    consistent per-state bound from earlier searches (zeros: none). ``turns`` (empty: none) is
    the :func:`turn_field` to this goal over these maps (padded layout, ``turn_width`` =
    cols + 2): where larger it replaces the turn bound, and
    states it says cannot reach the goal are never entered. Expanded states are written
    to ``order`` in expansion order (for :func:`learn`). It stops with cost CAPPED after
    ``max_expansions`` (-1: no limit). Returns (cost, expansions, states) with states the path's
    state indices from start to goal (``((row * cols) + col) * 8 + h``); cost -1 and no states
    when no path exists.
    """
    rows, cols = fwd_free.shape
    # Every expansion pushes at most 3 entries, so the heap never outgrows this (np.empty
    # touches no memory until used). The heap and heuristic are inner functions, which numba
    # inlines: calls to separate jitted functions taking arrays pay reference counting on
    # every call, which cost about half of the search time.
    cap = 3 * g.shape[0] + 8
    hf = np.empty(cap, dtype=np.int64)
    hg = np.empty(cap, dtype=np.int64)
    hs = np.empty(cap, dtype=np.int64)
    ge = gh if gh >= 0 else 8

    def less(i: int, j: int) -> bool:
        if hf[i] != hf[j]:
            return bool(hf[i] < hf[j])
        if hg[i] != hg[j]:
            return bool(hg[i] > hg[j])
        return bool(hs[i] < hs[j])

    def swap(i: int, j: int) -> None:
        hf[i], hf[j] = hf[j], hf[i]
        hg[i], hg[j] = hg[j], hg[i]
        hs[i], hs[j] = hs[j], hs[i]

    def push(n: int, f: int, gv: int, sv: int) -> int:
        hf[n] = f
        hg[n] = gv
        hs[n] = sv
        i = n
        while i > 0:
            p = (i - 1) >> 1
            if less(i, p):
                swap(i, p)
                i = p
            else:
                break
        return n + 1

    def pop(n: int) -> int:  # moves the top entry to n - 1, restores the heap over [0, n - 1)
        n -= 1
        swap(0, n)
        i = 0
        while True:
            a = 2 * i + 1
            if a >= n:
                break
            m = a
            if a + 1 < n and less(a + 1, a):
                m = a + 1
            if less(m, i):
                swap(i, m)
                i = m
            else:
                break
        return n

    use_turns = turns.shape[0] > 0

    def heuristic(r: int, c: int, h: int, sv: int) -> int:  # -1: the goal is out of reach
        bound = table[h, displacement_class(gc - c, gr - r), ge]
        if use_turns:
            # Exact fewest turns >= the direction bound; both are consistent.
            tv = turns[((r + 1) * turn_width + c + 1) * 8 + h]
            if tv >= NO_ROUTE:
                return -1
            bound = max(bound, tv)
        base = dist_lb[r, c] + turn_cost * bound
        # The max of two consistent heuristics is consistent (Adaptive A*: ``learned`` holds
        # g(goal) - g(s) from earlier searches to this goal, 0 where nothing was learned).
        lv = learned[sv]
        if (lv >> EPOCH_SHIFT) == learn_epoch:
            base = max(base, lv & VALUE_MASK)
        return int(base)

    s0 = (sr * cols + sc) * 8 + sh
    g[s0] = 0
    parent[s0] = -1
    seen[s0] = stamp
    h0 = heuristic(sr, sc, sh, s0)
    if h0 < 0:
        return -1, 0, np.empty(0, dtype=np.int64)
    n = push(0, h0, 0, s0)
    expansions = 0
    found = -1
    while n > 0:
        n = pop(n)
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
                    ht = heuristic(nr, nc, h, t)
                    if ht >= 0:
                        g[t] = ng
                        seen[t] = stamp
                        parent[t] = s
                        n = push(n, ng + ht, ng, t)
        # Turns in place, +-45 deg.
        if turn_free[r, c]:
            for dh in (1, 7):
                nh = (h + dh) % 8
                t = cell * 8 + nh
                ng = gs + turn_cost
                if closed[t] != stamp and (seen[t] != stamp or ng < g[t]):
                    ht = heuristic(r, c, nh, t)
                    if ht >= 0:
                        g[t] = ng
                        seen[t] = stamp
                        parent[t] = s
                        n = push(n, ng + ht, ng, t)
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
        self.no_turns = np.zeros(0, dtype=np.int32)  # no turn field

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
    or dearer: the owner must :meth:`forget` when any cell of the maps gets freer or cheaper,
    or the goal state changes. The start may move freely (every value is a bound to the goal).

    ``turns`` is the turn field toward this goal (None: none yet): computed by a search that
    ran long, then repaired by each later search round the cells blocked since
    (``turn_maps``, copies of the Forward and Turn maps it is consistent for). It is computed
    afresh once ``STALE_SHARE`` of the cells have been blocked since the last fresh one
    (``field_maps``), or when a search on it runs long. ``search_maps`` are the maps of the last search,
    which tell a replan what changed.

    Forgetting (:meth:`forget`) starts a new ``epoch``: learned values are stored tagged with
    theirs and count only in their own, so nothing is cleared or reallocated.
    """

    def __init__(self, shape: tuple[int, int], goal: tuple[int, int, int]) -> None:
        self.shape = shape
        self.goal = goal
        self.learned = np.zeros(shape[0] * shape[1] * 8, dtype=np.int64)
        self.dist_lb = np.zeros(shape, dtype=np.int64)
        self.searches = 0  # searches that taught this memory
        self.cleared = True
        self.epoch = 1  # learned values of other epochs are forgotten (0: the workspace's none)
        self.turns: Int32Array | None = None
        self.turn_maps: tuple[UInt8Array, UInt8Array] | None = None  # Forward, Turn
        self.field_maps: tuple[UInt8Array, UInt8Array] | None = None  # those of the last fresh field
        self.field_repairs = 0  # searches that repaired ``turns`` in a window
        self.search_maps: tuple[UInt8Array, UInt8Array] | None = None  # maps of the last search
        self.field_reuses = 0  # searches that used ``turns`` without computing it

    def fits(self, shape: tuple[int, int], goal: tuple[int, int, int]) -> bool:
        return self.shape == shape and self.goal == goal

    def forget(self, goal: tuple[int, int, int]) -> None:
        """Everything learned, for ``goal`` on maps of the same shape (the arrays are kept: the
        learned values by a new epoch, the small distance bound zeroed)."""
        self.goal = goal
        self.epoch += 1
        if self.epoch >= MAX_EPOCH:  # some 8 million forgets: clear once and count again
            self.learned.fill(0)
            self.epoch = 1
        self.cleared = False  # dist_lb is zeroed when next used (a replanner forgets every tier)
        self.searches = 0
        self.turns = None
        self.turn_maps = None
        self.field_maps = None
        self.field_repairs = 0
        self.search_maps = None
        self.field_reuses = 0


@njit(cache=True, nogil=True)
def _map_changes(fwd: UInt8Array, turn: UInt8Array, old_fwd: UInt8Array, old_turn: UInt8Array,
                 field_fwd: UInt8Array, field_turn: UInt8Array) -> tuple[bool, int, tuple[int, int, int, int], int]:
    """One pass over the maps: (any cell freer than ``old``, cells changed since ``old``, their
    padded box (rows, then columns, half-open), bits changed since ``field``)."""
    freed = False
    changed = 0
    stale = 0
    r0 = c0 = 1 << 30
    r1 = c1 = -1
    for r in range(fwd.shape[0]):
        for c in range(fwd.shape[1]):
            f, t = fwd[r, c], turn[r, c]
            if f > old_fwd[r, c] or t > old_turn[r, c]:
                freed = True
            if f != old_fwd[r, c] or t != old_turn[r, c]:
                changed += 1
                r0 = min(r0, r + 1)
                r1 = max(r1, r + 2)
                c0 = min(c0, c + 1)
                c1 = max(c1, c + 2)
            stale += (f != field_fwd[r, c]) + (t != field_turn[r, c])
    return freed, changed, (r0, r1, c0, c1), stale


def _repair_window(box: tuple[int, int, int, int], width: int, rows_p: int, sr: int,
                   sc: int) -> tuple[int, int, int, int] | None:
    """The padded box (rows, then columns, half-open) of the changed cells (``box``) and the
    start, grown by ``REPAIR_MARGIN``; None when it covers more than ``REPAIR_SHARE`` of the
    cells (a fresh field then costs about as much)."""
    pr0 = max(1, min(box[0], sr + 1) - REPAIR_MARGIN)
    pr1 = min(rows_p - 1, max(box[1], sr + 2) + REPAIR_MARGIN)
    pc0 = max(1, min(box[2], sc + 1) - REPAIR_MARGIN)
    pc1 = min(width - 1, max(box[3], sc + 2) + REPAIR_MARGIN)
    if (pr1 - pr0) * (pc1 - pc0) > REPAIR_SHARE * (rows_p - 2) * (width - 2):
        return None
    return pr0, pr1, pc0, pc1


def _full_cost_to_go(fwd_free: UInt8Array, cost_straight: Int64Array, cost_diag: Int64Array, gr: int,
                     gc: int, sr: int, sc: int, dist_lb: Int64Array) -> tuple[Int64Array, bool] | None:
    """The cost-to-go run until the start is settled, absorbed into ``dist_lb``: (cost, complete),
    or None when no cell route joins start and goal (the goal is enclosed)."""
    dist, floor, complete = cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc, -1)
    if dist[sr, sc] < 0:
        return None
    absorb_cost_to_go(dist_lb, dist, floor, gr, gc)
    return dist, complete


def plan_search(ws: SearchWorkspace, fwd_free: UInt8Array, turn_free: UInt8Array,
                cost_straight: Int64Array, cost_diag: Int64Array, turn_cost: int,
                start: tuple[int, int, int], goal: tuple[int, int, int],
                quick_expansions: int | None = None,
                memory: HeuristicMemory | None = None) -> tuple[int, int, Int64Array, bool]:
    """:func:`search` with a workspace: start (row, col, h), goal (row, col, h or -1).

    The cost-to-go first runs from the goal on a small budget of cells: enough to find a
    small enclosure of the goal at once and to sharpen the heuristic around it. A search on
    that partial cost-to-go (unsettled cells fall back to the octile distance) and the
    tabulated turn bound answers easy requests within ``quick_expansions`` (None: the default
    rule at :data:`FIELD_STATES_PER_EXPANSION`). When it runs out,
    the full cost-to-go (it also tells a large enclosure apart) and the turn field
    (:func:`turn_field`) are computed and the search runs again without limit. Every bound
    used is consistent, so the optimum is the same either way.
    With ``memory`` (for this goal, on maps that only got more blocked or dearer since it was
    taught) the heuristic also uses what earlier searches learned, and this search teaches it.
    A later search of the memory's goal (a replan) skips the short first attempt: it repairs
    the memory's turn field round what changed since the last search (see the module notes)
    and searches on it at once, with a fresh field only when that runs long; the full
    cost-to-go is not recomputed (the field carries the detours, and the memory's distance
    bounds from earlier searches stay valid).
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
        learned, epoch = ws.no_learning, 0
    else:
        if not memory.cleared:
            memory.dist_lb.fill(0)
            memory.cleared = True
        dist_lb = memory.dist_lb
        # Nothing is learned before the first search of an epoch: read the workspace's zeros
        # (a cache-warm array) rather than the memory's.
        learned, epoch = (memory.learned, memory.epoch) if memory.searches > 0 else (ws.no_learning, 0)
    absorb_cost_to_go(dist_lb, dist, floor, gr, gc)
    width = cols + 2
    cap = (quick_expansions if quick_expansions is not None
           else max(QUICK_EXPANSIONS, rows * cols * 8 // FIELD_STATES_PER_EXPANSION))
    if memory is not None and memory.searches > 0 and memory.search_maps is not None:
        # A replan of this goal: the field is brought up to these maps around what changed
        # since the last search (a field of zeros, the tabulated bound alone, when no search to
        # the goal has run long), then searched at once.
        maps = (fwd_free.copy(), turn_free.copy())  # the caller's arrays may change later
        if memory.turns is None:
            memory.turns = np.zeros((rows + 2) * width * 8, dtype=np.int32)
            memory.turn_maps = memory.search_maps
            memory.field_maps = None
        old_fwd, old_turn = memory.turn_maps  # type: ignore[misc]
        field_fwd, field_turn = memory.field_maps or memory.turn_maps  # type: ignore[misc]
        freed, changed, box, stale = _map_changes(fwd_free, turn_free, old_fwd, old_turn, field_fwd, field_turn)
        if freed:
            raise ValueError("heuristic memory used on maps with cells freed since it was taught")
        fresh_field = memory.field_maps is not None and stale > STALE_SHARE * rows * cols
        window = None if fresh_field or changed == 0 else _repair_window(box, width, rows + 2, sr, sc)
        # The field repaired around the change (measured: repairing at once beats a short
        # search on the field as it was first, which only pays where the change needs no
        # detour), or as it is when nothing changed; fresh when either runs long.
        stages = (_FRESH,) if fresh_field else (_REPAIRED, _FRESH) if window is not None else (_AS_IS, _FRESH)
        total = 0
        fwd_p, turn_p = (pad(fwd_free), pad(turn_free)) if stages[0] != _AS_IS else (fwd_free, turn_free)
        for k, stage in enumerate(stages):
            if stage == _FRESH and fwd_p is fwd_free:  # padded only for a field's kernels
                fwd_p, turn_p = pad(fwd_free), pad(turn_free)
            if stage == _REPAIRED:
                pr0, pr1, pc0, pc1 = window  # type: ignore[misc]
                repair_turn_field(fwd_p, turn_p, width, memory.turns, pr0, pr1, pc0, pc1,
                                  (gr + 1) * width + gc + 1, goal[2], TURN_BOUND)
                memory.turn_maps = maps
                memory.field_repairs += 1
            elif stage == _FRESH:
                if not exact:
                    # The full cost-to-go first, as a fresh plan has it by now: an enclosed goal
                    # (a rock that closed the only way) then fails without a field.
                    full = _full_cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc, dist_lb)
                    if full is None:
                        return -1, total, np.empty(0, dtype=np.int64), True
                    dist, complete = full
                    exact = True
                memory.turns = turn_field(fwd_p, turn_p, width, (gr + 1) * width + gc + 1, goal[2])
                memory.turn_maps = memory.field_maps = maps
                fresh_field = True
            if k > 0:
                stamp = ws.next_stamp(rows * cols * 8)
            limit = -1 if stage == _FRESH else cap
            cost, spent, states = search(fwd_free, turn_free, cost_straight, cost_diag, turn_cost,
                                         sr, sc, start[2], gr, gc, goal[2],
                                         TURN_BOUND, ws.g, ws.parent, ws.seen, ws.closed, stamp,
                                         dist, complete, dist_lb, learned, epoch, memory.turns, width, ws.order,
                                         limit)
            total += int(spent)
            if cost != CAPPED:
                break
        if not fresh_field:
            memory.field_reuses += 1
        if cost >= 0:
            learn(memory.learned, ws.order, int(spent), ws.g, int(cost), memory.epoch)
            memory.searches += 1
            memory.search_maps = maps
        elif not exact and _full_cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc, dist_lb) is None:
            # An enclosed goal told apart from a lattice without a path, as a fresh plan does.
            return -1, total, np.empty(0, dtype=np.int64), True
        return int(cost), total, states, False
    cost, spent, states = search(fwd_free, turn_free, cost_straight, cost_diag, turn_cost,
                                 sr, sc, start[2], gr, gc, goal[2],
                                 TURN_BOUND, ws.g, ws.parent, ws.seen, ws.closed, stamp,
                                 dist, complete, dist_lb, learned, epoch, ws.no_turns, width, ws.order, cap)
    total = int(spent)
    if cost == CAPPED:
        if not exact:
            full = _full_cost_to_go(fwd_free, cost_straight, cost_diag, gr, gc, sr, sc, dist_lb)
            if full is None:
                return -1, total, np.empty(0, dtype=np.int64), True
            dist, complete = full
        fwd_p, turn_p = pad(fwd_free), pad(turn_free)
        turns = turn_field(fwd_p, turn_p, width, (gr + 1) * width + gc + 1, goal[2])
        if memory is not None:
            memory.turns = turns
            memory.turn_maps = memory.field_maps = (fwd_free.copy(), turn_free.copy())
        stamp = ws.next_stamp(rows * cols * 8)
        cost, spent, states = search(fwd_free, turn_free, cost_straight, cost_diag, turn_cost,
                                     sr, sc, start[2], gr, gc, goal[2],
                                     TURN_BOUND, ws.g, ws.parent, ws.seen, ws.closed, stamp,
                                     dist, complete, dist_lb, learned, epoch, turns, width, ws.order, -1)
        total += int(spent)
    if memory is not None and cost >= 0:
        learn(memory.learned, ws.order, int(spent), ws.g, int(cost), memory.epoch)
        memory.searches += 1
        memory.search_maps = (fwd_free.copy(), turn_free.copy())
    return int(cost), total, states, False


def run_search(ws: SearchWorkspace, fwd_free: UInt8Array, turn_free: UInt8Array,
               cost_straight: Int64Array, cost_diag: Int64Array, turn_cost: int,
               start: tuple[int, int, int], goal: tuple[int, int, int],
               quick_expansions: int | None = None,
               memory: HeuristicMemory | None = None) -> tuple[int, int, Int64Array]:
    """(cost or -1, expansions, states) of :func:`plan_search`."""
    cost, expansions, states, _ = plan_search(ws, fwd_free, turn_free, cost_straight, cost_diag,
                                              turn_cost, start, goal, quick_expansions, memory)
    return cost, expansions, states
