"""The search driver of the modified A*: a quick attempt, then the full heuristic (thesis 5.2).

:func:`plan_search` first runs the kernel (:mod:`~marted.planning.search`) on a partial
cost-to-go and the tabulated turn bound within a small budget; a search that runs out (a detour
round rocks, a boxed-in goal) gets the full cost-to-go and the turn field and runs again
without limit. Every bound is consistent, so the optimum is the same either way.
:class:`HeuristicMemory` keeps, per goal, what earlier searches taught (learned values,
distance bounds, the turn field) for a replanner: a later search repairs the field round what
changed and searches on it at once. :class:`SearchWorkspace` holds the per-state arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.planning.cost_to_go import absorb_cost_to_go, cost_to_go
from marted.planning.lattice import CAPPED, TURN_BOUND, Int32Array, Int64Array, UInt8Array
from marted.planning.search import MAX_EPOCH, learn, search
from marted.planning.turn_field import pad, repair_turn_field, turn_field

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
