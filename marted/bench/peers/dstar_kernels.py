"""The D* Lite peer's kernels: its heuristic, the lattice's move costs and its priority queue.

``h(start, s)`` is the exact cell distance from the start (headings ignored,
:func:`start_distance`) plus the turn penalty times the turn bound from the start heading;
:func:`_lookahead` is ``rhs``, the best successor's ``c + g``. The queue is a binary heap of
(k1, k2, state) entries with lazy deletion (see :class:`marted.bench.peers.dstar.DStarLite`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.planning.cost_to_go import cell_heap_pop, cell_heap_push
from marted.planning.lattice import DIAGONAL, DX, DY, STRAIGHT, UNREACHABLE, displacement_class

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
