"""Hidden ground and crater shadows along the lines of sight (step 4 of the default detector).

From a 0.35 m sensor most of a crater hides behind its near rim (thesis section 4.3 loses the
crater at 2.5 m so). The sensor position gives every return its line of sight, so the empty
cells between a crater's first evidence and the rim that closes the stretch are walked in
(:func:`shadow_walk`), and long gaps of ground returns on one line of sight are hidden ground
(:func:`gap_shadow`), reported UNKNOWN unless another cue makes them a crater. Gaps count only
beyond the sweep's own line spacing (:func:`scan_lines`) and inside its footprint
(:func:`nearest_by_bearing`): nearer than a bearing's nearest return nothing was scanned.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.messages import FloatArray
from marted.perception.sweep import Sweep


@njit(cache=True, nogil=True)
def bearing_bin(dx: float, dy: float, bins: int) -> int:
    """Bearing sector of (dx, dy) by the "diamond angle" (monotonic in the bearing, no
    trigonometry): sectors are a little wider toward the diagonals, the same for every caller."""
    s = abs(dx) + abs(dy)
    if s <= 0.0:
        return 0
    a = 1.0 - dx / s if dy >= 0.0 else 3.0 + dx / s  # 0 .. 4 counterclockwise from +x
    return min(int(a * (bins / 4.0)), bins - 1)


@njit(cache=True, nogil=True)
def nearest_by_bearing(points: np.ndarray, sx: float, sy: float, bins: int) -> np.ndarray:
    """Squared horizontal range of the nearest return in each of ``bins`` bearing sectors
    around the sensor (inf where a sector has none): nearer than that the sweep never looked."""
    near = np.full(bins, np.inf)
    for k in range(points.shape[0]):
        dx = points[k, 0] - sx
        dy = points[k, 1] - sy
        b = bearing_bin(dx, dy, bins)
        d2 = dx * dx + dy * dy
        if d2 < near[b]:
            near[b] = d2
    return near


@njit(cache=True, nogil=True)
def near_edge_shallow(points: np.ndarray, resid: np.ndarray, sx: float, sy: float, near: np.ndarray,
                      edge_m: float, max_range_m: float, lo_m: float, hi_m: float, ox: float, oy: float,
                      cell: float, nx: int, ny: int) -> np.ndarray:
    """Per cell, the returns within ``edge_m`` of their bearing's nearest return (``near``, from
    :func:`nearest_by_bearing`) where that is within ``max_range_m``, whose residual lies in
    ``(-hi_m, -lo_m)``."""
    out = np.zeros((nx, ny), dtype=np.int64)
    for k in range(points.shape[0]):
        r = resid[k]
        if not (-hi_m < r < -lo_m):
            continue
        dx = points[k, 0] - sx
        dy = points[k, 1] - sy
        first = np.sqrt(near[bearing_bin(dx, dy, near.shape[0])])
        if first > max_range_m or np.sqrt(dx * dx + dy * dy) - first > edge_m:
            continue
        i = int((points[k, 0] - ox) / cell)
        j = int((points[k, 1] - oy) / cell)
        if 0 <= i < nx and 0 <= j < ny:
            out[i, j] += 1
    return out


@njit(cache=True, nogil=True)
def _looked_at(x: float, y: float, sx: float, sy: float, near: np.ndarray) -> bool:
    """Whether (x, y) lies beyond the nearest return of its bearing sector (inside the sweep's
    ground footprint, so an empty cell there is hidden ground rather than ground never scanned)."""
    dx = x - sx
    dy = y - sy
    return bool(dx * dx + dy * dy >= near[bearing_bin(dx, dy, near.shape[0])])


@njit(cache=True, nogil=True)
def shadow_walk(seed: np.ndarray, count: np.ndarray, ox: float, oy: float, cell: float, sx: float,
                 sy: float, max_walk: float, near: np.ndarray) -> np.ndarray:
    """From every crater cell, walk toward the sensor across cells without points.

    From a low sensor the near part of a crater's inside hides behind its near rim: the cells
    between the first below-ground return and the last ground return before it are empty
    because the rim shadows them, and they are part of the crater. The walk stops where the
    sweep's footprint ends (``near``, :func:`nearest_by_bearing`): toward the sides a pitch
    sweep reaches the ground only far out, and the cells nearer than that are empty because no
    beam went there, not because a rim hid them.
    """
    nx, ny = seed.shape
    out = seed.copy()
    step = cell * 0.5
    walked = np.empty((int(max_walk / step) + 2, 2), dtype=np.int64)
    for i in range(nx):
        for j in range(ny):
            if not seed[i, j]:
                continue
            x = ox + (i + 0.5) * cell
            y = oy + (j + 0.5) * cell
            dx, dy = sx - x, sy - y
            d = np.sqrt(dx * dx + dy * dy)
            if d <= 0:
                continue
            dx /= d
            dy /= d
            t = step
            m = 0
            bounded = False
            while t < min(max_walk, d):
                qx = x + dx * t
                qy = y + dy * t
                qi = int((qx - ox) / cell)
                qj = int((qy - oy) / cell)
                if qi < 0 or qj < 0 or qi >= nx or qj >= ny:
                    break
                if count[qi, qj] > 0:
                    bounded = True
                    break
                if not _looked_at(qx, qy, sx, sy, near):
                    break
                walked[m, 0] = qi
                walked[m, 1] = qj
                m += 1
                t += step
            # A shadow ends at what casts it: only a stretch closed by a return (the near rim)
            # is hidden crater; one that runs out of the footprint or past max_walk is not.
            if bounded:
                for q in range(m):
                    out[walked[q, 0], walked[q, 1]] = True
    return out


def scan_lines(sweep: Sweep, ground_z_m: float) -> tuple[FloatArray, float, float]:
    """(sorted flat-ground ranges of the scans' front beams, heading x, heading y) of a sweep.

    A pitch sweep lays its scan lines across the line of sight; where the servo holds one pitch
    for several scans (the gimbal is commanded every 100 ms, a new offset comes every 25 ms) the
    distinct lines lie 15-20 cm apart at 2.5-4 m, and an empty stretch that long between two
    lines is no hidden ground.
    """
    fwd = sweep.rotations[:, :, 0]
    drop = sweep.positions_m[:, 2] - ground_z_m
    down = -fwd[:, 2]
    horiz = np.hypot(fwd[:, 0], fwd[:, 1])
    ok = (down > 1e-3) & (drop > 0)
    lines = np.sort(drop[ok] / down[ok] * horiz[ok])
    h = fwd[:, :2].sum(axis=0)
    n = float(np.hypot(h[0], h[1]))
    if lines.size < 2 or n <= 0:
        return np.zeros(0), 1.0, 0.0
    return lines, float(h[0] / n), float(h[1] / n)


@njit(cache=True, nogil=True)
def _line_spacing(lines: np.ndarray, hx: float, hy: float, dx: float, dy: float, d: float) -> float:
    """Flat-ground spacing of the scan lines at offset (dx, dy) (length ``d``) from the sensor:
    the front-beam spacing at the same along-heading range, stretched by 1 / cos(bearing) (a
    pitch sweep's beams at bearing ``a`` meet the ground at about ``range_front / cos a``)."""
    if lines.shape[0] < 2:
        return 0.0
    cos_a = (dx * hx + dy * hy) / d
    if cos_a <= 0.1:
        return np.inf  # beside or behind the sweep: no scan lines there
    front = d * cos_a
    j = np.searchsorted(lines, front)
    if j <= 0:
        return 0.0
    if j >= lines.shape[0]:
        return np.inf
    return float((lines[j] - lines[j - 1]) / cos_a)


@njit(cache=True, nogil=True)
def gap_shadow(count: np.ndarray, rockish: np.ndarray, ox: float, oy: float, cell: float, sx: float,
                sy: float, min_range: float, max_range: float, min_gap: float, max_gap: float,
                lines: np.ndarray, hx: float, hy: float) -> np.ndarray:
    """Empty cells inside a long gap of ground returns along the line of sight.

    With the sweep's scan lines a few cm apart on the ground, an empty stretch of 0.2-0.6 m
    between two returns on one line of sight means the ground there was hidden: behind the near
    rim of a crater, or behind an ordinary crest of the undulations (the two look alike from a
    0.35 m sensor). Gaps that start at a rock are its own shadow and are left out.
    """
    nx, ny = count.shape
    out = np.zeros((nx, ny), dtype=np.bool_)
    step = cell * 0.5
    for i in range(nx):
        for j in range(ny):
            if count[i, j] > 0:
                continue
            x = ox + (i + 0.5) * cell
            y = oy + (j + 0.5) * cell
            dx, dy = sx - x, sy - y
            d = np.sqrt(dx * dx + dy * dy)
            if d < min_range or d > max_range:
                continue
            # Longer than the scan lines' own spacing there by min_gap (``lines``: the sweep's
            # lines, :func:`scan_lines`; none for a bare cloud).
            spacing = _line_spacing(lines, hx, hy, -dx, -dy, d)
            if not np.isfinite(spacing):
                continue
            longest = max_gap + spacing
            dx /= d
            dy /= d
            near = -1.0
            t = step
            while t <= longest:
                qi = int((x + dx * t - ox) / cell)
                qj = int((y + dy * t - oy) / cell)
                if qi < 0 or qj < 0 or qi >= nx or qj >= ny:
                    break
                if count[qi, qj] > 0:
                    if not rockish[qi, qj]:
                        near = t
                    break
                t += step
            if near < 0:
                continue
            far = -1.0
            t = step
            while t <= longest - near:
                fi = int((x - dx * t - ox) / cell)
                fj = int((y - dy * t - oy) / cell)
                if fi < 0 or fj < 0 or fi >= nx or fj >= ny:
                    break
                if count[fi, fj] > 0:
                    far = t
                    break
                t += step
            if far > 0 and near + far >= min_gap + spacing:
                out[i, j] = True
    return out
