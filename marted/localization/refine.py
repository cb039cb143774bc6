"""Scoring and least-squares refinement of candidate transforms (thesis 3.2, stages 3-4).

The thesis grades every transform by how well the scan agrees with the walls. Here each return
within a gate of a wall counts, weighted by its range (about the scan length it stands for) and
also plainly: the weighted score undervalues a near wall, the count a far one, so the best few
of every yaw hypothesis by either ranking are refined. Refinement is Gauss-Newton on the signed
point-to-wall distances of the inliers with a shrinking gate and Huber weights, first on a
sample of the returns, then in full for the results near the best; the covariance is
``sigma^2 (J^T J)^-1`` of the plain least-squares sums of the final pass. A fit that reaches an
optimum already found stops there (candidates of one wall pairing meet at one pose).
"""

from __future__ import annotations

import numpy as np

from marted.localization._jit import njit
from marted.localization.table import (
    C_COLUMNS,
    C_COV,
    C_INLIERS,
    C_SCORE,
    C_TX,
    C_TY,
    C_XIN,
    C_XSPAN,
    C_YAW,
    C_YIN,
    C_YSPAN,
    FAR,
    LEFT,
    RIGHT,
    SAME_POSE_M,
    SAME_POSE_RAD,
    START,
    wrap,
)
from marted.messages import FloatArray

REFINE_PER_YAW = 8  # best coarse candidates refined per yaw hypothesis and ranking
_ITERATIONS = 8
_STAGE1_ITERATIONS = 4
# First-stage results below this fraction of the best are not fitted in full (nor reported);
# well below any useful viable_score_ratio, so every candidate that could be chosen is.
# The range-weighted score favours far structure (a hall wall seen through a gap), so the cut is
# loose: the whole-scan consistency, not the score, decides between the survivors.
_FULL_FRACTION = 0.5
# Coarse candidates scoring below this fraction of the best are not refined.
_REFINE_FRACTION = 0.25
_COARSE_POINTS = 192
_HUBER_M = 0.015  # 1.5 sigma of the range noise
# What a fit returns.
CONVERGED, UNCONVERGED, ABANDONED = 0, 1, 2


@njit
def _score(px: FloatArray, py: FloatArray, wt: FloatArray, yaw: float, tx: float, ty: float,
           L: float, W: float, tol: float, stride: int) -> tuple[float, float]:
    """Range-weighted sum and count of the (sampled) returns within ``tol`` of a wall."""
    c = np.cos(yaw)
    s = np.sin(yaw)
    total = 0.0
    count = 0.0
    for i in range(0, px.shape[0], stride):
        qx = c * px[i] - s * py[i] + tx
        qy = s * px[i] + c * py[i] + ty
        d = min(abs(qx), abs(L - qx), abs(qy), abs(W - qy))
        # Inside the rectangle the distance to the boundary is the nearest of the four walls;
        # outside, a point near the wall line but beyond the corner is no inlier.
        if d < tol and qx > -tol and qx < L + tol and qy > -tol and qy < W + tol:
            total += wt[i]
            count += 1.0
    return total, count


@njit
def _inv3(H: FloatArray, inv: FloatArray) -> float:
    """``inv`` = H^-1 by cofactors (inf where H is singular); returns det H."""
    a, b, c = H[0, 0], H[0, 1], H[0, 2]
    d, e, f = H[1, 0], H[1, 1], H[1, 2]
    g, h, k = H[2, 0], H[2, 1], H[2, 2]
    A = e * k - f * h
    B = -(d * k - f * g)
    C = d * h - e * g
    det = a * A + b * B + c * C
    if abs(det) < 1e-300:
        inv[:, :] = np.inf
        return float(det)
    inv[0, 0] = A / det
    inv[0, 1] = -(b * k - c * h) / det
    inv[0, 2] = (b * f - c * e) / det
    inv[1, 0] = B / det
    inv[1, 1] = (a * k - c * g) / det
    inv[1, 2] = -(a * f - c * d) / det
    inv[2, 0] = C / det
    inv[2, 1] = -(a * h - b * g) / det
    inv[2, 2] = (a * e - b * d) / det
    return float(det)


@njit
def _refine(px: FloatArray, py: FloatArray, wt: FloatArray, yaw: float, tx: float, ty: float,
            L: float, W: float, coarse_tol: float, fine_tol: float, stride: int, iterations: int,
            out: FloatArray, known: FloatArray, nk: int) -> int:
    """Gauss-Newton on the signed point-to-wall distances of the inliers; fills one table row.

    The gate shrinks from ``coarse_tol`` to ``fine_tol``; ``stride`` > 1 uses a sample of the
    returns (a cheap first stage that sorts out which candidates deserve the full fit). Each
    pass sums the Huber-weighted normal equations for the step and the plain ones for the
    covariance, so the pass that converges also gives the statistics. Once at the final gate,
    a pose within SAME_POSE of one of the first ``nk`` rows of ``known`` (converged optima: yaw,
    tx, ty) is that optimum again: the fit stops and returns ABANDONED (the row is not filled);
    otherwise CONVERGED or, out of iterations, UNCONVERGED.
    """
    converged = False
    n = px.shape[0]
    H = np.zeros((3, 3))
    inv = np.empty((3, 3))
    lo = np.empty(4)  # per wall: extent of its inliers along the wall
    hi = np.empty(4)
    for it in range(iterations + 1):
        tol = max(fine_tol, coarse_tol * 0.5**it)
        c = np.cos(yaw)
        s = np.sin(yaw)
        g0 = g1 = g2 = 0.0
        h00 = h01 = h02 = h11 = h12 = h22 = 0.0
        p00 = p01 = p02 = p11 = p12 = p22 = 0.0
        rss = 0.0
        count = 0
        score = 0.0
        x_in = 0
        y_in = 0
        lo[:] = np.inf
        hi[:] = -np.inf
        for i in range(0, n, stride):
            rx = c * px[i] - s * py[i]  # the return relative to the sensor, arena axes
            ry = s * px[i] + c * py[i]
            qx = rx + tx
            qy = ry + ty
            if qx < -tol or qx > L + tol or qy < -tol or qy > W + tol:
                continue
            # Signed distance to each wall line, positive inside; the nearest wall owns it.
            r = qx
            j0, j1, j2 = 1.0, 0.0, -ry
            w = START
            if abs(L - qx) < abs(r):
                r = L - qx
                j0, j1, j2 = -1.0, 0.0, ry
                w = FAR
            if abs(qy) < abs(r):
                r = qy
                j0, j1, j2 = 0.0, 1.0, rx
                w = RIGHT
            if abs(W - qy) < abs(r):
                r = W - qy
                j0, j1, j2 = 0.0, -1.0, -rx
                w = LEFT
            if abs(r) > tol:
                continue
            # Huber weights for the step; for the covariance's plain J^T J, what they took off.
            h = 1.0
            if abs(r) > _HUBER_M:
                h = _HUBER_M / abs(r)
                d = 1.0 - h
                p00 += d * j0 * j0
                p01 += d * j0 * j1
                p02 += d * j0 * j2
                p11 += d * j1 * j1
                p12 += d * j1 * j2
                p22 += d * j2 * j2
            g0 += h * j0 * r
            g1 += h * j1 * r
            g2 += h * j2 * r
            h00 += h * j0 * j0
            h01 += h * j0 * j1
            h02 += h * j0 * j2
            h11 += h * j1 * j1
            h12 += h * j1 * j2
            h22 += h * j2 * j2
            rss += r * r
            count += 1
            score += wt[i]
            # Support per axis: returns of a side wall right at a corner also fall within the
            # gate of the end wall, so returns near the wall ends do not count.
            along = qy if w < RIGHT else qx
            end = W if w < RIGHT else L
            if 2.0 * fine_tol < along < end - 2.0 * fine_tol:
                lo[w] = min(lo[w], along)
                hi[w] = max(hi[w], along)
                if w < RIGHT:  # the start and far walls fix x
                    x_in += 1
                else:
                    y_in += 1
        H[0, 0], H[0, 1], H[0, 2] = h00, h01, h02
        H[1, 0], H[1, 1], H[1, 2] = h01, h11, h12
        H[2, 0], H[2, 1], H[2, 2] = h02, h12, h22
        det = _inv3(H, inv)
        if it == iterations or not np.isfinite(det) or abs(det) < 1e-300:
            break
        # The Gauss-Newton step -H^-1 g, written out (a 3x3 product through BLAS costs more than
        # the pass over the returns).
        s0 = -(inv[0, 0] * g0 + inv[0, 1] * g1 + inv[0, 2] * g2)
        s1 = -(inv[1, 0] * g0 + inv[1, 1] * g1 + inv[1, 2] * g2)
        s2 = -(inv[2, 0] * g0 + inv[2, 1] * g1 + inv[2, 2] * g2)
        tx += s0
        ty += s1
        yaw += s2
        if tol <= fine_tol:
            if abs(s0) + abs(s1) < 1e-4 and abs(s2) < 1e-5:
                converged = True
                break  # this pass's statistics stand (the step moved < 0.1 mm)
            for q in range(nk):
                if (abs(wrap(yaw - known[q, 0])) < SAME_POSE_RAD and abs(tx - known[q, 1]) < SAME_POSE_M
                        and abs(ty - known[q, 2]) < SAME_POSE_M):
                    return ABANDONED
    out[C_YAW] = wrap(yaw)
    out[C_TX] = tx
    out[C_TY] = ty
    out[C_SCORE] = score
    out[C_INLIERS] = count
    out[C_XIN] = x_in
    out[C_YIN] = y_in
    # Only a stretch of an end wall itself fixes the coordinate across it.
    out[C_XSPAN] = max(hi[START] - lo[START], hi[FAR] - lo[FAR], 0.0)
    out[C_YSPAN] = max(hi[RIGHT] - lo[RIGHT], hi[LEFT] - lo[LEFT], 0.0)
    sigma2 = rss / (count - 3) if count > 3 else np.inf
    H[0, 0] += p00
    H[0, 1] += p01
    H[0, 2] += p02
    H[1, 0] += p01
    H[1, 1] += p11
    H[1, 2] += p12
    H[2, 0] += p02
    H[2, 1] += p12
    H[2, 2] += p22
    _inv3(H, inv)
    for a in range(3):
        for b in range(3):
            out[C_COV + 3 * a + b] = sigma2 * inv[a, b]
    return CONVERGED if converged else UNCONVERGED


@njit
def refine_candidates(px: FloatArray, py: FloatArray, wt: FloatArray, cand: FloatArray, ny: int, L: float,
                      W: float, coarse_tol: float, fine_tol: float, seeds: FloatArray) -> FloatArray:
    """Refined candidate transforms, one table row each (columns: marted.localization.table).

    ``cand`` rows are (yaw, tx, ty, yaw hypothesis index) of ``ny`` hypotheses; ``seeds`` rows
    (yaw, tx, ty) are refined whatever their score (a prior's pose: its candidate is always
    among them, even when the walls near it propose nothing).
    """
    nc = cand.shape[0]
    if nc == 0:
        return np.empty((0, C_COLUMNS))
    # 3. Coarse scores; 4. refine the best few. Two rankings: by the range-weighted score and by
    # the count of returns explained (the first undervalues a near wall, the second a far one).
    stride = max(1, px.shape[0] // _COARSE_POINTS)  # ranking needs only a sample of the returns
    coarse = np.empty((2, nc))
    for i in range(nc):
        coarse[0, i], coarse[1, i] = _score(px, py, wt, cand[i, 0], cand[i, 1], cand[i, 2], L, W, coarse_tol,
                                            stride)
    # Refine the best few distinct candidates of each yaw hypothesis in each ranking (lines of one
    # wall propose the same transform), so the candidates of one yaw are not crowded out by
    # those of the others.
    ns = seeds.shape[0]
    out = np.empty((min(2 * REFINE_PER_YAW * ny, nc) + ns, C_COLUMNS))
    refined = np.empty((out.shape[0], 3))
    optima = np.empty((out.shape[0], 3))  # (yaw, tx, ty) of the first-stage fits that converged
    nr = 0
    no = 0
    for j in range(ns):
        if _refine(px, py, wt, seeds[j, 0], seeds[j, 1], seeds[j, 2], L, W, coarse_tol, fine_tol, stride,
                   _STAGE1_ITERATIONS, out[nr], optima, 0) == CONVERGED:
            optima[no, 0], optima[no, 1], optima[no, 2] = out[nr, C_YAW], out[nr, C_TX], out[nr, C_TY]
            no += 1
        refined[nr, 0], refined[nr, 1], refined[nr, 2] = seeds[j, 0], seeds[j, 1], seeds[j, 2]
        nr += 1
    for rank in range(2):
        best = np.argsort(-coarse[rank])
        top = coarse[rank, best[0]]
        per_yaw = np.zeros(ny, np.int64)
        for j in range(nc):
            i = best[j]
            if nr == out.shape[0] or coarse[rank, i] < _REFINE_FRACTION * top:
                break
            if per_yaw[int(cand[i, 3])] == REFINE_PER_YAW:
                continue
            dup = False
            for q in range(nr):
                if (abs(wrap(cand[i, 0] - refined[q, 0])) < SAME_POSE_RAD
                        and abs(cand[i, 1] - refined[q, 1]) < SAME_POSE_M
                        and abs(cand[i, 2] - refined[q, 2]) < SAME_POSE_M):
                    dup = True
                    break
            if dup:
                continue
            # Counted against the yaw's budget even when it meets an optimum already found: that
            # start, refined in full before, ended there too.
            per_yaw[int(cand[i, 3])] += 1
            for q in range(no):
                if (abs(wrap(cand[i, 0] - optima[q, 0])) < SAME_POSE_RAD and abs(cand[i, 1] - optima[q, 1])
                        < SAME_POSE_M and abs(cand[i, 2] - optima[q, 2]) < SAME_POSE_M):
                    dup = True
                    break
            if dup:
                continue
            status = _refine(px, py, wt, cand[i, 0], cand[i, 1], cand[i, 2], L, W, coarse_tol, fine_tol, stride,
                             _STAGE1_ITERATIONS, out[nr], optima, no)
            if status == ABANDONED:
                continue
            if status == CONVERGED:
                optima[no, 0], optima[no, 1], optima[no, 2] = out[nr, C_YAW], out[nr, C_TX], out[nr, C_TY]
                no += 1
            refined[nr, 0], refined[nr, 1], refined[nr, 2] = cand[i, 0], cand[i, 1], cand[i, 2]
            nr += 1
    # Full fit over every return for the distinct first-stage results that score near the best.
    order1 = np.argsort(-out[:nr, C_SCORE])
    final = np.empty((nr, C_COLUMNS))
    nf = 0
    top_score = out[order1[0], C_SCORE]
    top_inliers = out[:nr, C_INLIERS].max()
    for j in range(nr):
        row = out[order1[j]]
        if row[C_SCORE] < _FULL_FRACTION * top_score and row[C_INLIERS] < _FULL_FRACTION * top_inliers:
            continue
        dup = False
        for q in range(nf):
            if (abs(wrap(row[C_YAW] - final[q, C_YAW])) < SAME_POSE_RAD
                    and abs(row[C_TX] - final[q, C_TX]) < SAME_POSE_M
                    and abs(row[C_TY] - final[q, C_TY]) < SAME_POSE_M):
                dup = True
                break
        if dup:
            continue
        _refine(px, py, wt, row[C_YAW], row[C_TX], row[C_TY], L, W, fine_tol, fine_tol, 1, _ITERATIONS,
                final[nf], optima, 0)
        nf += 1
    return final[:nf]

