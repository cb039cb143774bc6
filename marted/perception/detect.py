"""The default obstacle detector: height map, robust ground surface, and crater shadows.

It keeps the thesis' idea (ground out, what stands out is an obstacle) and fixes what section
4.3 reports: the 85 mm rock lost at 1.5 m, small rocks and craters lost at 2.5 m, and the far
rim of a crater cut by a tile edge marked as a rock.

1. **Height map** (50 mm cells): count, mean, min and max z of the points in each cell, one
   O(N) pass. No voxel sort is needed.
2. **Ground**: one robust height per ``ground_block_m`` (0.1 m) block: the median of its *flat*
   cells, so rock faces and walls do not vote. Then
   :func:`marted.perception.ground.surface_from_blocks` over a ``ground_window_m`` (0.8 m)
   window: window median, outlier blocks out, local quadric (2 mm RMS against the simulated
   terrain on seen ground). There are no tiles, so no tile-boundary artifact, and a
   crater cannot tilt the ground of its own rim.
3. **Residuals** of every point to the ground: cells with points more than
   ``rock_min_height_m`` above are rock cells, more than ``crater_min_depth_m`` below crater
   cells. Comparing each point with the ground under it (not with a plane per tile) is what
   allows 45 mm / 25 mm thresholds on undulating terrain without false obstacles, where the
   thesis' 75 mm against a tilted tile plane loses the 85 mm rock.
4. **Shadow**: from a low sensor most of a crater is hidden behind its near rim, and the beams
   that should have hit the ground there pass through the ground level and hit the far wall,
   "long". Walking each such beam back from its hit toward the sensor, every cell where the
   beam runs below the ground surface is inside the crater (void), though no point lies there.
   This works from a bare cloud (a point and the sensor position define the beam); with an
   ordered sweep the beams that returned nothing where they should have met the ground add
   shadow cells next to a crater found this way. The empty cells from there back to the near
   rim along the line of sight are the crater's hidden near half. On ground falling away a
   crater can hide entirely behind its rim: then the ordered sweep shows it as *rim shadows*
   (:func:`_rim_shadows`): on one beam index across the scans, a 0.2-0.7 m jump between two
   returns whose near end is a narrow raised ridge, or whose far end comes back below the
   ground; several lines of sight agreeing make a crater. Long gaps in the ground
   returns with no such evidence are reported as hidden ground (grid UNKNOWN), not craters:
   from a 0.35 m sensor a crest of the undulations hides the ground behind it the same way.
5. **Clusters**: 8-connected components of rock cells and of crater cells (grid-based
   clustering); components with fewer than ``min_cluster_points`` off-ground points are dust.
   A rock is seen only from the front: its centre is placed half its visible width behind its
   front edge along the line of sight.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import ndimage

from marted.config import PerceptionConfig
from marted.messages import FloatArray, Obstacle
from marted.perception.ground import surface_from_blocks
from marted.perception.result import (
    Detection,
    NoGroundError,
    PerceptionError,
    Region,
    checked_cloud,
)
from marted.perception.sweep import Sweep

_EIGHT = np.ones((3, 3), dtype=bool)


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
def _ground_at(G: np.ndarray, ox: float, oy: float, block: float, x: float, y: float) -> float:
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
               sx: float, sy: float, sz: float, max_void_m: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = points.shape[0]
    resid = np.empty(n)
    above = np.zeros((nx, ny), dtype=np.int64)
    below = np.zeros((nx, ny), dtype=np.int64)
    min_r = np.full((nx, ny), np.inf)
    void = np.zeros((nx, ny), dtype=np.bool_)
    step = cell * 0.5
    for k in range(n):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        r = z - _ground_at(G, ox, oy, block, x, y)
        resid[k] = r
        i = int((x - ox) / cell)
        j = int((y - oy) / cell)
        if i < 0 or j < 0 or i >= nx or j >= ny:
            continue
        if r < min_r[i, j]:
            min_r[i, j] = r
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
                if qz >= _ground_at(G, ox, oy, block, qx, qy) - void_margin:
                    break
                qi = int((qx - ox) / cell)
                qj = int((qy - oy) / cell)
                if qi >= 0 and qj >= 0 and qi < nx and qj < ny:
                    void[qi, qj] = True
                t += step
    return resid, above, below, min_r, void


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
            if qz < _ground_at(G, ox, oy, block, qx, qy):
                qi = int((qx - ox) / cell)
                qj = int((qy - oy) / cell)
                if qi >= 0 and qj >= 0 and qi < nx and qj < ny:
                    hits[qi, qj] += 1
                break
            t += step
    return hits


@njit(cache=True, nogil=True)
def _shadow_walk(seed: np.ndarray, count: np.ndarray, ox: float, oy: float, cell: float, sx: float,
                 sy: float, max_walk: float) -> np.ndarray:
    """From every crater cell, walk toward the sensor across cells without points.

    From a low sensor the near part of a crater's inside hides behind its near rim: the cells
    between the first below-ground return and the last ground return before it are empty
    because the rim shadows them, and they are part of the crater.
    """
    nx, ny = seed.shape
    out = seed.copy()
    step = cell * 0.5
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
            while t < min(max_walk, d):
                qi = int((x + dx * t - ox) / cell)
                qj = int((y + dy * t - oy) / cell)
                if qi < 0 or qj < 0 or qi >= nx or qj >= ny or count[qi, qj] > 0:
                    break
                out[qi, qj] = True
                t += step
    return out


@njit(cache=True, nogil=True)
def _gap_shadow(count: np.ndarray, rockish: np.ndarray, ox: float, oy: float, cell: float, sx: float,
                sy: float, min_range: float, max_range: float, min_gap: float, max_gap: float) -> np.ndarray:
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
            dx /= d
            dy /= d
            near = -1.0
            t = step
            while t <= max_gap:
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
            while t <= max_gap - near:
                fi = int((x - dx * t - ox) / cell)
                fj = int((y - dy * t - oy) / cell)
                if fi < 0 or fj < 0 or fi >= nx or fj >= ny:
                    break
                if count[fi, fj] > 0:
                    far = t
                    break
                t += step
            if far > 0 and near + far >= min_gap:
                out[i, j] = True
    return out


@njit(cache=True, nogil=True)
def _rim_shadows(R: np.ndarray, p: np.ndarray, angles: np.ndarray, ranges: np.ndarray, G: np.ndarray,
                 ox: float, oy: float, cell: float, block: float, rockish: np.ndarray, min_gap: float,
                 max_gap: float, min_rim: float, max_rim: float, min_prominence: float, min_step: float,
                 near_m: float, far_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Shadows cast by a crater's rim, from the ordered sweep (one beam index = one line of sight).

    Along one beam index the scans, nearest ground first, step a few cm apart over the ground.
    A jump of ``min_gap .. max_gap`` between two consecutive returns is hidden ground. It is a
    crater's shadow, not a crest's, when the last return before it stands ``min_rim`` or more
    above the fitted ground (below rock height) *and* at least ``min_prominence`` above the
    returns 7-16 cm before it on the same line of sight: a narrow rim ridge. A crest of the
    undulations (1.2 m wavelength) rises over tens of cm, so the ground fit follows it and the
    returns before its top sit as high as the top. A jump also counts when its far end lies
    1 cm or more below the ground and ``min_step`` below its near end: the far wall of a
    shallow bowl whose returns stop short of ``crater_min_depth_m``. Returns (cells crossed by the hidden stretch,
    jumps per cell at the jump's middle).
    """
    S, N = ranges.shape
    nx, ny = rockish.shape
    cells = np.zeros((nx, ny), dtype=np.int64)
    starts = np.zeros((nx, ny), dtype=np.int64)
    order = np.argsort(R[:, 2, 0])  # front beam's z component: steepest (nearest ground) first
    c = np.cos(angles)
    s = np.sin(angles)
    hist_d = np.empty(16)
    hist_r = np.empty(16)
    step = cell * 0.5
    for i in range(N):
        m = 0
        have = False
        pd = 0.0
        pr = 0.0
        px = 0.0
        py = 0.0
        for kk in range(S):
            k = order[kk]
            r = ranges[k, i]
            if not np.isfinite(r):
                continue
            x = p[k, 0] + r * (R[k, 0, 0] * c[i] + R[k, 0, 1] * s[i])
            y = p[k, 1] + r * (R[k, 1, 0] * c[i] + R[k, 1, 1] * s[i])
            z = p[k, 2] + r * (R[k, 2, 0] * c[i] + R[k, 2, 1] * s[i])
            d = np.sqrt((x - p[k, 0]) ** 2 + (y - p[k, 1]) ** 2)
            res = z - _ground_at(G, ox, oy, block, x, y)
            if have:
                gap = d - pd
                if min_gap <= gap <= max_gap and near_m <= pd <= far_m and pr < max_rim:
                    pi = int((px - ox) / cell)
                    pj = int((py - oy) / cell)
                    inside = 0 <= pi < nx and 0 <= pj < ny
                    if inside and not rockish[pi, pj]:
                        acc = 0.0
                        na = 0
                        for b in range(min(m, 16)):
                            back = pd - hist_d[b]
                            if 0.07 <= back <= 0.16:
                                acc += hist_r[b]
                                na += 1
                        rim = pr >= min_rim and na > 0 and pr - acc / na >= min_prominence
                        # Or a step: the far end comes back below the ground (the far wall)
                        # with the near end above it; a crest's shadow ends at ground level.
                        step_down = res <= -0.01 and pr - res >= min_step
                        if rim or step_down:
                            dx = (x - px) / gap
                            dy = (y - py) / gap
                            t = step
                            while t < gap:
                                qi = int((px + dx * t - ox) / cell)
                                qj = int((py + dy * t - oy) / cell)
                                if 0 <= qi < nx and 0 <= qj < ny:
                                    cells[qi, qj] += 1
                                t += step
                            mi = int((0.5 * (px + x) - ox) / cell)
                            mj = int((0.5 * (py + y) - oy) / cell)
                            if 0 <= mi < nx and 0 <= mj < ny:
                                starts[mi, mj] += 1
                # Keep the previous return in the history (ring of the last 16).
                hist_d[m % 16] = pd
                hist_r[m % 16] = pr
                m += 1
            have = True
            pd, pr, px, py = d, res, x, y
    return cells, starts


def _rock(points: FloatArray, heights: FloatArray, sensor: tuple[float, float, float]) -> Obstacle:
    s = np.array(sensor[:2])
    rel = points[:, :2] - s
    c = rel.mean(axis=0)
    norm = float(np.hypot(c[0], c[1]))
    u = c / norm if norm > 1e-6 else np.array([1.0, 0.0])
    w = np.array([-u[1], u[0]])
    along = rel @ u
    lateral = rel @ w
    half_w = 0.5 * float(lateral.max() - lateral.min())
    # Seen from the front only: the centre lies about one visible half-width behind the front edge.
    centre = s + u * (float(along.min()) + half_w) + w * 0.5 * float(lateral.max() + lateral.min())
    size = max(2.0 * half_w, float(along.max() - along.min()))
    return Obstacle("rock", float(centre[0]), float(centre[1]), size, float(heights.max()), int(points.shape[0]))


def _crater(cells_xy: FloatArray, depth_m: float, points: int, cell: float) -> Obstacle:
    lo = cells_xy.min(axis=0)
    hi = cells_xy.max(axis=0)
    size = float(max(hi[0] - lo[0], hi[1] - lo[1])) + cell
    c = cells_xy.mean(axis=0)
    return Obstacle("crater", float(c[0]), float(c[1]), size, depth_m, points)


def detect_default(points_m: FloatArray, config: PerceptionConfig, sensor_xyz_m: tuple[float, float, float],
                   region: Region | None = None, missing_rays: tuple[FloatArray, FloatArray] | None = None,
                   ground_z_m: float = 0.0, sweep: Sweep | None = None) -> Detection:
    """Rocks and craters in a cloud (arena frame or the CLI's cloud frame, z up).

    ``missing_rays`` (origins, unit directions) are the beams of an ordered sweep that returned
    nothing; ``sweep`` is the ordered sweep the cloud came from (rim shadows, step 4). Raises
    :class:`NoGroundError` when there is no ground to compare with.
    """
    pts, n_in, rejected = checked_cloud(points_m, sensor_xyz_m, config.max_range_m, region)

    cell = config.grid_resolution_m
    bc = max(1, round(config.ground_block_m / cell))
    block = bc * cell
    ox = float(np.floor(pts[:, 0].min() / block) * block)
    oy = float(np.floor(pts[:, 1].min() / block) * block)
    nbx = int(np.floor((pts[:, 0].max() - ox) / block)) + 1
    nby = int(np.floor((pts[:, 1].max() - oy) / block)) + 1
    nx, ny = nbx * bc, nby * bc

    count, sumz, minz, maxz = _cell_stats(pts, ox, oy, cell, nx, ny)
    bz, bvalid = _block_values(count, sumz, minz, maxz, bc, config.flat_cell_spread_m)
    window = max(1, round(config.ground_window_m / block / 2.0))
    occupied = (count.reshape(nbx, bc, nby, bc) > 0).any(axis=(1, 3))
    needed = ndimage.binary_dilation(occupied, structure=_EIGHT)
    G, support = surface_from_blocks(bz, bvalid, window, config.ground_inlier_m, ground_z_m,
                                     config.ground_tolerance_m, needed)
    if support == 0:
        raise NoGroundError(f"no flat surface within {config.ground_tolerance_m} m of z = {ground_z_m}",
                            n_in, n_in - rejected)

    sx, sy, sz = sensor_xyz_m
    resid, above, below, min_r, void = _residuals(
        pts, G, ox, oy, cell, block, nx, ny, config.rock_min_height_m, config.crater_min_depth_m,
        0.02, sx, sy, sz, 1.0)

    # Rocks: components of cells with points above the ground.
    rock_mask = above > 0
    rock_lab, n_rock = ndimage.label(rock_mask, structure=_EIGHT)
    obstacles: list[Obstacle] = []
    footprints: list[FloatArray] = []
    if n_rock:
        pi = ((pts[:, 0] - ox) / cell).astype(np.int64).clip(0, nx - 1)
        pj = ((pts[:, 1] - oy) / cell).astype(np.int64).clip(0, ny - 1)
        high = resid > config.rock_min_height_m
        lab_of_high = rock_lab[pi[high], pj[high]]
        high_pts = pts[high]
        high_res = resid[high]
        sums = ndimage.sum_labels(above, rock_lab, index=np.arange(1, n_rock + 1))
        for label in range(1, n_rock + 1):
            if sums[label - 1] < config.min_cluster_points:
                continue  # dust or a stray return
            sel = lab_of_high == label
            ci, cj = np.nonzero(rock_lab == label)
            cells_xy = np.stack([ox + (ci + 0.5) * cell, oy + (cj + 0.5) * cell], axis=1)
            obstacles.append(_rock(high_pts[sel], high_res[sel], sensor_xyz_m))
            footprints.append(cells_xy)

    # Long gaps in the ground returns are hidden ground: behind a crater's near rim, or behind
    # a crest of the undulations. From a 0.35 m sensor the two look alike (seeded trials: the
    # same gap lengths and edge depths), so a gap alone is not a crater; it is UNKNOWN.
    rockish = ndimage.binary_dilation(rock_mask, structure=_EIGHT)
    gap = _gap_shadow(count, rockish, ox, oy, cell, sx, sy, 0.3, config.shadow_max_range_m,
                      config.shadow_min_gap_m, 0.6)
    # Craters: cells with points below the ground, or crossed below the ground by a beam, then
    # the empty cells between them and the near rim.
    crater_mask = _shadow_walk((below > 0) | void, count, ox, oy, cell, sx, sy, 0.5)
    if missing_rays is not None and missing_rays[0].shape[0] > 0:
        noret = _no_return(np.ascontiguousarray(missing_rays[0]), np.ascontiguousarray(missing_rays[1]),
                           G, ox, oy, cell, block, nx, ny, config.max_range_m)
        # Beams lost where the ground should be extend a crater found by its long beams, never
        # start one: dust and absorbing patches lose single beams anywhere.
        shadow = (noret > 0) & (count == 0)
        crater_mask = ndimage.binary_propagation(crater_mask, structure=_EIGHT, mask=crater_mask | shadow)
    rim_starts = np.zeros_like(count)
    if sweep is not None and config.rim_shadow_cue:
        rim_cells, rim_starts = _rim_shadows(
            sweep.rotations, sweep.positions_m, sweep.angles_rad, sweep.ranges_m, G, ox, oy, cell, block,
            rockish, config.rim_shadow_min_gap_m, config.rim_shadow_max_gap_m, config.rim_min_height_m,
            config.rock_min_height_m, config.rim_min_prominence_m, config.rim_step_min_m, 0.3,
            config.shadow_max_range_m)
        # Rim shadows join only where several lines of sight agree: one raised return before a
        # gap happens on any terrain, a rim ridge casts one on every line crossing it.
        rim_mask = (rim_cells > 0) & (count == 0)
        rim_lab, n_rim = ndimage.label(rim_mask, structure=_EIGHT)
        if n_rim:
            lines = ndimage.sum_labels(rim_starts, rim_lab, index=np.arange(1, n_rim + 1))
            keep = np.concatenate([[False], lines >= config.rim_min_lines])
            rim_starts = np.where(keep[rim_lab], rim_starts, 0)
            crater_mask |= keep[rim_lab]
    crater_lab, n_crater = ndimage.label(crater_mask, structure=_EIGHT)
    accepted = np.zeros(n_crater + 1, dtype=bool)
    if n_crater:
        idx = np.arange(1, n_crater + 1)
        nbelow = ndimage.sum_labels(below, crater_lab, index=idx)
        ncells = ndimage.sum_labels(np.ones_like(below), crater_lab, index=idx)
        depth = ndimage.minimum(np.where(np.isfinite(min_r), min_r, 0.0), crater_lab, index=idx)
        rim_lines = ndimage.sum_labels(rim_starts, crater_lab, index=idx)
        for label in range(1, n_crater + 1):
            seen = nbelow[label - 1] >= config.min_cluster_points
            hidden = rim_lines[label - 1] >= config.rim_min_lines
            if not (seen or hidden) or ncells[label - 1] < 2:
                continue
            accepted[label] = True
            ci, cj = np.nonzero(crater_lab == label)
            cells_xy = np.stack([ox + (ci + 0.5) * cell, oy + (cj + 0.5) * cell], axis=1)
            depth_m = float(-depth[label - 1])
            if not seen:
                # Hidden behind its rim, the bowl gives no depth: assume the configured one
                # (default the deepest crater of the rules) so no planner tier drives through it.
                depth_m = max(depth_m, config.hidden_crater_depth_m)
            obstacles.append(_crater(cells_xy, depth_m, int(nbelow[label - 1]), cell))
            footprints.append(cells_xy)
    ui, uj = np.nonzero(gap & ~accepted[crater_lab])
    unknown = np.stack([ox + (ui + 0.5) * cell, oy + (uj + 0.5) * cell], axis=1)

    return Detection(
        method="default",
        obstacles=tuple(obstacles),
        footprints_xy_m=tuple(footprints),
        points_in=n_in,
        points_rejected=rejected,
        points_used=int(pts.shape[0]),
        sensor_xyz_m=(float(sx), float(sy), float(sz)),
        unknown_xy_m=unknown,
    )


def detect(points_m: FloatArray, config: PerceptionConfig, sensor_xyz_m: tuple[float, float, float],
           method: str | None = None, region: Region | None = None,
           missing_rays: tuple[FloatArray, FloatArray] | None = None, sweep: Sweep | None = None) -> Detection:
    """Run the pipeline named by ``method`` (``config.method`` when None) on a cloud (``sweep``:
    the ordered sweep it came from, when there is one)."""
    name = method or config.method
    if name == "default":
        return detect_default(points_m, config, sensor_xyz_m, region, missing_rays, sweep=sweep)
    if name == "thesis":
        from marted.perception.thesis import detect_thesis

        return detect_thesis(points_m, config, sensor_xyz_m, region)
    raise PerceptionError(f"unknown detection method {name!r}; known: default, thesis")


def detect_sweep(sweep: Sweep, config: PerceptionConfig, region: Region | None = None,
                 method: str | None = None) -> Detection:
    """Assemble an ordered sweep and detect; the default method also uses its lost beams."""
    name = method or config.method
    missing = sweep.missing_rays() if name == "default" else None
    return detect(sweep.cloud(), config, sweep.sensor_xyz_m(), name, region, missing,
                  sweep if name == "default" else None)
