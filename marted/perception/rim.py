"""Rim shadows: craters hidden behind their rim, seen in an ordered sweep's lines of sight.

On ground falling away a crater 2.5-3 m out can hide entirely behind its near rim (thesis
section 4.3: the crater lost at 2.5 m). Along one beam index the scans of a pitch sweep step
over the ground a few cm apart; a 0.2-0.7 m jump between two returns whose near end is a narrow
raised ridge, or whose far end comes back below the ground, is a rim's shadow. Jumps that end at
the foot of a wall or just behind a crater already seen are no evidence.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.perception.heightmap import ground_at
from marted.perception.params import RimParams


@njit(cache=True, nogil=True)
def _line_gap(R: np.ndarray, p: np.ndarray, c: np.ndarray, s: np.ndarray, k: int, i: int, prev_d: float,
              ground_z: float) -> float:
    """How far beyond ``prev_d`` (horizontal range of the previous return on beam ``i``) beam
    ``i`` of scan ``k`` meets a flat ground at ``ground_z``: the gap between the two returns that
    the scan lines' own spacing explains (0 for a beam not reaching that ground further out)."""
    dx = R[k, 0, 0] * c[i] + R[k, 0, 1] * s[i]
    dy = R[k, 1, 0] * c[i] + R[k, 1, 1] * s[i]
    dz = R[k, 2, 0] * c[i] + R[k, 2, 1] * s[i]
    drop = p[k, 2] - ground_z
    if dz >= -1e-6 or drop <= 0.0:
        return 0.0
    reach = drop / -dz * np.sqrt(dx * dx + dy * dy)
    return float(max(reach - prev_d, 0.0))


@njit(cache=True, nogil=True)
def rim_shadows(R: np.ndarray, p: np.ndarray, angles: np.ndarray, ranges: np.ndarray, G: np.ndarray,
                ox: float, oy: float, cell: float, block: float, rockish: np.ndarray, rp: RimParams,
                box: tuple[float, float, float, float], seen: np.ndarray,
                occluded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shadows cast by a crater's rim, from the ordered sweep (one beam index = one line of sight).

    Along one beam index the scans, nearest ground first, step a few cm apart over the ground.
    A jump of ``min_gap .. max_gap`` between two consecutive returns is hidden ground. It is a
    crater's shadow, not a crest's, when the last return before it stands ``min_rim`` or more
    above the fitted ground (below rock height) *and* at least ``min_prominence`` above the
    returns 7-16 cm before it on the same line of sight: a narrow rim ridge. A crest of the
    undulations (1.2 m wavelength) rises over tens of cm, so the ground fit follows it and the
    returns before its top sit as high as the top. A jump also counts when its far end lies
    1 cm or more below the ground and ``min_step`` below its near end: the far wall of a
    shallow bowl whose returns stop short of ``crater_min_depth_m``. Both ends must lie inside
    ``box`` (x0, x1, y0, y1: the detector's region): a beam that leaves a crest and ends
    at the foot of a wall looks like a step down, but a wall hides nothing. Returns (cells
    crossed by the hidden stretch, jumps per cell at the jump's middle). A jump within
    ``far_rim_m`` past a return ``crater_thr`` below the ground on the same line of sight, or
    past a ``seen`` crater cell on the line back to the sensor, is the shadow of that crater's
    far rim on the ground beyond it, not a hidden crater. A step stopped by dust (``occluded``,
    S x N) ends the stretch before it: no jump spans ground that was not looked at.
    """
    min_gap, max_gap, min_rim, max_rim = rp.min_gap_m, rp.max_gap_m, rp.min_rim_m, rp.max_rim_m
    min_prominence, min_step, near_m, far_m = rp.min_prominence_m, rp.min_step_m, rp.near_m, rp.far_m
    crater_thr, far_rim_m = rp.crater_thr_m, rp.far_rim_m
    bx0, bx1, by0, by1 = box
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
        pz_ground = 0.0
        below_d = -np.inf
        for kk in range(S):
            k = order[kk]
            r = ranges[k, i]
            if occluded[k, i]:
                have = False
                m = 0
                continue
            if not np.isfinite(r):
                continue
            x = p[k, 0] + r * (R[k, 0, 0] * c[i] + R[k, 0, 1] * s[i])
            y = p[k, 1] + r * (R[k, 1, 0] * c[i] + R[k, 1, 1] * s[i])
            z = p[k, 2] + r * (R[k, 2, 0] * c[i] + R[k, 2, 1] * s[i])
            d = np.sqrt((x - p[k, 0]) ** 2 + (y - p[k, 1]) ** 2)
            if not (bx0 <= x <= bx1 and by0 <= y <= by1) or d > far_m + max_gap:
                # Off the floor looked at (a wall, far out): it ends the stretch before it and
                # can start or end no jump, so its ground height is not needed.
                have = True
                pd, pr, px, py = d, np.inf, x, y
                continue
            res = z - ground_at(G, ox, oy, block, x, y)
            if have:
                # Only the stretch beyond the next scan line's flat-ground hit is hidden: where
                # the servo holds a pitch for several scans the lines lie 15-20 cm apart far out.
                gap = d - pd
                hidden = gap - _line_gap(R, p, c, s, k, i, pd, pz_ground)
                inside_box = bx0 <= x <= bx1 and by0 <= y <= by1 and bx0 <= px <= bx1 and by0 <= py <= by1
                after_crater = pd - below_d < far_rim_m
                if min_gap <= hidden and gap <= max_gap and near_m <= pd <= far_m and pr < max_rim and inside_box \
                        and not after_crater:
                    pi = int((px - ox) / cell)
                    pj = int((py - oy) / cell)
                    inside = 0 <= pi < nx and 0 <= pj < ny
                    fi = int((x - ox) / cell)
                    fj = int((y - oy) / cell)
                    # Neither end on (or next to) a rock: a jump onto a rock shows the rock.
                    far_rock = 0 <= fi < nx and 0 <= fj < ny and rockish[fi, fj]
                    if inside and not rockish[pi, pj] and not far_rock:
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
                            # Behind a crater already seen: its far rim's shadow.
                            bx = p[k, 0] - px
                            by = p[k, 1] - py
                            bn = np.sqrt(bx * bx + by * by)
                            t = step
                            while t < far_rim_m and t < bn:
                                si = int((px + bx / bn * t - ox) / cell)
                                sj = int((py + by / bn * t - oy) / cell)
                                if 0 <= si < nx and 0 <= sj < ny and seen[si, sj]:
                                    rim = False
                                    step_down = False
                                    break
                                t += step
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
            pz_ground = z - res
            if res < -crater_thr:
                below_d = d
    return cells, starts
