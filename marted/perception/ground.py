"""Ground estimation: the thesis' RANSAC plane per overlapping tile, and a robust height surface.

Thesis (section 4.2): the downsampled cloud is cut into overlapping 1 m tiles and RANSAC [30]
finds the best plane of each; its inliers are ground and are removed. Tiles overlap by half
(stride ``tile_m / 2``), so every point lies in four tiles. Random draws come from a seeded
generator so the same cloud gives the same planes.

The default detector needs a ground that neither a rock nor a crater pulls toward itself and
that follows the undulations, with no tile edges: :func:`surface_from_blocks` takes one robust
height per block (median of the flat cells in it), rejects the blocks that stand out from the
median of their neighbourhood (rocks, crater floors), and fits a weighted local quadric to the
rest, centred on every block. The result is smooth across the whole area.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

from marted.messages import FloatArray


@dataclass(frozen=True, slots=True)
class TilePlanes:
    """RANSAC planes of the tiles: tile (i, j) covers x in [x0 + i*stride, x0 + i*stride + tile)."""

    x0_m: float
    y0_m: float
    stride_m: float
    tile_m: float
    planes: FloatArray  # nx x ny x 4: (a, b, c, d) with a x + b y + c z + d = 0, c > 0, unit normal
    valid: np.ndarray  # nx x ny bool

    def signed_distance(self, points_m: FloatArray, tile: tuple[int, int]) -> FloatArray:
        a, b, c, d = self.planes[tile[0], tile[1]]
        return np.asarray(points_m @ np.array([a, b, c]) + d)

    def nearest_tile(self, x_m: float, y_m: float) -> tuple[int, int] | None:
        """The valid tile whose centre is nearest (x, y), or None when no tile has a plane."""
        nx, ny = self.valid.shape
        cx = self.x0_m + np.arange(nx) * self.stride_m + self.tile_m / 2
        cy = self.y0_m + np.arange(ny) * self.stride_m + self.tile_m / 2
        d2 = (cx[:, None] - x_m) ** 2 + (cy[None, :] - y_m) ** 2
        d2 = np.where(self.valid, d2, np.inf)
        k = int(np.argmin(d2))
        i, j = divmod(k, ny)
        return (i, j) if np.isfinite(d2[i, j]) else None


@njit(cache=True, nogil=True)
def _fit_plane_lsq(pts: np.ndarray) -> np.ndarray:
    """Least-squares plane through points (smallest eigenvector of the scatter)."""
    c = np.zeros(3)
    for k in range(pts.shape[0]):
        c += pts[k]
    c /= pts.shape[0]
    S = np.zeros((3, 3))
    for k in range(pts.shape[0]):
        d = pts[k] - c
        S += np.outer(d, d)
    _, V = np.linalg.eigh(S)
    n = V[:, 0].copy()
    if n[2] < 0:
        n = -n
    out = np.empty(4)
    out[:3] = n
    out[3] = -(n[0] * c[0] + n[1] * c[1] + n[2] * c[2])
    return out


@njit(cache=True, nogil=True)
def _ransac_tiles(points: np.ndarray, x0: float, y0: float, stride: float, nx: int, ny: int,
                  iterations: int, threshold: float, min_normal_z: float, min_points: int,
                  seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = points.shape[0]
    # Counting sort of the points by stride cell; tile (i, j) = stride cells i..i+1 x j..j+1.
    cx = np.empty(n, dtype=np.int64)
    cy = np.empty(n, dtype=np.int64)
    ncx, ncy = nx + 1, ny + 1
    counts = np.zeros(ncx * ncy + 1, dtype=np.int64)
    for k in range(n):
        ix = int(np.floor((points[k, 0] - x0) / stride))
        iy = int(np.floor((points[k, 1] - y0) / stride))
        ix = min(max(ix, 0), ncx - 1)
        iy = min(max(iy, 0), ncy - 1)
        cx[k] = ix
        cy[k] = iy
        counts[ix * ncy + iy + 1] += 1
    start = np.cumsum(counts)
    fill = start.copy()
    order = np.empty(n, dtype=np.int64)
    for k in range(n):
        c = cx[k] * ncy + cy[k]
        order[fill[c]] = k
        fill[c] += 1

    planes = np.zeros((nx, ny, 4))
    valid = np.zeros((nx, ny), dtype=np.bool_)
    outlier_any = np.zeros(n, dtype=np.bool_)
    idx = np.empty(n, dtype=np.int64)
    np.random.seed(seed)
    for i in range(nx):
        for j in range(ny):
            m = 0
            for di in range(2):
                for dj in range(2):
                    c = (i + di) * ncy + (j + dj)
                    for q in range(start[c], start[c + 1]):
                        idx[m] = order[q]
                        m += 1
            if m < max(3, min_points):
                # Too few points for a ground: they stay candidates (nothing says they are ground).
                for q in range(m):
                    outlier_any[idx[q]] = True
                continue
            best = -1
            best_plane = np.zeros(4)
            for _ in range(iterations):
                a = idx[np.random.randint(0, m)]
                b = idx[np.random.randint(0, m)]
                c3 = idx[np.random.randint(0, m)]
                u = points[b] - points[a]
                v = points[c3] - points[a]
                nrm = np.cross(u, v)
                ln = np.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
                if ln < 1e-9:
                    continue
                nrm /= ln
                if nrm[2] < 0:
                    nrm = -nrm
                if nrm[2] < min_normal_z:
                    continue
                d = -(nrm[0] * points[a, 0] + nrm[1] * points[a, 1] + nrm[2] * points[a, 2])
                score = 0
                for q in range(m):
                    p = points[idx[q]]
                    if abs(nrm[0] * p[0] + nrm[1] * p[1] + nrm[2] * p[2] + d) < threshold:
                        score += 1
                if score > best:
                    best = score
                    best_plane[:3] = nrm
                    best_plane[3] = d
            if best < 3:
                for q in range(m):
                    outlier_any[idx[q]] = True
                continue
            # Refit on the inliers (PCL's optimized coefficients), then the final inlier test.
            inl = np.empty((best, 3))
            r = 0
            for q in range(m):
                p = points[idx[q]]
                if abs(best_plane[0] * p[0] + best_plane[1] * p[1] + best_plane[2] * p[2] + best_plane[3]) \
                        < threshold and r < best:
                    inl[r] = p
                    r += 1
            plane = _fit_plane_lsq(inl[:r])
            if plane[2] < min_normal_z:
                plane = best_plane
            planes[i, j] = plane
            valid[i, j] = True
            for q in range(m):
                p = points[idx[q]]
                if abs(plane[0] * p[0] + plane[1] * p[1] + plane[2] * p[2] + plane[3]) >= threshold:
                    outlier_any[idx[q]] = True
    return planes, valid, outlier_any


def ransac_tiles(points_m: FloatArray, tile_m: float, threshold_m: float, iterations: int, seed: int,
                 min_points: int = 10, max_tilt_rad: float = 0.5) -> tuple[TilePlanes, np.ndarray]:
    """RANSAC ground plane of every overlapping tile, and which points are off-ground candidates.

    A point is a candidate when it is not an inlier of at least one tile containing it: the
    thesis removes each tile's inliers from that tile and then "reconstitutes" the remaining
    points of all tiles into one cloud, so a point kept by any tile survives. Planes steeper
    than ``max_tilt_rad`` are not ground (PCL's perpendicular-plane model).
    """
    stride = tile_m / 2.0
    x0 = float(np.floor(points_m[:, 0].min() / stride) * stride) - stride
    y0 = float(np.floor(points_m[:, 1].min() / stride) * stride) - stride
    nx = int(np.floor((points_m[:, 0].max() - x0) / stride)) + 1
    ny = int(np.floor((points_m[:, 1].max() - y0) / stride)) + 1
    planes, valid, outlier = _ransac_tiles(np.ascontiguousarray(points_m), x0, y0, stride, nx, ny,
                                           int(iterations), float(threshold_m), float(np.cos(max_tilt_rad)),
                                           int(min_points), int(seed) & 0x7FFFFFFF)
    return TilePlanes(x0, y0, stride, tile_m, planes, valid), outlier


# ---------------------------------------------------------------------------------------------
# Robust height surface for the default detector
# ---------------------------------------------------------------------------------------------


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
    """Square dilation by ``r`` cells."""
    return np.asarray(ndimage.binary_dilation(mask, structure=np.ones((2 * r + 1, 2 * r + 1), dtype=bool)))


def surface_from_blocks(block_z_m: FloatArray, block_valid: np.ndarray, window_blocks: int,
                        inlier_m: float, expected_z_m: float, tolerance_m: float,
                        needed: np.ndarray | None = None) -> tuple[FloatArray, int]:
    """Smooth ground height at every block centre, and how many blocks support it.

    1. median of the valid block heights in a (2r+1)^2 window: robust while obstacles cover
       less than half of it;
    2. blocks further than ``inlier_m`` from their own window median are obstacles, not ground;
    3. a Gaussian-weighted local quadric through the remaining blocks follows the undulations
       (a plane or a mean flattens every crest by a good part of its amplitude);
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
    support = np.isfinite(g) & (np.abs(g - expected_z_m) < tolerance_m)
    n_support = int(support.sum())
    if n_support == 0:
        return np.full_like(block_z_m, np.nan), 0
    return _fill_nearest(np.where(support, g, 0.0), support), n_support
