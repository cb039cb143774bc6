"""The turn field: the fewest 45 deg turns from every lattice state to the goal.

The turn bound of :mod:`~marted.planning.lattice` cannot see that a rock on the straight line
forces the rover out and back in (2 m of penalty per turn). :func:`turn_field` computes ``T``
over this very lattice (forward moves 0, a turn 1, the same Forward/Turn Grid and corner
rules) by levels: the states that drive straight into the goal, then those one turn from the
last level, each traced back along its ray. ``T`` is an exact shortest-path distance, at least
the tabulated bound, so the distance bound plus the turn penalty times ``T`` stays consistent,
and states it cannot route to the goal are never entered. :func:`repair_turn_field` solves it
again only in a window round the cells blocked since and the start, each move out of the window
valued at the old field there: the old values bound the new ones from below (cells were only
blocked), so the result is again consistent and admissible.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.planning.lattice import DX, DY, NO_ROUTE, Int32Array, Int64Array, UInt8Array, displacement_class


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
