"""Post-processing of the A* path (thesis section 5.2).

First the path is cut to waypoints where the heading changes (the thesis' critical points);
then a Bresenham-style line test over the Forward Grid drops waypoints that only exist because
the lattice allows 45 deg angles (stair steps). The line test is the *supercover* form: every
cell the straight segment between two cell centres touches must be Forward-free, and where the
segment passes exactly through a cell corner both cells beside the corner must be free too,
the same rule the A* applies to diagonal moves, so a shortcut never cuts an obstacle corner.

A shortcut keeps waypoints a subset of the A* turn cells, which are Turn-Grid free. The start
and goal need care: a new first leg means a turn at the start, and a new last leg a turn at
the goal when a goal yaw is asked for, so such shortcuts are taken only where the Turn Grid is
free there.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numba import njit

from marted.planning.lattice import displacement_class

UInt8Array = npt.NDArray[np.uint8]


@njit(cache=True, nogil=True)
def line_free(fwd_free: UInt8Array, r0: int, c0: int, r1: int, c1: int) -> bool:
    """Whether every cell the segment between the two cell centres touches is free."""
    rows, cols = fwd_free.shape
    dx = c1 - c0
    dy = r1 - r0
    nx = abs(dx)
    ny = abs(dy)
    sx = 1 if dx > 0 else -1
    sy = 1 if dy > 0 else -1
    r = r0
    c = c0
    if not (0 <= r < rows and 0 <= c < cols and fwd_free[r, c]):
        return False
    ix = 0
    iy = 0
    while ix < nx or iy < ny:
        # Compare where the segment crosses the next vertical vs horizontal cell border.
        lhs = (1 + 2 * ix) * ny
        rhs = (1 + 2 * iy) * nx
        if lhs == rhs:
            # Through a corner: the two cells beside it must be free, then step diagonally.
            if not (fwd_free[r, c + sx] and fwd_free[r + sy, c]):
                return False
            c += sx
            r += sy
            ix += 1
            iy += 1
        elif lhs < rhs:
            c += sx
            ix += 1
        else:
            r += sy
            iy += 1
        if not (0 <= r < rows and 0 <= c < cols and fwd_free[r, c]):
            return False
    return True


def turn_cells(states: npt.NDArray[np.int64], cols: int) -> list[tuple[int, int]]:
    """Cells of the lattice path where the heading changes, with the start and the goal."""
    cell = states // 8
    keep = np.zeros(cell.shape[0], dtype=np.bool_)
    keep[0] = True
    keep[-1] = True
    # A turn is two consecutive states in one cell; keep that cell once.
    turn = cell[1:] == cell[:-1]
    keep[1:] |= turn & ~np.concatenate(([False], turn[:-1]))
    picked = cell[keep]
    cells = [divmod(int(picked[0]), cols)]
    for v in picked[1:].tolist():
        rc = divmod(int(v), cols)
        if rc != cells[-1]:
            cells.append(rc)
    if len(cells) == 1:
        cells.append(cells[0])
    return cells


def shortcut(points: list[tuple[int, int]], fwd_free: UInt8Array, start_turn_ok: bool,
             start_heading: int, goal_heading: int | None, goal_turn_ok: bool) -> list[tuple[int, int]]:
    """Drop waypoints a straight, collision-free leg can skip (greedy, farthest first).

    ``start_heading`` is the lattice heading the rover leaves the start on; ``goal_heading`` the
    heading it must arrive in (None: any). Consecutive legs in the same direction are merged.
    """
    n = len(points) - 1
    if n <= 1:
        return list(points)
    out = [points[0]]
    i = 0
    while i < n:
        j = n
        while j > i + 1:
            (ri, ci), (rj, cj) = points[i], points[j]
            direction = displacement_class(cj - ci, rj - ri)
            if i == 0 and not start_turn_ok and direction != start_heading:
                j -= 1
                continue
            if j == n and goal_heading is not None and not goal_turn_ok and direction != goal_heading:
                j -= 1
                continue
            if line_free(fwd_free, ri, ci, rj, cj):
                break
            j -= 1
        out.append(points[j])
        i = j
    merged = [out[0]]
    for k in range(1, len(out) - 1):
        a, b, c = merged[-1], out[k], out[k + 1]
        v1 = (b[0] - a[0], b[1] - a[1])
        v2 = (c[0] - b[0], c[1] - b[1])
        if v1[0] * v2[1] - v1[1] * v2[0] == 0 and v1[0] * v2[0] + v1[1] * v2[1] > 0:
            continue
        merged.append(b)
    merged.append(out[-1])
    return merged
