"""Height map, ground surface and residuals: steps 1-3 of the default detector.

A 50 mm cell grid holds count, mean, min and max z of the points (one O(N) pass); the ground is
one robust height per block (median of its *flat* cells, so rock faces do not vote) smoothed by
:func:`marted.perception.ground.surface_from_blocks`; every point's residual to that ground
(thesis section 4.2 compares points with the local ground plane; here a smooth surface) marks
rock cells above and crater cells below it. A beam whose return lies below the ground is walked
back toward the sensor: where it runs under the ground it crossed a crater's void.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

from marted.messages import FloatArray
from marted.perception.ground import surface_from_blocks
from marted.perception.params import VOID_MARGIN_M, VOID_MAX_WALK_M, DetectParams
from marted.perception.result import NoGroundError

EIGHT = np.ones((3, 3), dtype=bool)


@njit(cache=True, nogil=True)
def _cell_stats(points: np.ndarray, ox: float, oy: float, cell: float, nx: int,
                ny: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    count = np.zeros((nx, ny), dtype=np.int64)
    sumz = np.zeros((nx, ny))
    minz = np.full((nx, ny), np.inf)
    maxz = np.full((nx, ny), -np.inf)
    for k in range(points.shape[0]):
        i = int((points[k, 0] - ox) / cell)
        j = int((points[k, 1] - oy) / cell)
        if i < 0 or j < 0 or i >= nx or j >= ny:
            continue
        z = points[k, 2]
        count[i, j] += 1
        sumz[i, j] += z
        if z < minz[i, j]:
            minz[i, j] = z
        if z > maxz[i, j]:
            maxz[i, j] = z
    return count, sumz, minz, maxz


@njit(cache=True, nogil=True)
def _block_values(count: np.ndarray, sumz: np.ndarray, minz: np.ndarray, maxz: np.ndarray, bc: int,
                  flat_tol: float) -> tuple[np.ndarray, np.ndarray]:
    nx, ny = count.shape
    nbx, nby = nx // bc, ny // bc
    z = np.full((nbx, nby), np.nan)
    valid = np.zeros((nbx, nby), dtype=np.bool_)
    buf = np.empty(bc * bc)
    for a in range(nbx):
        for b in range(nby):
            m = 0
            for i in range(a * bc, a * bc + bc):
                for j in range(b * bc, b * bc + bc):
                    if count[i, j] > 0 and maxz[i, j] - minz[i, j] <= flat_tol:
                        buf[m] = sumz[i, j] / count[i, j]
                        m += 1
            if m >= 2:
                z[a, b] = np.median(buf[:m])
                valid[a, b] = True
    return z, valid


@njit(cache=True, nogil=True)
def ground_at(G: np.ndarray, ox: float, oy: float, block: float, x: float, y: float) -> float:
    """Bilinear ground height between block centres (clamped at the edges)."""
    nbx, nby = G.shape
    u = (x - ox) / block - 0.5
    v = (y - oy) / block - 0.5
    u = min(max(u, 0.0), nbx - 1.0)
    v = min(max(v, 0.0), nby - 1.0)
    a = min(int(u), max(nbx - 2, 0))
    b = min(int(v), max(nby - 2, 0))
    fu = u - a
    fv = v - b
    a1 = min(a + 1, nbx - 1)
    b1 = min(b + 1, nby - 1)
    return float((1 - fu) * (1 - fv) * G[a, b] + fu * (1 - fv) * G[a1, b]
                 + (1 - fu) * fv * G[a, b1] + fu * fv * G[a1, b1])


@njit(cache=True, nogil=True)
def _residuals(points: np.ndarray, G: np.ndarray, ox: float, oy: float, cell: float, block: float,
               nx: int, ny: int, rock_thr: float, crater_thr: float, void_margin: float,
               sx: float, sy: float, sz: float, max_void_m: float, low_thr: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = points.shape[0]
    resid = np.empty(n)
    above = np.zeros((nx, ny), dtype=np.int64)
    below = np.zeros((nx, ny), dtype=np.int64)
    low = np.zeros((nx, ny), dtype=np.int64)
    low_depth = np.zeros((nx, ny))
    min_r = np.full((nx, ny), np.inf)
    void = np.zeros((nx, ny), dtype=np.bool_)
    step = cell * 0.5
    for k in range(n):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        r = z - ground_at(G, ox, oy, block, x, y)
        resid[k] = r
        i = int((x - ox) / cell)
        j = int((y - oy) / cell)
        if i < 0 or j < 0 or i >= nx or j >= ny:
            continue
        if r < min_r[i, j]:
            min_r[i, j] = r
        if r < -low_thr:
            low[i, j] += 1
            low_depth[i, j] -= r
        if r > rock_thr:
            above[i, j] += 1
        elif r < -crater_thr:
            below[i, j] += 1
            # Shadow: walk the beam back toward the sensor while it runs under the ground.
            dx, dy, dz = sx - x, sy - y, sz - z
            length = np.sqrt(dx * dx + dy * dy + dz * dz)
            if length <= 0:
                continue
            dx /= length
            dy /= length
            dz /= length
            t = step
            limit = min(length, max_void_m)
            while t < limit:
                qx, qy, qz = x + dx * t, y + dy * t, z + dz * t
                if qz >= ground_at(G, ox, oy, block, qx, qy) - void_margin:
                    break
                qi = int((qx - ox) / cell)
                qj = int((qy - oy) / cell)
                if qi >= 0 and qj >= 0 and qi < nx and qj < ny:
                    void[qi, qj] = True
                t += step
    return resid, above, below, min_r, void, low, low_depth


@njit(cache=True, nogil=True)
def _no_return(origins: np.ndarray, dirs: np.ndarray, G: np.ndarray, ox: float, oy: float, cell: float,
               block: float, nx: int, ny: int, max_range: float) -> np.ndarray:
    """Cells where beams that returned nothing should have met the ground."""
    hits = np.zeros((nx, ny), dtype=np.int64)
    step = cell * 0.5
    for k in range(origins.shape[0]):
        if dirs[k, 2] > -0.01:
            continue  # level or rising: it would not meet the ground within range
        t = step
        while t < max_range:
            qx = origins[k, 0] + dirs[k, 0] * t
            qy = origins[k, 1] + dirs[k, 1] * t
            qz = origins[k, 2] + dirs[k, 2] * t
            if qz < ground_at(G, ox, oy, block, qx, qy):
                qi = int((qx - ox) / cell)
                qj = int((qy - oy) / cell)
                if qi >= 0 and qj >= 0 and qi < nx and qj < ny:
                    hits[qi, qj] += 1
                break
            t += step
    return hits


@dataclass(frozen=True, slots=True)
class CellGrid:
    """The detector's cell grid: cell (i, j) covers x in [ox + i cell, ox + (i+1) cell); ``bc`` x
    ``bc`` cells form one ground block."""

    ox_m: float
    oy_m: float
    cell_m: float
    bc: int
    nbx: int
    nby: int

    @property
    def block_m(self) -> float:
        return self.bc * self.cell_m

    @property
    def nx(self) -> int:
        return self.nbx * self.bc

    @property
    def ny(self) -> int:
        return self.nby * self.bc

    @property
    def shape(self) -> tuple[int, int]:
        return self.nx, self.ny

    def centres(self) -> tuple[FloatArray, FloatArray]:
        """(x of every row i, y of every column j) of the cell centres."""
        return (self.ox_m + (np.arange(self.nx) + 0.5) * self.cell_m,
                self.oy_m + (np.arange(self.ny) + 0.5) * self.cell_m)

    def xy(self, i: np.ndarray, j: np.ndarray) -> FloatArray:
        """K x 2 centres of cells (i, j)."""
        return np.stack([self.ox_m + (i + 0.5) * self.cell_m, self.oy_m + (j + 0.5) * self.cell_m], axis=1)

    def cells_of(self, points_m: FloatArray) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices of points (clipped to the grid)."""
        pi = ((points_m[:, 0] - self.ox_m) / self.cell_m).astype(np.int64).clip(0, self.nx - 1)
        pj = ((points_m[:, 1] - self.oy_m) / self.cell_m).astype(np.int64).clip(0, self.ny - 1)
        return pi, pj


@dataclass(frozen=True, slots=True)
class HeightMap:
    """Step 1: per-cell count and z statistics of the points."""

    grid: CellGrid
    count: np.ndarray
    sumz: np.ndarray
    minz: np.ndarray
    maxz: np.ndarray


@dataclass(frozen=True, slots=True)
class Residuals:
    """Step 3: every point's height over the ground and the cells it marks."""

    resid_m: FloatArray  # per point
    above: np.ndarray  # points above rock height per cell
    below: np.ndarray  # points below crater depth per cell
    min_r_m: FloatArray  # lowest residual per cell (inf: no point)
    void: np.ndarray  # crossed below the ground by a beam
    low_count: np.ndarray  # points below bowl_edge_depth_m per cell
    low_depth_m: FloatArray  # their summed depths


def height_map(points_m: FloatArray, params: DetectParams) -> HeightMap:
    """Cell statistics over a grid aligned to ground blocks and covering every point."""
    cell, bc = params.cell_m, params.block_cells
    block = params.block_m
    ox = float(np.floor(points_m[:, 0].min() / block) * block)
    oy = float(np.floor(points_m[:, 1].min() / block) * block)
    nbx = int(np.floor((points_m[:, 0].max() - ox) / block)) + 1
    nby = int(np.floor((points_m[:, 1].max() - oy) / block)) + 1
    grid = CellGrid(ox, oy, cell, bc, nbx, nby)
    count, sumz, minz, maxz = _cell_stats(points_m, ox, oy, cell, grid.nx, grid.ny)
    return HeightMap(grid, count, sumz, minz, maxz)


def fit_ground(hm: HeightMap, params: DetectParams, ground_z_m: float, points_in: int,
               points_rejected: int, refit_low: bool = True) -> FloatArray:
    """Step 2: ground height at every block centre; :class:`NoGroundError` without support.
    ``refit_low``: fit again without the blocks ``ground_low_reject_m`` below the first fit."""
    g = hm.grid
    bz, bvalid = _block_values(hm.count, hm.sumz, hm.minz, hm.maxz, g.bc, params.flat_cell_spread_m)
    window = max(1, round(params.ground_window_m / g.block_m / 2.0))
    occupied = (hm.count.reshape(g.nbx, g.bc, g.nby, g.bc) > 0).any(axis=(1, 3))
    needed = ndimage.binary_dilation(occupied, structure=EIGHT)
    G, support = surface_from_blocks(bz, bvalid, window, params.ground_inlier_m, ground_z_m,
                                     params.ground_tolerance_m, needed,
                                     params.ground_low_reject_m if refit_low else 0.0)
    if support == 0:
        raise NoGroundError(f"no flat surface within {params.ground_tolerance_m} m of z = {ground_z_m}",
                            points_in, points_in - points_rejected)
    return G


def residuals(points_m: FloatArray, G: FloatArray, grid: CellGrid, params: DetectParams,
              sensor_xyz_m: tuple[float, float, float]) -> Residuals:
    """Step 3 for every point, with the void cells of the beams that end below the ground."""
    sx, sy, sz = sensor_xyz_m
    out = _residuals(points_m, G, grid.ox_m, grid.oy_m, grid.cell_m, grid.block_m, grid.nx, grid.ny,
                     params.rock_min_height_m, params.crater_min_depth_m, VOID_MARGIN_M, sx, sy, sz,
                     VOID_MAX_WALK_M, params.bowl_edge_depth_m)
    return Residuals(*out)


def no_return_cells(missing_rays: tuple[FloatArray, FloatArray], G: FloatArray, grid: CellGrid,
                    max_range_m: float) -> np.ndarray:
    """Per cell, how many beams that returned nothing should have met the ground there."""
    return _no_return(np.ascontiguousarray(missing_rays[0]), np.ascontiguousarray(missing_rays[1]), G,
                      grid.ox_m, grid.oy_m, grid.cell_m, grid.block_m, grid.nx, grid.ny, max_range_m)
