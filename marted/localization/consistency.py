"""Whole-scan consistency of a candidate transform: the grading of thesis 3.2 extended to every beam.

Under a candidate each return is on a wall (explained), short of the wall its beam meets (an
occluder, or a wall the map lacks: evidence against) or beyond it (the beam went through the
wall line, which needs an opening: a known one from the map, or one inferred from the beams
that cross there). Every anomaly costs the cheaper of one per return and a fixed cost plus one
per metre of its size, so a pillar or an entrance gap with the hall behind is cheap while a
wall displaced by a wrong candidate, seen as a long unmapped wall inside or a wide opening, is
not. A matched wall must explain its returns: a line of the scan laid on a wall that runs on
past the wall's corner is a longer wall than the map's, and all its returns count against.
Each wall seen adds support up to a cap, so a near hall wall filling many beams cannot
outweigh the walls far away. The evidence is that support minus the costs, in beams.
"""

from __future__ import annotations

import numpy as np

from marted.localization._jit import njit
from marted.localization.lines import COUNT, FIRST, LAST, X0_M, X1_M, Y0_M, Y1_M
from marted.localization.table import (
    C_COLUMNS,
    C_COV,
    C_SCORE,
    C_TX,
    C_TY,
    C_YAW,
    FAR,
    LEFT,
    RIGHT,
    SAME_POSE_M,
    SAME_POSE_RAD,
    START,
    wrap,
)
from marted.messages import FloatArray

# In beams: each wall's returns count up to _WALL_SUPPORT_BEAMS, every return on a wall
# _HIT_GAIN more. Each anomaly costs the cheaper of _SHORT_COST (or
# _BEYOND_COST) per return and _ANOMALY_COST plus _ANOMALY_COST_PER_M of its size: an object the
# map lacks (consecutive short returns less than _OBJECT_MERGE_M apart) or an opening (beams
# crossing one wall line less than _OPENING_MERGE_M apart). A pillar or an entrance is cheap; a
# wall displaced by a wrong candidate, seen as a long unmapped wall or a wide opening, is not.
_WALL_SUPPORT_BEAMS = 50.0
_HIT_GAIN = 0.05
_SHORT_COST = 1.0
_BEYOND_COST = 1.0
_ANOMALY_COST = 8.0
_ANOMALY_COST_PER_M = 30.0
_OBJECT_MERGE_M = 0.3
# A return on a wall line past a corner (beyond the arena) costs this much: the wall really goes on.
PAST_CORNER_COST = 1.0
_OPENING_MERGE_M = 0.5
# Columns of the consistency row.
(K_HIT, K_SHORT, K_BEYOND, K_KNOWN_OPEN, K_OPENINGS, K_OPENING_COST, K_OPENING_WIDTH_M, K_SHORT_COST,
 K_PAST_CORNER, K_OVERHANG, K_EVIDENCE) = range(11)
K_COLUMNS = 11


@njit
def overhang(px: FloatArray, py: FloatArray, lines: FloatArray, yaw: float, tx: float, ty: float, L: float,
             W: float, tol: float, min_points: int) -> float:
    """Returns on extracted lines that the candidate lays along a wall and that run on past its end.

    A wall of the map ends at its corners: a line of the scan lying on a wall's line with at
    least ``min_points`` of its returns (a line's worth) on that line beyond the corner is a longer wall than
    the candidate's, so the candidate cannot explain that line (it matched the wall at the wrong
    place along it) and every return of the line counts against it.
    """
    c = np.cos(yaw)
    s = np.sin(yaw)
    total = 0.0
    for k in range(lines.shape[0]):
        ax = c * lines[k, X0_M] - s * lines[k, Y0_M] + tx
        ay = s * lines[k, X0_M] + c * lines[k, Y0_M] + ty
        bx = c * lines[k, X1_M] - s * lines[k, Y1_M] + tx
        by = s * lines[k, X1_M] + c * lines[k, Y1_M] + ty
        if max(abs(ax), abs(bx)) < tol or max(abs(L - ax), abs(L - bx)) < tol:
            along_x, end = False, W  # on an end wall: runs along y
        elif max(abs(ay), abs(by)) < tol or max(abs(W - ay), abs(W - by)) < tol:
            along_x, end = True, L
        else:
            continue
        past = 0
        for i in range(int(lines[k, FIRST]), int(lines[k, LAST]) + 1):
            qx = c * px[i] - s * py[i] + tx
            qy = s * px[i] + c * py[i] + ty
            u, v = (qx, min(abs(qy), abs(W - qy))) if along_x else (qy, min(abs(qx), abs(L - qx)))
            if v < tol and (u < -tol or u > end + tol):
                past += 1
        if past >= min_points:
            total += lines[k, COUNT]
    return total


@njit
def consistency(px: FloatArray, py: FloatArray, yaw: float, tx: float, ty: float, L: float, W: float,
                tol: float, openings: FloatArray, lines: FloatArray, min_points: int) -> FloatArray:
    """Whole-scan evidence for one candidate; ``openings`` rows are (wall, from_m, to_m),
    ``lines`` the extracted line table of the scan (sensor frame, see :func:`overhang`).

    Every return is classified against the beam it came along: on a wall, short of the wall the
    beam meets, or beyond it. Beyond returns through a known opening are explained; the others
    are grouped per wall by where their beams cross the wall line, and each group is charged
    the cheaper of one cost per return and the cost of an opening that wide.
    """
    n = px.shape[0]
    c = np.cos(yaw)
    s = np.sin(yaw)
    out = np.zeros(K_COLUMNS)
    keys = np.empty(n)
    per_wall = np.zeros(4)
    nb = 0
    obj_n = 0
    obj_last = 0
    obj_x0 = obj_y0 = obj_x1 = obj_y1 = 0.0
    short_cost = 0.0
    past_corner = 0.0
    hit = 0.0
    short = 0.0
    known = 0.0
    for i in range(n):
        rx = c * px[i] - s * py[i]
        ry = s * px[i] + c * py[i]
        qx = rx + tx
        qy = ry + ty
        d = min(abs(qx), abs(L - qx), abs(qy), abs(W - qy))
        if d < tol and qx > -tol and qx < L + tol and qy > -tol and qy < W + tol:
            hit += 1.0
            if d == abs(qx):
                per_wall[START] += 1.0
            elif d == abs(L - qx):
                per_wall[FAR] += 1.0
            elif d == abs(qy):
                per_wall[RIGHT] += 1.0
            else:
                per_wall[LEFT] += 1.0
            continue
        if 0.0 < qx < L and 0.0 < qy < W:
            # Short: an occluder. Consecutive short returns close together are one object.
            short += 1.0
            if obj_n > 0 and i - obj_last <= 3 and (px[i] - obj_x1) ** 2 + (py[i] - obj_y1) ** 2 < _OBJECT_MERGE_M**2:
                obj_n += 1
            else:
                if obj_n > 0:
                    extent = np.sqrt((obj_x1 - obj_x0) ** 2 + (obj_y1 - obj_y0) ** 2)
                    short_cost += min(_SHORT_COST * obj_n, _ANOMALY_COST + _ANOMALY_COST_PER_M * extent)
                obj_n = 1
                obj_x0 = px[i]
                obj_y0 = py[i]
            obj_x1 = px[i]
            obj_y1 = py[i]
            obj_last = i
            continue
        # Beyond, on a wall line past the arena's corner: a wall the candidate has cut short
        # (the real one runs on to its corner further out). No opening explains it.
        if ((abs(qy) < tol or abs(W - qy) < tol) and (qx < -tol or qx > L + tol)) or \
                ((abs(qx) < tol or abs(L - qx) < tol) and (qy < -tol or qy > W + tol)):
            past_corner += 1.0
            continue
        # Beyond: where does the beam leave the rectangle? (sensor + t * (rx, ry), 0 < t < 1)
        t_x = np.inf
        wx = START
        if rx > 1e-12:
            t_x = (L - tx) / rx
            wx = FAR
        elif rx < -1e-12:
            t_x = -tx / rx
        t_y = np.inf
        wy = RIGHT
        if ry > 1e-12:
            t_y = (W - ty) / ry
            wy = LEFT
        elif ry < -1e-12:
            t_y = -ty / ry
        if t_x <= t_y:
            w = wx
            u = ty + t_x * ry
        else:
            w = wy
            u = tx + t_y * rx
        through = False
        for k in range(openings.shape[0]):
            if int(openings[k, 0]) == w and openings[k, 1] - tol <= u <= openings[k, 2] + tol:
                through = True
                break
        if through:
            known += 1.0
            continue
        keys[nb] = w * 1000.0 + u  # sorts by wall, then along it
        nb += 1
    if obj_n > 0:
        extent = np.sqrt((obj_x1 - obj_x0) ** 2 + (obj_y1 - obj_y0) ** 2)
        short_cost += min(_SHORT_COST * obj_n, _ANOMALY_COST + _ANOMALY_COST_PER_M * extent)
    cost = 0.0
    width_total = 0.0
    groups = 0
    if nb > 0:
        srt = np.sort(keys[:nb])
        first = srt[0]
        count = 1
        for j in range(1, nb + 1):
            if j < nb and srt[j] - srt[j - 1] < _OPENING_MERGE_M:
                count += 1
                continue
            width = srt[j - 1] - first
            cost += min(_BEYOND_COST * count, _ANOMALY_COST + _ANOMALY_COST_PER_M * width)
            width_total += width
            groups += 1
            if j < nb:
                first = srt[j]
                count = 1
    out[K_HIT] = hit
    out[K_SHORT] = short
    out[K_BEYOND] = nb
    out[K_KNOWN_OPEN] = known
    out[K_OPENINGS] = groups
    out[K_OPENING_COST] = cost
    out[K_OPENING_WIDTH_M] = width_total
    # A wall seen is confirmed by a few dozen returns; more of them (a near wall fills many beams)
    # add little, so a near hall wall taken for the arena's cannot outweigh walls far away.
    support = 0.0
    for w in range(4):
        support += min(per_wall[w], _WALL_SUPPORT_BEAMS)
    out[K_SHORT_COST] = short_cost
    out[K_PAST_CORNER] = past_corner
    out[K_OVERHANG] = overhang(px, py, lines, yaw, tx, ty, L, W, tol, min_points)
    out[K_EVIDENCE] = (support + _HIT_GAIN * hit - short_cost - cost - PAST_CORNER_COST * past_corner
                       - out[K_OVERHANG])
    return out



@njit
def screen(table: FloatArray, px: FloatArray, py: FloatArray, L: float, W: float, tol: float,
           openings: FloatArray, lines: FloatArray, min_points: int, corners: FloatArray,
           outside_m: float) -> tuple[FloatArray, FloatArray]:
    """The distinct refined candidates whose footprint fits in the arena, with their consistency.

    Rows of ``table`` (best score first) that repeat a better-scored pose (two proposals that
    met) are dropped; so are poses that put a footprint ``corners`` row (x_m, y_m, sensor frame)
    more than ``outside_m`` through a wall: the rover stands inside the arena. Returns the kept
    rows and their :func:`consistency` rows, most evidence first.
    """
    finite = np.ones(table.shape[0], np.bool_)
    for i in range(table.shape[0]):
        for j in range(C_COV):
            if not np.isfinite(table[i, j]):
                finite[i] = False
    rows = table[finite]
    rows = rows[np.argsort(-rows[:, C_SCORE], kind="mergesort")]
    n = rows.shape[0]
    keep = np.zeros(n, np.bool_)
    for i in range(n):
        keep[i] = True
        for q in range(i):
            if (keep[q] and np.hypot(rows[q, C_TX] - rows[i, C_TX], rows[q, C_TY] - rows[i, C_TY]) < SAME_POSE_M
                    and abs(wrap(rows[q, C_YAW] - rows[i, C_YAW])) < SAME_POSE_RAD):
                keep[i] = False
                break
    fits = np.zeros(n, np.bool_)
    for i in range(n):
        if not keep[i]:
            continue
        c = np.cos(rows[i, C_YAW])
        s = np.sin(rows[i, C_YAW])
        inside = True
        for k in range(corners.shape[0]):
            cx = rows[i, C_TX] + c * corners[k, 0] - s * corners[k, 1]
            cy = rows[i, C_TY] + s * corners[k, 0] + c * corners[k, 1]
            if not (-outside_m <= cx <= L + outside_m and -outside_m <= cy <= W + outside_m):
                inside = False
                break
        fits[i] = inside
    kept = rows[fits]
    stats = np.empty((kept.shape[0], K_COLUMNS))
    for i in range(kept.shape[0]):
        stats[i] = consistency(px, py, kept[i, C_YAW], kept[i, C_TX], kept[i, C_TY], L, W, tol, openings, lines,
                               min_points)
    order = np.argsort(-stats[:, K_EVIDENCE], kind="mergesort")
    out_rows = np.empty((kept.shape[0], C_COLUMNS))
    out_stats = np.empty((kept.shape[0], K_COLUMNS))
    for i in range(order.shape[0]):
        out_rows[i] = kept[order[i]]
        out_stats[i] = stats[order[i]]
    return out_rows, out_stats
