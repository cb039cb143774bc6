"""3D ray casting against a :class:`~marted.sim.world.World`: boxes analytically, the floor exactly.

Boxes (walls, bin, pillars) use the slab test. The floor is the bilinear surface over the
heightmap nodes, intersected exactly cell by cell (along a ray a bilinear patch is a quadratic
in the ray parameter), but only where the ray can touch it: clipped to the arena and to the slab
between the floor's lowest and highest node, then over the coarse tiles (``TILE_CELLS`` square,
each with its node range) it does not pass above, cell by cell (Amanatides-Woo traversal).
Outside the arena the floor is z = 0. Rays return their distance along the unit direction, or
``inf`` for no hit within ``max_t``; :meth:`Scene.normals` gives the surface normal at a hit.
Fidelity: infinitely thin rays (no divergence, partial hits or mixed pixels); the first surface
along a ray counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from numba import njit

if TYPE_CHECKING:
    from marted.sim.world import World

FloatArray = npt.NDArray[np.float64]

TILE_CELLS = 8
_INF = math.inf
_BIG = 1e30
# Bounds are padded so a flat floor (min = max) still gives a non-empty interval to search.
_PAD_M = 1e-6
# A hit this close to a box's face lies on that face (the slab test's rounding is far smaller).
_ON_BOX_M = 1e-6


@dataclass(frozen=True)
class Scene:
    """The arrays the ray caster needs, derived once from a world."""

    heights_m: FloatArray  # (ny + 1, nx + 1) nodes
    cell_m: float
    length_m: float
    width_m: float
    tile_max_m: FloatArray  # (tiles_y, tiles_x)
    tile_min_m: FloatArray
    boxes: FloatArray  # (n, 6): x_min, x_max, y_min, y_max, z_min, z_max

    @classmethod
    def from_world(cls, world: World) -> Scene:
        h = world.heights_m
        tmax, tmin = tile_bounds(h, TILE_CELLS)
        boxes = np.array([b.as_row() for b in world.boxes], dtype=np.float64).reshape(-1, 6)
        return cls(np.ascontiguousarray(h), world.cell_m, world.arena.length_m, world.arena.width_m,
                   tmax, tmin, boxes)

    def cast(self, origins: FloatArray, dirs: FloatArray, max_t: float) -> FloatArray:
        """Distances along unit ``dirs`` (N x 3) from ``origins`` (N x 3 or 3); ``inf`` for a miss."""
        d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
        o = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape))
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d)) and math.isfinite(max_t)):
            raise ValueError("ray origins, directions and max_t must be finite")
        if d.shape[0] and not np.allclose(np.einsum("ij,ij->i", d, d), 1.0, atol=1e-6):
            raise ValueError("ray directions must be unit vectors")
        t: FloatArray = cast_rays(o, d, max_t, self.boxes, self.heights_m, self.cell_m, self.length_m,
                                  self.width_m, TILE_CELLS, self.tile_max_m, self.tile_min_m)
        return t

    def normals(self, origins: FloatArray, dirs: FloatArray, t: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Unit surface normals (N x 3) at the hits ``origins + t * dirs`` and whether each is on a box.

        A hit within ``_ON_BOX_M`` of a box face takes that face's normal, else the floor's: the
        bilinear patch's gradient inside the arena, up (z) outside it. Misses (``inf``) get NaN.
        """
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
        tt = np.asarray(t, dtype=np.float64).reshape(-1)
        hit = np.isfinite(tt)
        pts = o + np.where(hit, tt, 0.0)[:, None] * d
        n = np.zeros_like(pts)
        on_box = np.zeros(tt.shape[0], dtype=bool)
        for box in self.boxes:
            lo, hi = box[0::2], box[1::2]
            near = hit & ~on_box & np.all((pts >= lo - _ON_BOX_M) & (pts <= hi + _ON_BOX_M), axis=1)
            if not near.any():
                continue
            gaps = np.concatenate([np.abs(pts[near] - lo), np.abs(pts[near] - hi)], axis=1)  # (m, 6)
            face = np.argmin(gaps, axis=1)
            rows = np.flatnonzero(near)
            n[rows, face % 3] = np.where(face < 3, -1.0, 1.0)
            on_box[rows] = True
        floor = hit & ~on_box
        x, y = pts[floor, 0], pts[floor, 1]
        ny, nx = self.heights_m.shape[0] - 1, self.heights_m.shape[1] - 1
        inside = (x >= 0.0) & (x <= self.length_m) & (y >= 0.0) & (y <= self.width_m)
        u, v = np.where(inside, x, 0.0) / self.cell_m, np.where(inside, y, 0.0) / self.cell_m
        i = np.clip(np.floor(u).astype(np.int64), 0, nx - 1)
        j = np.clip(np.floor(v).astype(np.int64), 0, ny - 1)
        fu, fv = u - i, v - j
        h = self.heights_m
        dzdx = ((h[j, i + 1] - h[j, i]) * (1 - fv) + (h[j + 1, i + 1] - h[j + 1, i]) * fv) / self.cell_m
        dzdy = ((h[j + 1, i] - h[j, i]) * (1 - fu) + (h[j + 1, i + 1] - h[j, i + 1]) * fu) / self.cell_m
        g = np.stack([np.where(inside, -dzdx, 0.0), np.where(inside, -dzdy, 0.0), np.ones_like(x)], axis=1)
        n[floor] = g / np.linalg.norm(g, axis=1, keepdims=True)
        n[~hit] = np.nan
        return n, on_box


def tile_bounds(h: FloatArray, tile_cells: int) -> tuple[FloatArray, FloatArray]:
    """Max and min node height of every tile (a tile's cells touch nodes ``t*T .. (t+1)*T``).

    A bilinear patch stays within the range of its four corners, so these bound the surface.
    """
    ny, nx = h.shape[0] - 1, h.shape[1] - 1
    cell_max = np.maximum(np.maximum(h[:-1, :-1], h[1:, :-1]), np.maximum(h[:-1, 1:], h[1:, 1:]))
    cell_min = np.minimum(np.minimum(h[:-1, :-1], h[1:, :-1]), np.minimum(h[:-1, 1:], h[1:, 1:]))
    tx, ty = -(-nx // tile_cells), -(-ny // tile_cells)
    pad = ((0, ty * tile_cells - ny), (0, tx * tile_cells - nx))
    tmax = np.pad(cell_max, pad, constant_values=-np.inf).reshape(ty, tile_cells, tx, tile_cells).max(axis=(1, 3))
    tmin = np.pad(cell_min, pad, constant_values=np.inf).reshape(ty, tile_cells, tx, tile_cells).min(axis=(1, 3))
    return np.ascontiguousarray(tmax), np.ascontiguousarray(tmin)


@njit(cache=True, nogil=True)
def _ray_box(px: float, py: float, pz: float, dx: float, dy: float, dz: float,
             boxes: FloatArray, k: int) -> float:
    """Slab test; 0 when the origin is inside the box."""
    tn = -_INF
    tf = _INF
    for axis in range(3):
        p = px if axis == 0 else (py if axis == 1 else pz)
        d = dx if axis == 0 else (dy if axis == 1 else dz)
        lo = boxes[k, 2 * axis]
        hi = boxes[k, 2 * axis + 1]
        if abs(d) < 1e-15:
            if p < lo or p > hi:
                return _INF
        else:
            t1 = (lo - p) / d
            t2 = (hi - p) / d
            if t1 > t2:
                t1, t2 = t2, t1
            tn = max(tn, t1)
            tf = min(tf, t2)
            if tn > tf:
                return _INF
    if tf < 0.0:
        return _INF
    return max(tn, 0.0)


@njit(cache=True, nogil=True)
def _cell_hit(px: float, py: float, pz: float, dx: float, dy: float, dz: float, h: FloatArray,
              i: int, j: int, cell: float, ta: float, tb: float) -> float:
    """First t in [ta, tb] where the ray meets the bilinear patch of cell (i, j), else inf."""
    h00 = h[j, i]
    h10 = h[j, i + 1]
    h01 = h[j + 1, i]
    h11 = h[j + 1, i + 1]
    # Local patch coordinates u, v in [0, 1] are linear in t: u = u0 + du t.
    u0 = (px - i * cell) / cell
    v0 = (py - j * cell) / cell
    du = dx / cell
    dv = dy / cell
    b = h10 - h00
    c = h01 - h00
    d = h00 - h10 - h01 + h11
    # f(t) = ray z - patch z = A t^2 + B t + C
    A = -d * du * dv
    B = dz - b * du - c * dv - d * (u0 * dv + v0 * du)
    C = pz - h00 - b * u0 - c * v0 - d * u0 * v0
    fa = (A * ta + B) * ta + C
    if fa <= 0.0:
        return ta
    fb = (A * tb + B) * tb + C
    if fb > 0.0:
        # No sign change; a grazing double crossing needs the vertex below the patch.
        if A == 0.0:
            return _INF
        tv = -B / (2.0 * A)
        if tv <= ta or tv >= tb or (A * tv + B) * tv + C > 0.0:
            return _INF
        tb = tv
        fb = (A * tv + B) * tv + C
    if abs(A) < 1e-12 * (abs(B) + 1e-300):
        t = -C / B if B != 0.0 else ta
    else:
        disc = B * B - 4.0 * A * C
        if disc < 0.0:
            disc = 0.0
        sq = math.sqrt(disc)
        # Numerically stable pair of roots.
        q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
        r1 = q / A
        r2 = C / q if q != 0.0 else r1
        lo_r = min(r1, r2)
        hi_r = max(r1, r2)
        t = lo_r if ta <= lo_r <= tb else hi_r
    if not (ta <= t <= tb):
        # Rounding: fall back to the chord between the two ends.
        t = ta + (tb - ta) * fa / (fa - fb)
    return t


@njit(cache=True, nogil=True)
def _march_cells(px: float, py: float, pz: float, dx: float, dy: float, dz: float, h: FloatArray,
                 cell: float, ta: float, tb: float) -> float:
    """Amanatides-Woo walk over the cells the ray crosses in [ta, tb]."""
    ny = h.shape[0] - 1
    nx = h.shape[1] - 1
    t_mid = ta + 1e-9
    i = math.floor((px + dx * t_mid) / cell)
    j = math.floor((py + dy * t_mid) / cell)
    i = min(max(i, 0), nx - 1)
    j = min(max(j, 0), ny - 1)
    if dx > 0.0:
        si, t_next_x, dtx = 1, ((i + 1) * cell - px) / dx, cell / dx
    elif dx < 0.0:
        si, t_next_x, dtx = -1, (i * cell - px) / dx, -cell / dx
    else:
        si, t_next_x, dtx = 0, _BIG, _BIG
    if dy > 0.0:
        sj, t_next_y, dty = 1, ((j + 1) * cell - py) / dy, cell / dy
    elif dy < 0.0:
        sj, t_next_y, dty = -1, (j * cell - py) / dy, -cell / dy
    else:
        sj, t_next_y, dty = 0, _BIG, _BIG
    t = ta
    while t < tb:
        te = min(t_next_x, t_next_y, tb)
        if te > t:
            hit = _cell_hit(px, py, pz, dx, dy, dz, h, i, j, cell, t, te)
            if hit < _INF:
                return hit
            t = te
        if t_next_x <= t_next_y:
            i += si
            t_next_x += dtx
        else:
            j += sj
            t_next_y += dty
        if i < 0 or i >= nx or j < 0 or j >= ny:
            break
    return _INF


@njit(cache=True, nogil=True)
def _cast_floor(px: float, py: float, pz: float, dx: float, dy: float, dz: float, t_hi: float,
                h: FloatArray, cell: float, L: float, W: float, T: int,
                tmax: FloatArray, tmin: FloatArray, zlo: float, zhi: float) -> float:
    best = _INF
    # Outside the arena: the plane z = 0.
    if dz < 0.0 and pz > 0.0:
        t = -pz / dz
        if t < t_hi:
            x = px + dx * t
            y = py + dy * t
            if x < 0.0 or x > L or y < 0.0 or y > W:
                best = t
                t_hi = t
    # 1. clip to the arena rectangle and to the floor's height slab.
    t0 = 0.0
    t1 = t_hi
    zlo = zlo - _PAD_M
    zhi = zhi + _PAD_M
    for axis in range(3):
        p = px if axis == 0 else (py if axis == 1 else pz)
        d = dx if axis == 0 else (dy if axis == 1 else dz)
        lo = 0.0 if axis < 2 else zlo
        hi = (L if axis == 0 else W) if axis < 2 else zhi
        if abs(d) < 1e-15:
            if p < lo or p > hi:
                return best
        else:
            a = (lo - p) / d
            b = (hi - p) / d
            if a > b:
                a, b = b, a
            t0 = max(t0, a)
            t1 = min(t1, b)
    if t0 >= t1:
        return best
    # 2. walk the tiles.
    s = T * cell
    nty = tmax.shape[0]
    ntx = tmax.shape[1]
    tm = t0 + 1e-9
    ti = min(max(math.floor((px + dx * tm) / s), 0), ntx - 1)
    tj = min(max(math.floor((py + dy * tm) / s), 0), nty - 1)
    if dx > 0.0:
        si, nxt_x, dtx = 1, ((ti + 1) * s - px) / dx, s / dx
    elif dx < 0.0:
        si, nxt_x, dtx = -1, (ti * s - px) / dx, -s / dx
    else:
        si, nxt_x, dtx = 0, _BIG, _BIG
    if dy > 0.0:
        sj, nxt_y, dty = 1, ((tj + 1) * s - py) / dy, s / dy
    elif dy < 0.0:
        sj, nxt_y, dty = -1, (tj * s - py) / dy, -s / dy
    else:
        sj, nxt_y, dty = 0, _BIG, _BIG
    t = t0
    while t < t1:
        te = min(nxt_x, nxt_y, t1)
        za = pz + dz * t
        zb = pz + dz * te
        top = tmax[tj, ti] + _PAD_M
        if te > t and min(za, zb) <= top:
            bot = tmin[tj, ti] - _PAD_M
            if max(za, zb) < bot:
                return t  # entered this tile already under the floor
            # 3. only where the ray's height is within the tile's range.
            lo = t
            hi = te
            if dz != 0.0:
                ta = (top - pz) / dz
                tb = (bot - pz) / dz
                lo = max(t, min(ta, tb))
                hi = min(te, max(ta, tb))
            if lo <= hi:
                hit = _march_cells(px, py, pz, dx, dy, dz, h, cell, lo, hi)
                if hit < _INF:
                    return hit
        t = max(t, te)
        if nxt_x <= nxt_y:
            ti += si
            nxt_x += dtx
        else:
            tj += sj
            nxt_y += dty
        if ti < 0 or ti >= ntx or tj < 0 or tj >= nty:
            break
    return best


@njit(cache=True, nogil=True)
def cast_rays(origins: FloatArray, dirs: FloatArray, max_t: float, boxes: FloatArray, h: FloatArray,
              cell: float, L: float, W: float, T: int, tmax: FloatArray, tmin: FloatArray) -> FloatArray:
    n = dirs.shape[0]
    out = np.empty(n)
    zlo = tmin.min()
    zhi = tmax.max()
    for k in range(n):
        px, py, pz = origins[k, 0], origins[k, 1], origins[k, 2]
        dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
        best = max_t
        for b in range(boxes.shape[0]):
            t = _ray_box(px, py, pz, dx, dy, dz, boxes, b)
            if t < best:
                best = t
        t = _cast_floor(px, py, pz, dx, dy, dz, best, h, cell, L, W, T, tmax, tmin, zlo, zhi)
        if t < best:
            best = t
        out[k] = best if best < max_t else _INF
    return out
