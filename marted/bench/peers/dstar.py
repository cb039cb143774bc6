"""D* Lite (Koenig and Likhachev 2002) over the planner's lattice: the replanner's bench peer.

Backwards from the goal: ``g[s]`` estimates the cost from state s to the goal, ``rhs[s]`` is
the one-step lookahead ``min over successors s' of c(s, s') + g[s']`` (0 at a goal state). The
lattice, moves and integer costs are those of :mod:`marted.planning.lattice`, so the optimum is
the replanner's. A state's queue key is ``[min(g, rhs) + h(start, s), min(g, rhs)]`` with ``h``
the exact cell distance from the start plus the turn penalty times
:data:`~marted.planning.lattice.TURN_BOUND` from the start heading (both consistent; the turn
bound satisfies the triangle inequality). This distance depends on the start and the maps, so
each call recomputes every queued key instead of D* Lite's ``km`` offset. After a sweep every
edge whose cost changed gets its source's ``rhs`` recomputed (:func:`_apply_changes`) and
:func:`_compute` repairs the states whose keys are below the start's; the path follows the
successor with the least ``c + g``. Ties: smaller ``min(g, rhs)``, then smaller state index.
The bench cases ``planning.sweep_*_dstar_50mm`` compare it with the replanner.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.bench.peers.dstar_kernels import (
    INF,
    NOT_QUEUED,
    _clean_top,
    _forward_cost,
    _grown,
    _heur,
    _is_goal,
    _lookahead,
    _pop_top,
    _sift_down,
    _update_vertex,
    start_distance,
)
from marted.planning.lattice import DX, DY, TURN_BOUND

Int64Array = npt.NDArray[np.int64]
UInt8Array = npt.NDArray[np.uint8]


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
