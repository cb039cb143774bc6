"""D* Lite (Koenig and Likhachev 2002) over the (cell, heading) lattice of :mod:`astar`.

The search runs backwards from the goal: ``g[s]`` estimates the cost from state s to the goal,
``rhs[s]`` is the one-step lookahead ``min over successors s' of c(s, s') + g[s']`` (0 at a
goal state: the goal cell at any heading, or at the asked one). The lattice, the moves and
their integer costs are those of :mod:`marted.planning.astar`, so the optimum is the same:

* successors of (r, c, h): the forward move into (r + DY[h], c + DX[h], h) (Forward Grid free
  there and, for a diagonal, at both corner cells; the destination cell's step cost) and the
  two in-place turns (Turn Grid free at (r, c); the turn penalty);
* predecessors of (r, c, h): the forward move from the cell behind in heading h, and the two
  turns at (r, c).

The queue key of a state is ``[min(g, rhs) + h(start, s), min(g, rhs)]`` with ``h`` the
exact cell distance from the start (headings ignored, :func:`start_distance`) plus the turn
penalty times the turn bound of :data:`~marted.planning.astar.TURN_BOUND` from the start
heading to the state's heading. Both terms are consistent lower bounds on the cost from the
start (the turn bound satisfies the triangle inequality: two arcs of headings sharing a
heading join into one swept in at most the sum of their turns; tests/unit/planning/
test_dstar.py checks the table). Because this distance depends on the start and the maps, each
call recomputes every queued key for the current start, the reordering D* Lite's ``km``
offset avoids; the offset needs one metric heuristic across starts and maps, which this is not.

After a sweep the caller passes the new maps; every edge whose cost changed gets its source's
``rhs`` recomputed (:func:`_apply_changes`), and :func:`_compute` repairs only the states
whose keys are below the start's. The path is read by following, from the start, the
successor with the least ``c + g``; its cost is ``rhs[start]``. Ties in the queue are broken by
the smaller ``min(g, rhs)``, then the smaller state index, so every result is deterministic.

Measured on the bench sweep streams (``marted bench --only planning.sweep``) this is not the
replanner's search. From scratch it processes 2-9 times the states the forward A* expands
(nearly all with keys below the optimum, not ties: the backward bound, from a goal that
accepts any heading, leaves more slack than the forward one with the goal-side cost-to-go).
After a rock on the path the cost rises by a few 2 m turns, so most states below the start's
new key were never settled before and the repair is close to a fresh search; it wins only
when the field has been searched around already. The bench cases
``planning.sweep_*_dstar_50mm`` keep the comparison reproducible.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.planning.astar import (
    DIAGONAL,
    DX,
    DY,
    STRAIGHT,
    TURN_BOUND,
    UNREACHABLE,
    cell_heap_pop,
    cell_heap_push,
    displacement_class,
)

Int64Array = npt.NDArray[np.int64]
UInt8Array = npt.NDArray[np.uint8]

INF = UNREACHABLE
NOT_QUEUED = -1


@njit(cache=True, nogil=True, inline="always")
def _heur(sr: int, sc: int, sh: int, s: int, cols: int, turn_cost: int, table: Int64Array,
          dist: Int64Array) -> int:
    """h(start, s): the distance bound ``dist`` from the start to s's cell plus the turn bound
    from the start's heading to s's."""
    cell = s // 8
    r = cell // cols
    c = cell % cols
    return int(dist[r, c] + turn_cost * table[sh, displacement_class(c - sc, r - sr), s % 8])


@njit(cache=True, nogil=True)
def start_distance(fwd: UInt8Array, cs: Int64Array, cd: Int64Array, sr: int, sc: int,
                   gr: int, gc: int) -> Int64Array:
    """A consistent lower bound on the distance cost from the start cell to every cell.

    Dijkstra from the start over the cell moves of the lattice (headings ignored: the same
    corner rule and destination step costs) until the goal cell is settled; cells not settled
    by then get max(last settled cost, octile distance), which is still a lower bound and
    consistent with the settled ones (the argument of
    :func:`~marted.planning.astar.absorb_cost_to_go`).
    """
    rows, cols = fwd.shape
    shift = 1
    while (1 << shift) < rows * cols:
        shift += 1
    mask = (1 << shift) - 1
    dist = np.full((rows, cols), -1, dtype=np.int64)
    tent = np.full((rows, cols), INF, dtype=np.int64)
    heap = np.empty(1024, dtype=np.int64)
    tent[sr, sc] = 0
    n = cell_heap_push(heap, 0, sr * cols + sc)  # key = cost << shift | cell
    floor = 0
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
        if r == gr and c == gc:
            break
        if n + 8 > heap.shape[0]:
            heap = _grown(heap)
        for k in range(8):
            br = r + DY[k]
            bc = c + DX[k]
            if br < 0 or br >= rows or bc < 0 or bc >= cols or not fwd[br, bc] or dist[br, bc] >= 0:
                continue
            if k % 2 == 1:
                if not (fwd[r, bc] and fwd[br, c]):
                    continue
                nd = d + cd[br, bc]
            else:
                nd = d + cs[br, bc]
            if nd < tent[br, bc]:
                tent[br, bc] = nd
                n = cell_heap_push(heap, n, (nd << shift) | (br * cols + bc))
    for r in range(rows):
        ar = abs(r - sr)
        for c in range(cols):
            if dist[r, c] < 0:
                ac = abs(c - sc)
                dist[r, c] = max(floor, STRAIGHT * max(ar, ac) + (DIAGONAL - STRAIGHT) * min(ar, ac))
    return dist


@njit(cache=True, nogil=True, inline="always")
def _forward_cost(fwd: UInt8Array, cs: Int64Array, cd: Int64Array, r: int, c: int, h: int) -> int:
    """Cost of the forward move out of (r, c, h), INF when the move is not allowed."""
    rows, cols = fwd.shape
    nr = r + DY[h]
    nc = c + DX[h]
    if nr < 0 or nr >= rows or nc < 0 or nc >= cols or not fwd[nr, nc]:
        return INF
    if h % 2 == 1:
        if not (fwd[r, nc] and fwd[nr, c]):
            return INF
        return int(cd[nr, nc])
    return int(cs[nr, nc])


@njit(cache=True, nogil=True, inline="always")
def _lookahead(fwd: UInt8Array, turn: UInt8Array, cs: Int64Array, cd: Int64Array, turn_cost: int,
               g: Int64Array, s: int) -> int:
    """min over successors s' of c(s, s') + g[s'] (INF when none leads anywhere)."""
    cols = fwd.shape[1]
    h = s % 8
    cell = s // 8
    r = cell // cols
    c = cell % cols
    best = INF
    step = _forward_cost(fwd, cs, cd, r, c, h)
    if step < INF:
        v = ((r + DY[h]) * cols + c + DX[h]) * 8 + h
        if g[v] < INF:
            best = step + g[v]
    if turn[r, c]:
        for dh in (1, 7):
            v = cell * 8 + (h + dh) % 8
            if g[v] < INF and turn_cost + g[v] < best:
                best = turn_cost + g[v]
    return best


@njit(cache=True, nogil=True, inline="always")
def _less(k1: Int64Array, k2: Int64Array, ks: Int64Array, i: int, j: int) -> bool:
    if k1[i] != k1[j]:
        return bool(k1[i] < k1[j])
    if k2[i] != k2[j]:
        return bool(k2[i] < k2[j])
    return bool(ks[i] < ks[j])


@njit(cache=True, nogil=True, inline="always")
def _swap(k1: Int64Array, k2: Int64Array, ks: Int64Array, i: int, j: int) -> None:
    k1[i], k1[j] = k1[j], k1[i]
    k2[i], k2[j] = k2[j], k2[i]
    ks[i], ks[j] = ks[j], ks[i]


@njit(cache=True, nogil=True)
def _sift_up(k1: Int64Array, k2: Int64Array, ks: Int64Array, i: int) -> None:
    while i > 0:
        p = (i - 1) >> 1
        if _less(k1, k2, ks, i, p):
            _swap(k1, k2, ks, i, p)
            i = p
        else:
            break


@njit(cache=True, nogil=True)
def _sift_down(k1: Int64Array, k2: Int64Array, ks: Int64Array, n: int, i: int) -> None:
    while True:
        a = 2 * i + 1
        if a >= n:
            break
        m = a
        if a + 1 < n and _less(k1, k2, ks, a + 1, a):
            m = a + 1
        if _less(k1, k2, ks, m, i):
            _swap(k1, k2, ks, i, m)
            i = m
        else:
            break


@njit(cache=True, nogil=True)
def _pop_top(k1: Int64Array, k2: Int64Array, ks: Int64Array, n: int) -> int:
    n -= 1
    _swap(k1, k2, ks, 0, n)
    _sift_down(k1, k2, ks, n, 0)
    return n


@njit(cache=True, nogil=True)
def _grown(a: Int64Array) -> Int64Array:
    b = np.empty(2 * a.shape[0], dtype=np.int64)
    b[: a.shape[0]] = a
    return b


@njit(cache=True, nogil=True, inline="always")
def _update_vertex(g: Int64Array, rhs: Int64Array, qk1: Int64Array, qk2: Int64Array,
                   hk1: Int64Array, hk2: Int64Array, hks: Int64Array, n: int, s: int,
                   sr: int, sc: int, sh: int, dist: Int64Array, cols: int, turn_cost: int,
                   table: Int64Array) -> int:
    """Queue s with its key when it is inconsistent, else take it out; returns the heap size
    (the caller guarantees room for one more entry)."""
    if g[s] != rhs[s]:
        m = min(g[s], rhs[s])
        a = m + _heur(sr, sc, sh, s, cols, turn_cost, table, dist)
        if qk1[s] == a and qk2[s] == m:
            return n
        qk1[s] = a
        qk2[s] = m
        hk1[n] = a
        hk2[n] = m
        hks[n] = s
        _sift_up(hk1, hk2, hks, n)
        return n + 1
    qk1[s] = NOT_QUEUED
    return n


@njit(cache=True, nogil=True)
def _clean_top(qk1: Int64Array, qk2: Int64Array, hk1: Int64Array, hk2: Int64Array,
               hks: Int64Array, n: int) -> int:
    """Drop stale entries from the top of the heap; returns the heap size."""
    while n > 0:
        s = hks[0]
        if qk1[s] == hk1[0] and qk2[s] == hk2[0]:
            break
        n = _pop_top(hk1, hk2, hks, n)
    return n


@njit(cache=True, nogil=True, inline="always")
def _is_goal(s: int, cols: int, gr: int, gc: int, gh: int) -> bool:
    cell = s // 8
    return cell // cols == gr and cell % cols == gc and (gh < 0 or s % 8 == gh)


@njit(cache=True, nogil=True)
def _compute(fwd: UInt8Array, turn: UInt8Array, cs: Int64Array, cd: Int64Array, turn_cost: int,
             g: Int64Array, rhs: Int64Array, qk1: Int64Array, qk2: Int64Array,
             hk1: Int64Array, hk2: Int64Array, hks: Int64Array, n: int,
             s_start: int, dist: Int64Array, gr: int, gc: int, gh: int,
             table: Int64Array) -> tuple[int, int, Int64Array, Int64Array, Int64Array]:
    """ComputeShortestPath (the optimised version, Koenig and Likhachev 2002, fig. 4).

    Returns (heap size, states processed, heap arrays, which may have grown)."""
    rows, cols = fwd.shape
    cell0 = s_start // 8
    sr = cell0 // cols
    sc = cell0 % cols
    sh = s_start % 8
    processed = 0
    while True:
        n = _clean_top(qk1, qk2, hk1, hk2, hks, n)
        m0 = min(g[s_start], rhs[s_start])
        start_k1 = m0 + dist[sr, sc]  # the turn bound is 0 at the start itself
        if n == 0:
            break
        top_k1 = hk1[0]
        top_k2 = hk2[0]
        if not ((top_k1 < start_k1 or (top_k1 == start_k1 and top_k2 < m0))
                or rhs[s_start] > g[s_start]):
            break
        if n + 8 > hk1.shape[0]:
            hk1 = _grown(hk1)
            hk2 = _grown(hk2)
            hks = _grown(hks)
        u = hks[0]
        m = min(g[u], rhs[u])
        new_k1 = m + _heur(sr, sc, sh, u, cols, turn_cost, table, dist)
        if top_k1 < new_k1 or (top_k1 == new_k1 and top_k2 < m):
            # The key was computed for an earlier start: queue it again with the current one.
            n = _pop_top(hk1, hk2, hks, n)
            qk1[u] = NOT_QUEUED
            n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, u, sr, sc, sh, dist, cols,
                               turn_cost, table)
            continue
        processed += 1
        n = _pop_top(hk1, hk2, hks, n)
        qk1[u] = NOT_QUEUED
        h = u % 8
        cell = u // 8
        r = cell // cols
        c = cell % cols
        pr = r - DY[h]
        pc = c - DX[h]
        has_fwd_pred = 0 <= pr < rows and 0 <= pc < cols
        fwd_step = _forward_cost(fwd, cs, cd, pr, pc, h) if has_fwd_pred else INF
        can_turn = turn[r, c] != 0
        if g[u] > rhs[u]:
            # Overconsistent: settle it and offer it to its predecessors.
            g[u] = rhs[u]
            if fwd_step < INF:
                p = (pr * cols + pc) * 8 + h
                if not _is_goal(p, cols, gr, gc, gh) and fwd_step + g[u] < rhs[p]:
                    rhs[p] = fwd_step + g[u]
                    n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist, cols,
                                       turn_cost, table)
            if can_turn:
                for dh in (1, 7):
                    p = cell * 8 + (h + dh) % 8
                    if not _is_goal(p, cols, gr, gc, gh) and turn_cost + g[u] < rhs[p]:
                        rhs[p] = turn_cost + g[u]
                        n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist,
                                           cols, turn_cost, table)
        else:
            # Underconsistent: raise it; predecessors that relied on it look again.
            g_old = g[u]
            g[u] = INF
            if fwd_step < INF:
                p = (pr * cols + pc) * 8 + h
                if not _is_goal(p, cols, gr, gc, gh) and rhs[p] == fwd_step + g_old:
                    rhs[p] = _lookahead(fwd, turn, cs, cd, turn_cost, g, p)
                n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist, cols,
                                   turn_cost, table)
            if can_turn:
                for dh in (1, 7):
                    p = cell * 8 + (h + dh) % 8
                    if not _is_goal(p, cols, gr, gc, gh) and rhs[p] == turn_cost + g_old:
                        rhs[p] = _lookahead(fwd, turn, cs, cd, turn_cost, g, p)
                    n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist, cols,
                                       turn_cost, table)
            n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, u, sr, sc, sh, dist, cols,
                               turn_cost, table)
    return n, processed, hk1, hk2, hks


@njit(cache=True, nogil=True)
def _seed(g: Int64Array, rhs: Int64Array, qk1: Int64Array, qk2: Int64Array, hk1: Int64Array,
          hk2: Int64Array, hks: Int64Array, s_start: int, cols: int, gr: int, gc: int, gh: int,
          turn_cost: int, table: Int64Array, dist: Int64Array) -> int:
    """Initialise: every state unknown, the goal states queued with rhs = 0."""
    g[:] = INF
    rhs[:] = INF
    qk1[:] = NOT_QUEUED
    cell0 = s_start // 8
    sr = cell0 // cols
    sc = cell0 % cols
    sh = s_start % 8
    n = 0
    for h in range(8):
        if gh >= 0 and h != gh:
            continue
        s = (gr * cols + gc) * 8 + h
        rhs[s] = 0
        n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, s, sr, sc, sh, dist, cols, turn_cost,
                           table)
    return n


@njit(cache=True, nogil=True)
def _apply_changes(old_fwd: UInt8Array, old_turn: UInt8Array, old_cs: Int64Array, old_cd: Int64Array,
                   fwd: UInt8Array, turn: UInt8Array, cs: Int64Array, cd: Int64Array, turn_cost: int,
                   g: Int64Array, rhs: Int64Array, qk1: Int64Array, qk2: Int64Array,
                   hk1: Int64Array, hk2: Int64Array, hks: Int64Array, n: int,
                   s_start: int, dist: Int64Array, gr: int, gc: int, gh: int,
                   table: Int64Array) -> tuple[int, int, Int64Array, Int64Array, Int64Array]:
    """Recompute ``rhs`` of every state with an outgoing edge whose cost changed between the old
    and the new maps, and queue the inconsistent ones. Returns (heap size, changed cells, heap).

    A cell x whose Forward-Grid state or step cost changed alters the forward moves into x
    (sources x - D[h] at heading h) and the diagonal moves that pass x as a corner (sources
    x - (0, DX[h]) and x - (DY[h], 0) at diagonal h); one whose Turn-Grid state changed alters
    the turns at x (its 8 states).
    """
    rows, cols = fwd.shape
    cell0 = s_start // 8
    sr = cell0 // cols
    sc = cell0 % cols
    sh = s_start % 8
    changed = 0
    for r in range(rows):
        for c in range(cols):
            moved = (fwd[r, c] != old_fwd[r, c] or cs[r, c] != old_cs[r, c] or cd[r, c] != old_cd[r, c])
            turned = turn[r, c] != old_turn[r, c]
            if not (moved or turned):
                continue
            changed += 1
            if n + 24 > hk1.shape[0]:
                hk1 = _grown(hk1)
                hk2 = _grown(hk2)
                hks = _grown(hks)
            if moved:
                for h in range(8):
                    for k in range(3 if h % 2 == 1 else 1):
                        if k == 0:
                            pr = r - DY[h]
                            pc = c - DX[h]
                        elif k == 1:
                            pr = r
                            pc = c - DX[h]
                        else:
                            pr = r - DY[h]
                            pc = c
                        if pr < 0 or pr >= rows or pc < 0 or pc >= cols:
                            continue
                        p = (pr * cols + pc) * 8 + h
                        if _is_goal(p, cols, gr, gc, gh):
                            continue
                        rhs[p] = _lookahead(fwd, turn, cs, cd, turn_cost, g, p)
                        n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist,
                                           cols, turn_cost, table)
            if turned:
                for h in range(8):
                    p = (r * cols + c) * 8 + h
                    if _is_goal(p, cols, gr, gc, gh):
                        continue
                    rhs[p] = _lookahead(fwd, turn, cs, cd, turn_cost, g, p)
                    n = _update_vertex(g, rhs, qk1, qk2, hk1, hk2, hks, n, p, sr, sc, sh, dist,
                                       cols, turn_cost, table)
    return n, changed, hk1, hk2, hks


@njit(cache=True, nogil=True)
def _follow(fwd: UInt8Array, turn: UInt8Array, cs: Int64Array, cd: Int64Array, turn_cost: int,
            g: Int64Array, s_start: int, gr: int, gc: int, gh: int) -> tuple[int, Int64Array]:
    """(cost, states) of the path that takes, from the start, the successor with the least
    c + g (forward move first, then +45, then -45 deg on equal sums); cost -1 if none."""
    rows, cols = fwd.shape
    cap = 256
    out = np.empty(cap, dtype=np.int64)
    out[0] = s_start
    k = 1
    s = s_start
    cost = 0
    limit = rows * cols * 8
    while not _is_goal(s, cols, gr, gc, gh):
        if k >= limit:
            return -1, out[:0]
        h = s % 8
        cell = s // 8
        r = cell // cols
        c = cell % cols
        best = INF
        nxt = -1
        step_best = 0
        step = _forward_cost(fwd, cs, cd, r, c, h)
        if step < INF:
            v = ((r + DY[h]) * cols + c + DX[h]) * 8 + h
            if g[v] < INF:
                best = step + g[v]
                nxt = v
                step_best = step
        if turn[r, c]:
            for dh in (1, 7):
                v = cell * 8 + (h + dh) % 8
                if g[v] < INF and turn_cost + g[v] < best:
                    best = turn_cost + g[v]
                    nxt = v
                    step_best = turn_cost
        if nxt < 0:
            return -1, out[:0]
        if k == out.shape[0]:
            out = _grown(out)
        out[k] = nxt
        k += 1
        cost += step_best
        s = nxt
    return cost, out[:k].copy()


@njit(cache=True, nogil=True)
def _rekey(g: Int64Array, rhs: Int64Array, qk1: Int64Array, qk2: Int64Array, hk1: Int64Array,
           hk2: Int64Array, hks: Int64Array, s_start: int, cols: int, turn_cost: int,
           table: Int64Array, dist: Int64Array) -> int:
    """Key every queued state afresh for this start's heuristic and rebuild the heap from them
    (the stale entries go). The heap arrays must hold one entry per state."""
    cell0 = s_start // 8
    sr = cell0 // cols
    sc = cell0 % cols
    sh = s_start % 8
    n = 0
    for s in range(qk1.shape[0]):
        if qk1[s] != NOT_QUEUED:
            m = min(g[s], rhs[s])
            qk1[s] = m + _heur(sr, sc, sh, s, cols, turn_cost, table, dist)
            qk2[s] = m
            hk1[n] = qk1[s]
            hk2[n] = m
            hks[n] = s
            n += 1
    for i in range(n // 2 - 1, -1, -1):
        _sift_down(hk1, hk2, hks, n, i)
    return n


class DStarLite:
    """One D* Lite search state: a goal state on maps of one shape with one turn penalty.

    :meth:`plan` takes the current maps and start; the first call searches from scratch, later
    calls repair what changed since the maps of the previous call. Not thread-safe.

    The queue is a binary heap of entries (k1, k2, state) in ``hk1, hk2, hks`` (``n`` live),
    plus each state's current key in ``qk1, qk2`` (``qk1 = NOT_QUEUED``: not queued). An entry
    whose key differs from its state's current key is stale and dropped when it reaches the top
    (lazy deletion: an update pushes a new entry).
    """

    def __init__(self, shape: tuple[int, int], goal: tuple[int, int, int], turn_cost: int) -> None:
        if not (0 <= goal[0] < shape[0] and 0 <= goal[1] < shape[1] and -1 <= goal[2] < 8):
            raise ValueError(f"D* Lite goal {goal} is not a cell of {shape} with a heading -1..7")
        if turn_cost < 0:
            raise ValueError(f"turn cost must be >= 0, got {turn_cost}")
        self.shape = shape
        self.goal = goal
        self.turn_cost = turn_cost
        size = shape[0] * shape[1] * 8
        self.g = np.full(size, INF, dtype=np.int64)
        self.rhs = np.full(size, INF, dtype=np.int64)
        self.qk1 = np.full(size, NOT_QUEUED, dtype=np.int64)
        self.qk2 = np.zeros(size, dtype=np.int64)
        # Room for one entry per state, as :func:`_rekey` needs; grown when stale entries pile up.
        self.hk1 = np.empty(size, dtype=np.int64)
        self.hk2 = np.empty(size, dtype=np.int64)
        self.hks = np.empty(size, dtype=np.int64)
        self.n = 0
        self._maps: tuple[UInt8Array, UInt8Array, Int64Array, Int64Array] | None = None
        self.searches = 0  # plans served (the first one from scratch)
        self.changed_cells = 0  # cells whose edges changed before the last plan
        self.processed = 0  # states processed by the last plan

    def fits(self, shape: tuple[int, int], goal: tuple[int, int, int], turn_cost: int) -> bool:
        return self.shape == shape and self.goal == goal and self.turn_cost == turn_cost

    def plan(self, fwd: UInt8Array, turn: UInt8Array, cs: Int64Array, cd: Int64Array,
             start: tuple[int, int, int]) -> tuple[int, int, Int64Array]:
        """(cost or -1, states processed, path states from start to goal) on these maps.

        The arrays must not be modified afterwards: the next call compares against them.
        """
        rows, cols = fwd.shape
        if (rows, cols) != self.shape:
            raise ValueError(f"D* Lite state is for maps of shape {self.shape}, not {(rows, cols)}")
        gr, gc, gh = self.goal
        sr, sc, sh = start
        if not (0 <= sr < rows and 0 <= sc < cols and 0 <= sh < 8):
            raise ValueError(f"D* Lite start {start} is not a state of maps {(rows, cols)}")
        s_start = (sr * cols + sc) * 8 + sh
        table = TURN_BOUND
        # The heuristic is for this start on these maps, so every queued key is recomputed
        # with it (see the module docstring on km).
        dist = start_distance(fwd, cs, cd, sr, sc, gr, gc)
        if self._maps is None:
            self.n = _seed(self.g, self.rhs, self.qk1, self.qk2, self.hk1, self.hk2, self.hks,
                           s_start, cols, gr, gc, gh, self.turn_cost, table, dist)
            self.changed_cells = rows * cols
        else:
            of, ot, ocs, ocd = self._maps
            self.n, self.changed_cells, self.hk1, self.hk2, self.hks = _apply_changes(
                of, ot, ocs, ocd, fwd, turn, cs, cd, self.turn_cost, self.g, self.rhs, self.qk1,
                self.qk2, self.hk1, self.hk2, self.hks, self.n, s_start, dist, gr, gc, gh, table)
            self.n = _rekey(self.g, self.rhs, self.qk1, self.qk2, self.hk1, self.hk2, self.hks,
                            s_start, cols, self.turn_cost, table, dist)
        self._maps = (fwd, turn, cs, cd)
        self.n, processed, self.hk1, self.hk2, self.hks = _compute(
            fwd, turn, cs, cd, self.turn_cost, self.g, self.rhs, self.qk1, self.qk2, self.hk1,
            self.hk2, self.hks, self.n, s_start, dist, gr, gc, gh, table)
        self.searches += 1
        self.processed = int(processed)
        if self.rhs[s_start] >= INF:
            return -1, int(processed), np.empty(0, dtype=np.int64)
        cost, states = _follow(fwd, turn, cs, cd, self.turn_cost, self.g, s_start, gr, gc, gh)
        if cost != self.rhs[s_start]:
            raise RuntimeError(f"D* Lite path cost {cost} differs from rhs(start) {self.rhs[s_start]}")
        return int(cost), int(processed), states
