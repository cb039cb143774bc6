"""Line extraction from one ordered 2D scan (thesis 3.2): split-and-merge with a TLS refit.

The UTM-30LX returns its steps in angle order, so the scan is treated as one polyline: a run of
consecutive valid returns is split recursively at the point farthest from the chord between
its end points while that distance exceeds a threshold (the pivot goes to both halves);
neighbouring pieces that are collinear are merged again, and every piece is refitted by total
least squares. Invalid returns (error codes, NaN, out of range) and occluding edges break runs.

Everything here is pure and allocation-light; the loops run under numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.config import LocalizationConfig
from marted.localization._jit import njit
from marted.messages import FloatArray

IntArray = npt.NDArray[np.int64]

# Columns of the internal line table (one row a line, sensor frame).
NORMAL_RAD, OFFSET_M, LENGTH_M, RMS_M, COUNT, FIRST, LAST, X0_M, Y0_M, X1_M, Y1_M = range(11)
LINE_COLUMNS = 11

# Allowance for consecutive returns on one surface seen at grazing incidence: their spacing is
# r * dtheta / cos(incidence); a factor of 10 keeps surfaces up to about 84 deg of incidence.
_GRAZING_FACTOR = 10.0
# A merged piece may hold a few returns beyond the split threshold (a dust return on a wall).
_MERGE_OUTLIER_FRACTION = 0.05


@dataclass(frozen=True, slots=True)
class ScanPoints:
    """The valid returns of a scan in the sensor frame, in scan order."""

    x_m: FloatArray
    y_m: FloatArray
    range_m: FloatArray
    run_start: npt.NDArray[np.bool_]  # True where a return starts a new run (gap or edge)


@dataclass(frozen=True, slots=True)
class Line:
    """One extracted line in the sensor frame, in normal form ``n . p = offset_m``.

    ``normal_rad`` is the direction of the unit normal ``n`` pointing from the sensor toward the
    line, so ``offset_m >= 0``. End points are the extreme returns projected onto the line.
    """

    normal_rad: float
    offset_m: float
    length_m: float
    rms_m: float
    count: int
    first: int  # index of the first return (into ScanPoints)
    last: int
    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float


@njit
def compact_points(angles_rad: FloatArray, ranges_m: FloatArray, min_range_m: float, max_range_m: float,
                   break_distance_m: float) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Valid returns as points; a run starts after an invalid return or at an occluding edge."""
    n = ranges_m.shape[0]
    px = np.empty(n)
    py = np.empty(n)
    rr = np.empty(n)
    start = np.zeros(n, np.bool_)
    m = 0
    prev_valid = False
    for i in range(n):
        r = ranges_m[i]
        # NaN fails both comparisons: invalid returns are skipped and break the run.
        if not (r >= min_range_m and r <= max_range_m):
            prev_valid = False
            continue
        a = angles_rad[i]
        x = r * np.cos(a)
        y = r * np.sin(a)
        if not prev_valid:
            start[m] = True
        else:
            lim = break_distance_m + _GRAZING_FACTOR * r * abs(a - angles_rad[i - 1])
            dx = x - px[m - 1]
            dy = y - py[m - 1]
            if dx * dx + dy * dy > lim * lim:
                start[m] = True
        px[m] = x
        py[m] = y
        rr[m] = r
        m += 1
        prev_valid = True
    return px[:m], py[:m], rr[:m], start[:m]


@njit
def _split(px: FloatArray, py: FloatArray, start: npt.NDArray[np.bool_], thr: float) -> tuple[IntArray, IntArray]:
    """Recursive split (thesis 3.2), run with an explicit stack; pieces come out in scan order."""
    m = px.shape[0]
    seg_s = np.empty(m + 1, np.int64)
    seg_e = np.empty(m + 1, np.int64)
    stack_s = np.empty(2 * m + 2, np.int64)
    stack_e = np.empty(2 * m + 2, np.int64)
    k = 0
    i = 0
    while i < m:
        j = i
        while j + 1 < m and not start[j + 1]:
            j += 1
        top = 1
        stack_s[0] = i
        stack_e[0] = j
        while top > 0:
            top -= 1
            s = stack_s[top]
            e = stack_e[top]
            if e - s >= 2:
                dx = px[e] - px[s]
                dy = py[e] - py[s]
                chord = np.sqrt(dx * dx + dy * dy)
                best = -1.0
                bi = -1
                for t in range(s + 1, e):
                    if chord > 1e-9:
                        d = abs((px[t] - px[s]) * dy - (py[t] - py[s]) * dx) / chord
                    else:
                        d = np.sqrt((px[t] - px[s]) ** 2 + (py[t] - py[s]) ** 2)
                    if d > best:
                        best = d
                        bi = t
                if best > thr:
                    # The pivot belongs to both halves; push the right half first so the left
                    # one is handled (and emitted) first.
                    stack_s[top] = bi
                    stack_e[top] = e
                    top += 1
                    stack_s[top] = s
                    stack_e[top] = bi
                    top += 1
                    continue
            seg_s[k] = s
            seg_e[k] = e
            k += 1
        i = j + 1
    return seg_s[:k], seg_e[:k]


@njit
def _tls(cs: FloatArray, s: int, e: int) -> tuple[float, float, float, float, float]:
    """Total-least-squares line over points s..e from prefix sums: (nx, ny, d, rss, n).

    The line direction is the principal axis of the scatter matrix; the smallest eigenvalue
    is the sum of squared perpendicular residuals.
    """
    n = e - s + 1
    sx = cs[e + 1, 0] - cs[s, 0]
    sy = cs[e + 1, 1] - cs[s, 1]
    sxx = cs[e + 1, 2] - cs[s, 2]
    sxy = cs[e + 1, 3] - cs[s, 3]
    syy = cs[e + 1, 4] - cs[s, 4]
    mx = sx / n
    my = sy / n
    cxx = sxx - n * mx * mx
    cxy = sxy - n * mx * my
    cyy = syy - n * my * my
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    nx = -np.sin(theta)
    ny = np.cos(theta)
    d = nx * mx + ny * my
    if d < 0.0:
        nx = -nx
        ny = -ny
        d = -d
    half = 0.5 * (cxx + cyy)
    rss = half - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
    return nx, ny, d, max(rss, 0.0), float(n)


@njit
def _mergeable(px: FloatArray, py: FloatArray, cs: FloatArray, s: int, e: int, thr: float) -> bool:
    nx, ny, d, rss, n = _tls(cs, s, e)
    if np.sqrt(rss / n) > 0.5 * thr:
        return False
    outliers = 0
    for t in range(s, e + 1):
        if abs(nx * px[t] + ny * py[t] - d) > thr:
            outliers += 1
    return outliers <= _MERGE_OUTLIER_FRACTION * n


@njit
def extract_line_table(px: FloatArray, py: FloatArray, start: npt.NDArray[np.bool_], thr: float,
                       min_points: int) -> FloatArray:
    """Split, merge collinear neighbours, refit by TLS, keep lines with enough points."""
    m = px.shape[0]
    out = np.empty((0, LINE_COLUMNS))
    if m < 2:
        return out
    seg_s, seg_e = _split(px, py, start, thr)
    cs = np.zeros((m + 1, 5))
    for t in range(m):
        x = px[t]
        y = py[t]
        cs[t + 1, 0] = cs[t, 0] + x
        cs[t + 1, 1] = cs[t, 1] + y
        cs[t + 1, 2] = cs[t, 2] + x * x
        cs[t + 1, 3] = cs[t, 3] + x * y
        cs[t + 1, 4] = cs[t, 4] + y * y
    k = seg_s.shape[0]
    merged_s = np.empty(k, np.int64)
    merged_e = np.empty(k, np.int64)
    q = 0
    cur_s = seg_s[0]
    cur_e = seg_e[0]
    for i in range(1, k):
        if _mergeable(px, py, cs, cur_s, seg_e[i], thr):
            cur_e = seg_e[i]
        else:
            merged_s[q] = cur_s
            merged_e[q] = cur_e
            q += 1
            cur_s = seg_s[i]
            cur_e = seg_e[i]
    merged_s[q] = cur_s
    merged_e[q] = cur_e
    q += 1
    out = np.empty((q, LINE_COLUMNS))
    c = 0
    for i in range(q):
        s = merged_s[i]
        e = merged_e[i]
        if e - s + 1 < min_points:
            continue
        nx, ny, d, rss, n = _tls(cs, s, e)
        # End points: the extreme returns projected onto the fitted line.
        tx = -ny
        ty = nx
        u0 = tx * px[s] + ty * py[s]
        u1 = tx * px[e] + ty * py[e]
        out[c, NORMAL_RAD] = np.arctan2(ny, nx)
        out[c, OFFSET_M] = d
        out[c, LENGTH_M] = abs(u1 - u0)
        out[c, RMS_M] = np.sqrt(rss / n)
        out[c, COUNT] = n
        out[c, FIRST] = s
        out[c, LAST] = e
        out[c, X0_M] = d * nx + u0 * tx
        out[c, Y0_M] = d * ny + u0 * ty
        out[c, X1_M] = d * nx + u1 * tx
        out[c, Y1_M] = d * ny + u1 * ty
        c += 1
    return out[:c]


def scan_points(angles_rad: FloatArray, ranges_m: FloatArray, cfg: LocalizationConfig) -> ScanPoints:
    """The valid returns of an ordered scan as sensor-frame points with run breaks."""
    px, py, rr, start = compact_points(np.ascontiguousarray(angles_rad, dtype=np.float64),
                                       np.ascontiguousarray(ranges_m, dtype=np.float64),
                                       cfg.min_range_m, cfg.max_range_m, cfg.break_distance_m)
    return ScanPoints(px, py, rr, start)


def extract_lines(points: ScanPoints, cfg: LocalizationConfig) -> tuple[Line, ...]:
    """Lines of a scan (sensor frame), in scan order."""
    table = extract_line_table(points.x_m, points.y_m, points.run_start, cfg.split_threshold_m,
                               cfg.min_segment_points)
    return tuple(
        Line(float(r[NORMAL_RAD]), float(r[OFFSET_M]), float(r[LENGTH_M]), float(r[RMS_M]), int(r[COUNT]),
             int(r[FIRST]), int(r[LAST]), float(r[X0_M]), float(r[Y0_M]), float(r[X1_M]), float(r[Y1_M]))
        for r in table
    )
