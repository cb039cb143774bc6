"""The (cell, heading) lattice of the modified A* (thesis section 5.2) and its turn bound.

A state is (row, col, h) with heading ``h`` in 45 deg steps counter-clockwise from +x (h = 0
east, 2 north = +y, 4 west, 6 south). A **forward** move goes to the neighbour in the current
heading (Forward Grid free there and, for a diagonal, at both cells beside the corner it
passes); a **turn in place** by +-45 deg needs the Turn Grid free at the cell. Costs are
integers (exact ties): a straight step costs ``1000 * m``, a diagonal one ``1414 * m`` with
``m >= 1`` the destination cell's cost factor, a turn the turn penalty in the same unit: the
thesis' score (distance travelled, orientation changes penalised heavily) made exact.

:data:`TURN_BOUND` is a lower bound on the turns still needed: the headings a path uses form a
contiguous arc containing the current heading whose cone must contain the displacement to the
goal (and the goal heading when one is asked for); the fewest turn steps that sweep such an
arc, tabulated over 8 headings x 17 displacement classes x 9 goal headings.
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
UNREACHABLE = np.iinfo(np.int64).max // 4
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
