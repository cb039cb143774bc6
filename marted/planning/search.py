"""The modified A* kernel over the lattice of :mod:`~marted.planning.lattice` (thesis section 5.2).

Heuristic: the distance still to pay (:mod:`~marted.planning.cost_to_go`) plus the turn
penalty times a lower bound on the turns still needed (the tabulated bound, or the turn field
of :mod:`~marted.planning.turn_field` where larger). The two add because they bound separate
parts of the cost, and both are consistent, so the first goal state popped is optimal. With
values learned by earlier searches to the same goal (Adaptive A*, Koenig and Likhachev 2005:
after a search every expanded state s learns h(s) = g(G) - g(s)) the heuristic is the max of
the two, still consistent. Ties are broken by the larger cost so far (deeper first), then by
the smaller state index, so the result is deterministic.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.planning.lattice import CAPPED, DX, DY, NO_ROUTE, Int32Array, Int64Array, UInt8Array, displacement_class

# A learned value is stored as (epoch << EPOCH_SHIFT) | value and counts only while its epoch is
# the memory's: forgetting is a new epoch, not a 0.75 MB memset or a fresh array (whose page
# faults measured 0.1-0.2 ms a search). Costs stay far below 2**40 (1 km is 2e7 here).
EPOCH_SHIFT = 40
VALUE_MASK = (1 << EPOCH_SHIFT) - 1
MAX_EPOCH = 1 << (62 - EPOCH_SHIFT)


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
