"""Robust ground height surface for the default detector (thesis chapter 4, ground removal).

The thesis fits a RANSAC plane per overlapping 1 m tile (section 4.2); a tilted tile plane loses
an 85 mm rock and a tile edge through a crater tilts its plane (section 4.3). The default
detector instead needs a ground that neither a rock nor a crater pulls toward itself and that
follows the undulations, with no tile edges: :func:`surface_from_blocks` takes one robust height
per block (median of the flat cells in it), rejects the blocks that stand out from the median of
their neighbourhood (rocks, crater floors), and fits a weighted local quadric to the rest,
centred on every block. The result is smooth across the whole area.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import ndimage

from marted.messages import FloatArray


@njit(cache=True, nogil=True)
def _window_median(values: np.ndarray, valid: np.ndarray, need: np.ndarray, radius: int,
                   min_count: int) -> np.ndarray:
    """Median of the valid blocks in a (2r+1)^2 window. Wide windows are sampled every other
    block (with the centre row and column always in): the median only has to flag obstacle
    blocks, a 3 cm test, and a quarter of the blocks spanning the same area does that."""
    nx, ny = values.shape
    out = np.full((nx, ny), np.nan)
    step = 2 if radius >= 3 else 1
    buf = np.empty((2 * radius + 1) ** 2)
    for i in range(nx):
        for j in range(ny):
            if not need[i, j]:
                continue
            m = 0
            for da in range(-radius, radius + 1):
                if da % step != 0:
                    continue
                a = i + da
                if a < 0 or a >= nx:
                    continue
                for db in range(-radius, radius + 1):
                    if db % step != 0:
                        continue
                    b = j + db
                    if b >= 0 and b < ny and valid[a, b]:
                        buf[m] = values[a, b]
                        m += 1
            if m >= min_count:
                out[i, j] = np.median(buf[:m])
    return out


@njit(cache=True, nogil=True)
def _solve_first(N: np.ndarray, rhs: np.ndarray, n: int) -> float:
    """First unknown of the n x n system N x = rhs (Gaussian elimination with partial pivoting,
    in place; no allocation, which for thousands of 6 x 6 systems is most of the cost)."""
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(N[r, c]) > abs(N[p, c]):
                p = r
        if N[p, c] == 0.0:
            return np.nan
        if p != c:
            for q in range(n):
                N[c, q], N[p, q] = N[p, q], N[c, q]
            rhs[c], rhs[p] = rhs[p], rhs[c]
        for r in range(c + 1, n):
            f = N[r, c] / N[c, c]
            for q in range(c, n):
                N[r, q] -= f * N[c, q]
            rhs[r] -= f * rhs[c]
    x = np.zeros(n)
    for r in range(n - 1, -1, -1):
        acc = rhs[r]
        for q in range(r + 1, n):
            acc -= N[r, q] * x[q]
        x[r] = acc / N[r, r]
    return float(x[0])


@njit(cache=True, nogil=True)
def _local_quadric(values: np.ndarray, inlier: np.ndarray, g0: np.ndarray, need: np.ndarray, radius: int,
                   sigma: float) -> np.ndarray:
    """Weighted least-squares quadric z = c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2 at each
    needed block; c0 is the ground there."""
    nx, ny = values.shape
    out = g0.copy()
    side = 2 * radius + 1
    # The window's weights and monomials are the same for every block: tabulate them once.
    wA = np.empty((side, side, 6))
    w = np.empty((side, side))
    for a in range(side):
        for b in range(side):
            u = float(a - radius)
            v = float(b - radius)
            w[a, b] = np.exp(-(u * u + v * v) / (2.0 * sigma * sigma))
            wA[a, b, 0] = 1.0
            wA[a, b, 1] = u
            wA[a, b, 2] = v
            wA[a, b, 3] = u * u
            wA[a, b, 4] = u * v
            wA[a, b, 5] = v * v
    N = np.empty((6, 6))
    rhs = np.empty(6)
    # With every block of a full window an inlier the fit is a fixed linear filter: c0 is the
    # first row of N^-1 applied to the weighted monomials. Tabulate that kernel.
    N[:] = 0.0
    for a in range(side):
        for b in range(side):
            for r in range(6):
                for q in range(6):
                    N[r, q] += w[a, b] * wA[a, b, r] * wA[a, b, q]
    ridge = 1e-2 * N[0, 0]
    kernel = np.zeros((side, side))
    for k in range(6):
        M = N.copy()
        for r in range(3, 6):
            M[r, r] += ridge
        e = np.zeros(6)
        e[k] = 1.0
        inv0k = _solve_first(M, e, 6)  # (M^-1)[0, k]: M is symmetric
        for a in range(side):
            for b in range(side):
                kernel[a, b] += inv0k * w[a, b] * wA[a, b, k]
    for i in range(nx):
        for j in range(ny):
            if not need[i, j] or np.isnan(g0[i, j]):
                continue
            full = i - radius >= 0 and j - radius >= 0 and i + radius < nx and j + radius < ny
            if full:
                for a in range(i - radius, i + radius + 1):
                    for b in range(j - radius, j + radius + 1):
                        if not inlier[a, b]:
                            full = False
                            break
                    if not full:
                        break
            if full:
                acc = 0.0
                for a in range(side):
                    for b in range(side):
                        acc += kernel[a, b] * values[i - radius + a, j - radius + b]
                out[i, j] = acc
                continue
            N[:] = 0.0
            rhs[:] = 0.0
            cnt = 0
            for a in range(max(0, i - radius), min(nx, i + radius + 1)):
                for b in range(max(0, j - radius), min(ny, j + radius + 1)):
                    if not inlier[a, b]:
                        continue
                    ka = a - i + radius
                    kb = b - j + radius
                    wk = w[ka, kb]
                    z = values[a, b]
                    for r in range(6):
                        ar = wk * wA[ka, kb, r]
                        rhs[r] += ar * z
                        for q in range(r, 6):
                            N[r, q] += ar * wA[ka, kb, q]
                    cnt += 1
            for r in range(6):
                for q in range(r):
                    N[r, q] = N[q, r]
            if cnt >= 12:
                # A little ridge keeps lopsided neighbourhoods (an edge of the data) from
                # extrapolating the curvature terms wildly.
                n00 = N[0, 0]
                for r in range(3, 6):
                    N[r, r] += 1e-2 * n00
                c0 = _solve_first(N, rhs, 6)
            elif cnt >= 3:
                # Too few blocks for curvature: a weighted plane.
                n00 = N[0, 0]
                for r in range(3):
                    N[r, r] += 1e-6 * n00
                c0 = _solve_first(N, rhs, 3)
            else:
                continue
            if np.isfinite(c0):
                out[i, j] = c0
    return out


@njit(cache=True, nogil=True)
def _fill_nearest(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid blocks with the mean of valid 8-neighbours, growing outward until full."""
    nx, ny = values.shape
    out = values.copy()
    ok = valid.copy()
    any_ok = False
    for i in range(nx):
        for j in range(ny):
            if ok[i, j]:
                any_ok = True
    if not any_ok:
        return out
    changed = True
    while changed:
        changed = False
        new_ok = ok.copy()
        for i in range(nx):
            for j in range(ny):
                if ok[i, j]:
                    continue
                s = 0.0
                m = 0
                for a in range(max(0, i - 1), min(nx, i + 2)):
                    for b in range(max(0, j - 1), min(ny, j + 2)):
                        if ok[a, b]:
                            s += out[a, b]
                            m += 1
                if m > 0:
                    out[i, j] = s / m
                    new_ok[i, j] = True
                    changed = True
        ok = new_ok
    return out


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Square dilation by ``r`` cells (as ``binary_dilation`` with a square, but separable)."""
    return np.asarray(ndimage.maximum_filter(mask, size=2 * r + 1, mode="constant", cval=0))


def surface_from_blocks(block_z_m: FloatArray, block_valid: np.ndarray, window_blocks: int,
                        inlier_m: float, expected_z_m: float, tolerance_m: float,
                        needed: np.ndarray | None = None, low_reject_m: float = 0.0) -> tuple[FloatArray, int]:
    """Smooth ground height at every block centre, and how many blocks support it.

    1. median of the valid block heights in a (2r+1)^2 window: robust while obstacles cover
       less than half of it;
    2. blocks further than ``inlier_m`` from their own window median are obstacles, not ground;
    3. a Gaussian-weighted local quadric through the remaining blocks follows the undulations
       (a plane or a mean flattens every crest by a good part of its amplitude); with
       ``low_reject_m`` it is fitted again without the blocks that far below it;
    4. blocks whose ground is not within ``tolerance_m`` of the expected level, or that saw no
       ground, take the ground of their neighbours.

    ``needed`` (default: every block) says where the quadric must be fitted; elsewhere the
    window median stands (the detector needs the ground only where it has points).
    """
    r = max(1, int(window_blocks))
    need = np.ones(block_z_m.shape, dtype=np.bool_) if needed is None else needed
    # The quadric at a needed block reads the inlier flags of its whole window.
    wide = need if needed is None else _dilate(need, r)
    g0 = _window_median(block_z_m, block_valid, wide, r, 3)
    inlier = block_valid & np.isfinite(g0) & (np.abs(block_z_m - np.nan_to_num(g0)) < inlier_m)
    g = _local_quadric(block_z_m, inlier, g0, need, r, max(1.0, r / 1.5))
    if low_reject_m > 0.0:
        # Blocks below the first surface by more than ``low_reject_m`` are crater floors or far
        # walls: a crater only lowers the returns, so the refit leaves them out.
        low = inlier & (block_z_m < np.nan_to_num(g, nan=np.inf) - low_reject_m)
        if low.any():
            # Only blocks whose window holds a rejected block change: refit those alone.
            redo = need & _dilate(low, r)
            g = np.where(redo, _local_quadric(block_z_m, inlier & ~low, g0, redo, r, max(1.0, r / 1.5)), g)
    support = np.isfinite(g) & (np.abs(g - expected_z_m) < tolerance_m)
    n_support = int(support.sum())
    if n_support == 0:
        return np.full_like(block_z_m, np.nan), 0
    return _fill_nearest(np.where(support, g, 0.0), support), n_support
