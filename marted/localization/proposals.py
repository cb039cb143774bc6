"""Candidate transforms of one scan against the arena walls (thesis 3.2, stages 1-2).

Yaw hypotheses come from the longest extracted lines, each matched to each wall direction.
Under a yaw every line lies along x or y, and the side of the sensor it lies on names its wall,
so its normal offset fixes one coordinate; pairing an x and a y proposal is matching their
extrapolated corner with the map's (the thesis' "all possible transforms"). The extreme returns
and the densest rows and columns of returns along each axis are proposed too: an end wall seen
in too few returns, or at grazing incidence in broken runs, forms no line yet lies on its wall.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from marted.localization._jit import njit
from marted.localization.lines import COUNT, LENGTH_M, NORMAL_RAD, OFFSET_M
from marted.localization.table import RIGHT, SAME_POSE_M, START, WALL_NORMAL_RAD, wrap
from marted.messages import FloatArray

YAW_LINES = 3  # longest lines, and lines of most returns, that propose yaw hypotheses
AXIS_LINES = 6  # longest lines per axis that propose a distinct coordinate
# Densest rows/columns of returns proposed per axis (histogram of the rotated returns).
PEAKS = 5
_PEAK_BIN_M = 0.02
_PEAK_BINS = 1200  # +-12 m
_PEAK_MIN_COUNT = 8
_PEAK_SEPARATION_M = 0.1
_TANGENT_SPAN_M = 0.6  # neighbours farther apart give a return no direction (and no vote)
_NO_VOTE = 1e9
_SAME_YAW_RAD = math.radians(2.0)
# Proposals per axis and yaw hypothesis: lines, the two extreme returns, the peaks.
PER_AXIS = AXIS_LINES + 2 + PEAKS


@njit
def _distinct(values: FloatArray, n: int, v: float) -> bool:
    nearest = np.inf
    for j in range(n):
        nearest = min(nearest, abs(values[j] - v))
    return nearest >= SAME_POSE_M


@njit
def _peaks(values: FloatArray, counts: npt.NDArray[np.int64], out: FloatArray) -> int:
    """Up to ``len(out)`` coordinates where most ``values`` pile up (bins of _PEAK_BIN_M, at least
    _PEAK_MIN_COUNT returns, peaks _PEAK_SEPARATION_M apart), strongest first; returns how many."""
    nb = counts.shape[0]
    half = 0.5 * nb * _PEAK_BIN_M
    counts[:] = 0
    b_lo = nb
    b_hi = -1
    for i in range(values.shape[0]):
        b = int((values[i] + half) / _PEAK_BIN_M)
        if 0 <= b < nb:
            counts[b] += 1
            b_lo = min(b_lo, b)
            b_hi = max(b_hi, b)
    sep = int(_PEAK_SEPARATION_M / _PEAK_BIN_M)
    k = 0
    while k < out.shape[0]:
        best = -1
        bc = _PEAK_MIN_COUNT - 1
        # Bins outside the occupied range sum to 0 and cannot be a peak.
        for b in range(max(1, b_lo - 1), min(nb - 1, b_hi + 2)):
            cb = counts[b - 1] + counts[b] + counts[b + 1]
            if cb > bc:
                bc = cb
                best = b
        if best < 0:
            break
        # The mean of the returns in the three bins, then clear the neighbourhood.
        total = 0.0
        m = 0
        lo = (best - 1) * _PEAK_BIN_M - half
        hi = (best + 2) * _PEAK_BIN_M - half
        for i in range(values.shape[0]):
            if lo <= values[i] < hi:
                total += values[i]
                m += 1
        out[k] = total / max(m, 1)
        k += 1
        for b in range(max(0, best - sep), min(nb, best + sep + 1)):
            counts[b] = 0
    return k


@njit
def propose(px: FloatArray, py: FloatArray, lines: FloatArray, L: float, W: float,
            angle_tol: float) -> tuple[FloatArray, int]:
    """Candidate rows (yaw, tx, ty, yaw hypothesis index) and the number of yaw hypotheses."""
    k = lines.shape[0]
    if k == 0 or px.shape[0] < 3:
        return np.empty((0, 4)), 0
    order = np.argsort(-lines[:, LENGTH_M])
    # 1. Yaw hypotheses: a long line matched to each of the four wall directions; and a line of
    # many returns (a near wall seen over a short stretch, when sparse returns of dust or of
    # grazing surfaces chain into long lines of few returns).
    by_count = np.argsort(-lines[:, COUNT])
    yaws = np.empty(8 * YAW_LINES)
    ny = 0
    for oi in range(2 * min(YAW_LINES, k)):
        alpha = lines[order[oi] if oi < min(YAW_LINES, k) else by_count[oi - min(YAW_LINES, k)], NORMAL_RAD]
        for w in range(4):
            yaw = wrap(WALL_NORMAL_RAD[w] - alpha)
            dup = False
            for j in range(ny):
                if abs(wrap(yaw - yaws[j])) < _SAME_YAW_RAD:
                    dup = True
                    break
            if not dup:
                yaws[ny] = yaw
                ny += 1
    # 2. Translations under each yaw: the wall each line can be fixes one coordinate. The extreme
    # returns are proposed too (an end wall seen only in a few returns, far away or at the edge
    # of the field of view, forms no line but still lies on its wall; the one line there may be a
    # pillar face), and so are the densest rows and columns of returns.
    per_axis = PER_AXIS
    cand = np.empty((ny * per_axis * per_axis, 4))  # yaw, tx, ty, yaw hypothesis
    n = px.shape[0]
    rxs = np.empty(n)
    rys = np.empty(n)
    counts = np.zeros(_PEAK_BINS, np.int64)
    peaks = np.empty(PEAKS)
    # Unit direction of the scan through each return (from its neighbours, when they are close).
    tan_x = np.full(n, np.nan)
    tan_y = np.full(n, np.nan)
    for i in range(1, n - 1):
        dx = px[i + 1] - px[i - 1]
        dy = py[i + 1] - py[i - 1]
        d2 = dx * dx + dy * dy
        if 0.0 < d2 < _TANGENT_SPAN_M**2:
            norm = np.sqrt(d2)
            tan_x[i] = dx / norm
            tan_y[i] = dy / norm
    nc = 0
    txs = np.empty(per_axis)
    tys = np.empty(per_axis)
    for yi in range(ny):
        yaw = yaws[yi]
        ntx = 0
        nty = 0
        for oi in range(k):
            li = order[oi]
            a = wrap(lines[li, NORMAL_RAD] + yaw)
            d = lines[li, OFFSET_M]
            for w in range(4):
                if abs(wrap(a - WALL_NORMAL_RAD[w])) < angle_tol:
                    # Pieces of one wall (or of a hall wall behind a gap) propose the same
                    # coordinate: only distinct proposals count, so a nearer wall is not crowded out.
                    if w < RIGHT and ntx < AXIS_LINES:
                        v = d if w == START else L - d
                        if _distinct(txs, ntx, v):
                            txs[ntx] = v
                            ntx += 1
                    elif w >= RIGHT and nty < AXIS_LINES:
                        v = d if w == RIGHT else W - d
                        if _distinct(tys, nty, v):
                            tys[nty] = v
                            nty += 1
        # Extreme returns and the densest rows and columns of returns along each axis: walls seen
        # at grazing incidence or in broken runs form no line, yet their returns share one
        # coordinate.
        c = np.cos(yaw)
        s = np.sin(yaw)
        rx_min = np.inf
        rx_max = -np.inf
        ry_min = np.inf
        ry_max = -np.inf
        for i in range(n):
            rx = c * px[i] - s * py[i]
            ry = s * px[i] + c * py[i]
            # A return votes for the coordinate across the wall its neighbours run along (the
            # direction rotated into the arena: within 30 deg of the other axis).
            rxs[i] = rx if abs(c * tan_x[i] - s * tan_y[i]) < 0.5 else _NO_VOTE
            rys[i] = ry if abs(s * tan_x[i] + c * tan_y[i]) < 0.5 else _NO_VOTE
            rx_min = min(rx_min, rx)
            rx_max = max(rx_max, rx)
            ry_min = min(ry_min, ry)
            ry_max = max(ry_max, ry)
        for v in (-rx_min, L - rx_max):
            if _distinct(txs, ntx, v):
                txs[ntx] = v
                ntx += 1
        for v in (-ry_min, W - ry_max):
            if _distinct(tys, nty, v):
                tys[nty] = v
                nty += 1
        npk = _peaks(rxs, counts, peaks)
        for j in range(npk):
            v = -peaks[j] if peaks[j] < 0.0 else L - peaks[j]
            if _distinct(txs, ntx, v):
                txs[ntx] = v
                ntx += 1
        npk = _peaks(rys, counts, peaks)
        for j in range(npk):
            v = -peaks[j] if peaks[j] < 0.0 else W - peaks[j]
            if _distinct(tys, nty, v):
                tys[nty] = v
                nty += 1
        for a in range(ntx):
            for b in range(nty):
                cand[nc, 0] = yaw
                cand[nc, 1] = txs[a]
                cand[nc, 2] = tys[b]
                cand[nc, 3] = yi
                nc += 1
    return cand[:nc], ny
