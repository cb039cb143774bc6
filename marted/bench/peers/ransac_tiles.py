"""The thesis' ground removal (section 4.2): a RANSAC plane per overlapping tile.

The downsampled cloud is cut into overlapping 1 m tiles and RANSAC finds the best plane of
each; its inliers are ground and are removed. Tiles overlap by half (stride ``tile_m / 2``), so
every point lies in four tiles. Random draws come from a seeded generator so the same cloud
gives the same planes. Used only by the thesis pipeline kept for comparison
(:mod:`marted.bench.peers.thesis_detector`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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
