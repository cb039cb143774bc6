"""Obstacle inflation: the Forward Grid and the Turn Grid (thesis section 5.2).

Graph search treats the rover as a point at a cell centre, so obstacles are grown by the rover's
size. A cell is *blocked* when its centre lies closer than the radius to any point of an obstacle
cell (the cell's whole square, not its centre: an obstacle may sit anywhere inside it). The
Forward Grid uses half the rover width (plus margin), the Turn Grid the radius swept turning in
place (plus margin). Cells outside the grid count as obstacles when the grid's border is a wall.

Only obstacle cells with a free 4-neighbour are stamped: any free cell within the radius of an
interior obstacle cell is within the radius of a boundary one too (the segment from the free
cell to the interior square leaves the obstacle through a boundary square), so the result is the
exact dilation at a fraction of the work. A window can be recomputed alone, which the
replanner uses after a sweep changes part of the grid.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import numpy.typing as npt
from numba import njit

BoolArray = npt.NDArray[np.bool_]
Int64Array = npt.NDArray[np.int64]


def kernel_spans(radius_m: float, resolution_m: float) -> Int64Array:
    """Row spans of the inflation disc: ``spans[k] = (di, dj_min, dj_max)``.

    Offset (di, dj) is inside when the nearest point of that cell's square is closer than the
    radius to this cell's centre: ``max(|di| - 1/2, 0)^2 + max(|dj| - 1/2, 0)^2 < (r/res)^2``.
    """
    if not (math.isfinite(radius_m) and radius_m >= 0.0):
        raise ValueError(f"inflation radius must be finite and >= 0, got {radius_m!r}")
    if not (math.isfinite(resolution_m) and resolution_m > 0.0):
        raise ValueError(f"resolution must be finite and > 0, got {resolution_m!r}")
    rc = radius_m / resolution_m
    k = math.floor(rc + 0.5) + 1
    d = np.arange(-k, k + 1)
    e = np.maximum(np.abs(d) - 0.5, 0.0)
    inside = (e[:, None] ** 2 + e[None, :] ** 2) < rc * rc
    inside[k, k] = True  # a cell always blocks itself
    rows = np.nonzero(inside.any(axis=1))[0]
    # Each row of the disc is one contiguous, symmetric run of columns.
    half = inside[rows].sum(axis=1) // 2
    return np.stack([d[rows], -half, half], axis=1).astype(np.int64)


@functools.lru_cache(maxsize=64)
def cached_spans(radius_m: float, resolution_m: float) -> Int64Array:
    """:func:`kernel_spans`, computed once per (radius, resolution) and read-only: every
    replan patches the maps with the same few kernels."""
    spans = kernel_spans(radius_m, resolution_m)
    spans.setflags(write=False)
    return spans


def kernel_reach(spans: Int64Array) -> int:
    """The largest offset of a kernel in cells (how far a change can propagate)."""
    if spans.shape[0] == 0:
        return 0
    return int(max(np.abs(spans[:, 0]).max(), spans[:, 2].max()))


@njit(cache=True, nogil=True)
def _stamp_window(obstacle: npt.NDArray[np.uint8], spans: Int64Array, border_blocked: bool,
                  border_radius_cells: float, out_blocked: npt.NDArray[np.uint8],
                  r0: int, r1: int, c0: int, c1: int) -> None:
    rows, cols = obstacle.shape
    reach = 0
    for k in range(spans.shape[0]):
        reach = max(reach, abs(spans[k, 0]), spans[k, 2])
    # A centre is (index + 1/2) cells from the outer edge, so the first nb rows and columns
    # on each side lie closer than the radius to the wall beyond the border.
    nb = max(0, int(np.ceil(border_radius_cells - 0.5))) if border_blocked else 0
    for r in range(r0, r1):
        edge_row = r < nb or r >= rows - nb
        for c in range(c0, c1):
            out_blocked[r, c] = 1 if (edge_row or c < nb or c >= cols - nb) else 0
    sr0 = max(0, r0 - reach)
    sr1 = min(rows, r1 + reach)
    sc0 = max(0, c0 - reach)
    sc1 = min(cols, c1 + reach)
    for r in range(sr0, sr1):
        for c in range(sc0, sc1):
            if obstacle[r, c] == 0:
                continue
            boundary = ((r > 0 and obstacle[r - 1, c] == 0) or (r < rows - 1 and obstacle[r + 1, c] == 0)
                        or (c > 0 and obstacle[r, c - 1] == 0) or (c < cols - 1 and obstacle[r, c + 1] == 0))
            if not boundary:
                # Interior cells are blocked themselves; their disc is covered by boundary cells.
                if r0 <= r < r1 and c0 <= c < c1:
                    out_blocked[r, c] = 1
                continue
            for k in range(spans.shape[0]):
                rr = r + spans[k, 0]
                if rr < r0 or rr >= r1:
                    continue
                ca = max(c + spans[k, 1], c0)
                cb = min(c + spans[k, 2] + 1, c1)
                for cc in range(ca, cb):
                    out_blocked[rr, cc] = 1


def inflate(obstacle: BoolArray, radius_m: float, resolution_m: float, border_blocked: bool,
            out: BoolArray | None = None, window: tuple[int, int, int, int] | None = None,
            spans: Int64Array | None = None, border_radius_m: float | None = None) -> BoolArray:
    """The blocked mask of ``obstacle`` grown by ``radius_m``.

    With ``out`` and ``window=(r0, r1, c0, c1)`` only that window of ``out`` is recomputed (in
    place); the rest is left alone. The result inside the window equals a full inflation.
    ``spans`` may pass ``kernel_spans(radius_m, resolution_m)`` computed once for many calls.
    ``border_radius_m`` (default ``radius_m``) is how far the wall beyond the border reaches.
    """
    if obstacle.ndim != 2:
        raise ValueError(f"obstacle mask must be 2-D, got shape {obstacle.shape}")
    if spans is None:
        spans = cached_spans(radius_m, resolution_m)
    rows, cols = obstacle.shape
    if out is None:
        out = np.zeros((rows, cols), dtype=np.bool_)
        window = (0, rows, 0, cols)
    elif window is None:
        window = (0, rows, 0, cols)
    r0, r1, c0, c1 = window
    r0, r1, c0, c1 = max(0, r0), min(rows, r1), max(0, c0), min(cols, c1)
    if r0 >= r1 or c0 >= c1:
        return out
    wall_m = radius_m if border_radius_m is None else border_radius_m
    _stamp_window(obstacle.view(np.uint8), spans, border_blocked, wall_m / resolution_m,
                  out.view(np.uint8), r0, r1, c0, c1)
    return out


def forward_radius_m(rover_width_m: float, margin_m: float) -> float:
    """Forward Grid radius: half the width, so a straight leg keeps both sides clear."""
    return rover_width_m / 2.0 + margin_m


def turn_radius_m(rover_length_m: float, rover_width_m: float, mode: str, margin_m: float) -> float:
    """Turn Grid radius: the circle swept by the body turning in place about its centre.

    ``half_diagonal`` is the corner's radius sqrt(L^2 + W^2)/2, the true swept circle;
    ``half_length`` is the thesis value max(L, W)/2, which lets the corners clip obstacles.
    """
    if mode == "half_diagonal":
        return math.hypot(rover_length_m, rover_width_m) / 2.0 + margin_m
    if mode == "half_length":
        return max(rover_length_m, rover_width_m) / 2.0 + margin_m
    raise ValueError(f"turn radius mode must be 'half_diagonal' or 'half_length', got {mode!r}")
