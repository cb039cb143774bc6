"""Landmark localization of one 2D scan against the a priori arena walls (thesis 3.2).

Lines are extracted (marted.localization.lines), every transform linking them to the walls is
proposed (proposals) and refined (refine), and each is graded against the whole scan
(consistency). The rover's footprint must lie in the arena, and each axis needs inliers spread
over a stretch of one wall away from its corners, so a pillar face cannot pose as an end wall.
The symmetry of the rectangle is broken as in the thesis, by the start zone (initial fix) or
by the AHRS yaw, and here also by a pose prior (the tracker's); the best admissible candidate
by evidence is chosen. Its ``confidence`` is its consistency (how little of the scan
contradicts it) times its separation from the admissible runner-up; a fix below
``min_fix_confidence`` is refused. No I/O; "no fix" is a result with a reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from marted.arena import ArenaMap
from marted.config import ArenaConfig, LocalizationConfig, RoverConfig
from marted.geometry import wrap_pi
from marted.localization.consistency import (
    K_EVIDENCE,
    K_OPENING_COST,
    K_OVERHANG,
    K_PAST_CORNER,
    K_SHORT_COST,
    PAST_CORNER_COST,
    screen,
)
from marted.localization.deskew import BodyMotion, deskew_scan
from marted.localization.lines import compact_points, extract_line_table
from marted.localization.proposals import propose
from marted.localization.refine import refine_candidates
from marted.localization.result import Candidate, Fix, PosePrior
from marted.localization.table import (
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
    WALL_INDEX,
)
from marted.messages import FloatArray, LidarScan

__all__ = ["BodyMotion", "Candidate", "Fix", "Localizer", "PosePrior", "match_table"]

_OUTSIDE_M = 0.05  # allowance for the rover's footprint (a corner at a wall) and the noise
# Consistency: 1 while contradicted returns stay below _CONFLICT_OK of the scan, 0 at _CONFLICT_MAX.
_CONFLICT_OK = 0.25
_CONFLICT_MAX = 0.6
# A candidate this far below the best evidence over all candidates is not viable.
_VIABLE_MARGIN_BEAMS = 60.0
# ... and 1 from _EVIDENCE_OK beams of evidence up, 0 at _EVIDENCE_NONE.
_EVIDENCE_OK = -20.0
_EVIDENCE_NONE = -120.0
# Separation 1 - exp(-margin / _SEPARATION_BEAMS) from the runner-up's evidence margin.
_SEPARATION_BEAMS = 12.0
# ... widened by this fraction of the anomaly costs the best and the runner-up have in common.
_COST_UNCERTAINTY = 0.5
# A prior weighs a candidate by exp(-d2 / 2), d2 its squared Mahalanobis distance, counted as
# this many beams of evidence per unit of log-likelihood.
_PRIOR_BEAMS = 4.0
_PRIOR_GATE_REASON = "no viable candidate within"


def _anomaly_cost(k: Sequence[float]) -> float:
    """Beams of evidence a candidate pays for what the map does not explain."""
    return (float(k[K_SHORT_COST]) + float(k[K_OPENING_COST]) + PAST_CORNER_COST * float(k[K_PAST_CORNER])
            + float(k[K_OVERHANG]))


def _positive_definite(S: Sequence[Sequence[float]]) -> bool:
    """Sylvester's criterion for a symmetric 3x3 matrix: every leading principal minor > 0."""
    (a, b, c), (_, e, f), (_, _, k) = S
    return a > 0.0 and a * e - b * b > 0.0 and a * (e * k - f * f) - b * (b * k - f * c) + c * (b * f - e * c) > 0.0


def match_table(px: FloatArray, py: FloatArray, wt: FloatArray, lines: FloatArray, L: float, W: float,
                angle_tol: float, coarse_tol: float, fine_tol: float, seeds: FloatArray) -> FloatArray:
    """Refined candidate transforms of one scan (rows: marted.localization.table columns).

    Every yaw hypothesis is tried even when the caller has a yaw hint: a candidate is viable
    only against the best evidence over all of them, so a hint off by 90 deg cannot promote a
    poor transform. ``seeds`` rows (yaw, tx, ty) are refined as candidates too.
    """
    cand, ny = propose(px, py, lines, L, W, angle_tol)
    return refine_candidates(px, py, wt, cand, ny, L, W, coarse_tol, fine_tol, seeds)


class Localizer:
    """Localizes single scans against the arena map of a config (pure; holds only settings)."""

    def __init__(self, rover: RoverConfig, arena: ArenaConfig, localization: LocalizationConfig) -> None:
        self.cfg = localization
        self.arena = ArenaMap.from_config(arena)
        self.lidar_forward_m = rover.lidar_forward_m
        self._angle_tol_rad = math.radians(self.cfg.wall_angle_tolerance_deg)
        self._floor = np.diag([self.cfg.fix_sigma_floor_m**2, self.cfg.fix_sigma_floor_m**2,
                               math.radians(self.cfg.fix_sigma_floor_deg) ** 2])
        # Footprint corners relative to the sensor (lidar_forward_m ahead of the body origin).
        hl, hw = 0.5 * rover.length_m, 0.5 * rover.width_m
        f = self.lidar_forward_m
        self._corners = np.array([(hl - f, hw), (hl - f, -hw), (-hl - f, hw), (-hl - f, -hw), (0.0, 0.0)])
        self._openings = np.array([[WALL_INDEX[o.wall], o.from_m, o.to_m] for o in self.arena.openings],
                                  dtype=np.float64).reshape(-1, 3)

    def fix_scan(self, scan: LidarScan, *, initial: bool = False, yaw_hint_rad: float | None = None,
                 prior: PosePrior | None = None, motion: BodyMotion | None = None) -> Fix:
        """Localize a :class:`LidarScan` (returns whose code is not VALID are ignored). With the
        body's ``motion`` during the scan it is deskewed first (:mod:`marted.localization.deskew`):
        the fix is the sensor pose at the scan's stamp."""
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        codes = np.asarray(scan.codes)
        if ranges.ndim != 1 or codes.shape != ranges.shape:
            return Fix.failed(f"wrong length: {ranges.shape} ranges but {codes.shape} codes")
        ranges = np.where(codes == 0, ranges, np.nan)
        angles = scan.angles_rad
        if motion is not None:
            angles, ranges = deskew_scan(scan, motion, self.lidar_forward_m)
        return self.fix(angles, ranges, initial=initial, yaw_hint_rad=yaw_hint_rad, prior=prior)

    def fix_tracked(self, scan: LidarScan, yaw_hint_rad: float | None, prior: PosePrior | None,
                    motion: BodyMotion | None = None) -> Fix:
        """A fix for a tracked rover, with the tracker's yaw hint and prior (see :meth:`fix`),
        deskewed with ``motion`` when given (see :meth:`fix_scan`)."""
        return self.fix_scan(scan, yaw_hint_rad=yaw_hint_rad, prior=prior, motion=motion)

    def fix(self, angles_rad: npt.ArrayLike, ranges_m: npt.ArrayLike, *, initial: bool = False,
            yaw_hint_rad: float | None = None, prior: PosePrior | None = None) -> Fix:
        """Localize one scan given as angles (increasing, sensor frame) and ranges (NaN: no return).

        ``initial``: the rover is known to stand in the start zone. ``yaw_hint_rad``: the AHRS
        (or tracker) yaw of the SENSOR in the arena frame. ``prior``: the sensor pose believed
        (the tracker's), which rejects candidates beyond ``prior_gate_sigmas`` of it and weighs
        the others; when none lies within, its yaw (or the hint) alone breaks the symmetry.
        With none of them, a fix is given only when one candidate stands out.
        """
        try:
            angles = np.asarray(angles_rad, dtype=np.float64)
            ranges = np.asarray(ranges_m, dtype=np.float64)
        except (TypeError, ValueError) as err:
            return Fix.failed(f"not numeric: {err}")
        if angles.ndim != 1 or ranges.ndim != 1 or angles.shape != ranges.shape:
            return Fix.failed(f"wrong length: {angles.shape} angles but {ranges.shape} ranges")
        if not np.isfinite(angles).all():
            return Fix.failed("angles must be finite")
        if angles.shape[0] > 1 and not (np.diff(angles) > 0).all():
            return Fix.failed("angles must increase (scan order)")
        if yaw_hint_rad is not None and not math.isfinite(yaw_hint_rad):
            return Fix.failed(f"yaw hint must be finite (got {yaw_hint_rad})")
        if prior is not None and not prior.valid():
            return Fix.failed(f"prior must be finite with positive sigmas (got {prior})")
        cfg = self.cfg
        px, py, rr, start = compact_points(angles, ranges, cfg.min_range_m, cfg.max_range_m,
                                           cfg.break_distance_m)
        n_valid = int(px.shape[0])
        if n_valid == 0:
            return Fix.failed("no valid returns")
        if n_valid < 2 * cfg.min_axis_points:
            return Fix.failed(f"too few wall points: {n_valid} valid returns", valid_points=n_valid)
        lines = extract_line_table(px, py, start, cfg.split_threshold_m, cfg.min_segment_points)
        if lines.shape[0] == 0:
            return Fix.failed("too few wall points: no line found", valid_points=n_valid)
        L, W = self.arena.length_m, self.arena.width_m
        seeds = np.empty((0, 3)) if prior is None else np.array([[prior.yaw_rad, prior.x_m, prior.y_m]])
        table = match_table(px, py, rr, lines, L, W, self._angle_tol_rad, cfg.coarse_tolerance_m,
                            cfg.inlier_tolerance_m, seeds)
        rows, stats = screen(table, px, py, L, W, cfg.inlier_tolerance_m, self._openings, lines,
                             cfg.min_segment_points, self._corners, _OUTSIDE_M)
        n_lines = int(lines.shape[0])
        weight_total = float(rr.sum())
        fix = self._decide(rows, stats, weight_total, n_valid, n_lines, initial, yaw_hint_rad, prior)
        if prior is not None and not fix.ok and fix.reason.startswith(_PRIOR_GATE_REASON):
            # No candidate within the prior's gate (its own error was large, or the rover was
            # moved): its yaw, or the hint, breaks the symmetry alone, so a tracker sees the fix
            # and its own gate can count consistent rejections instead of never getting one.
            hint = prior.yaw_rad if yaw_hint_rad is None else yaw_hint_rad
            fix = self._decide(rows, stats, weight_total, n_valid, n_lines, initial, hint, None)
        return fix

    # -- consistency, symmetry breaking and confidence ---------------------------------------------

    def _decide(self, rows: FloatArray, stats: FloatArray, weight_total: float, n_valid: int, n_lines: int,
                initial: bool, yaw_hint_rad: float | None, prior: PosePrior | None) -> Fix:
        cfg = self.cfg
        kept: list[list[float]] = rows.tolist()
        st: list[list[float]] = stats.tolist()
        candidates = tuple(Candidate(r[C_TX], r[C_TY], r[C_YAW], r[C_SCORE] / weight_total, int(r[C_INLIERS]),
                                     float(k[K_EVIDENCE])) for r, k in zip(kept, st, strict=True))

        def failed(reason: str, confidence: float = 0.0) -> Fix:
            return Fix.failed(reason, candidates, n_valid, n_lines, confidence)

        if not kept:
            return failed("too few wall points: no candidate transform puts the sensor in the arena")
        usable = [i for i, r in enumerate(kept)
                  if r[C_XIN] >= cfg.min_axis_points and r[C_YIN] >= cfg.min_axis_points
                  and r[C_XSPAN] >= cfg.min_wall_span_m and r[C_YSPAN] >= cfg.min_wall_span_m]
        def too_few(r: list[float]) -> Fix:
            return failed(f"too few wall points: best candidate has {int(r[C_XIN])} on x walls and "
                          f"{int(r[C_YIN])} on y walls (spread over {r[C_XSPAN]:.2f} m and {r[C_YSPAN]:.2f} m), "
                          f"need {cfg.min_axis_points} over {cfg.min_wall_span_m:g} m on each")

        if not usable:
            return too_few(kept[0])
        # Viable: near the best evidence over every yaw hypothesis, so a hint or a prior far from
        # the truth cannot promote a poor transform.
        top_evidence = max(float(st[i][K_EVIDENCE]) for i in usable)
        admissible = [i for i in usable
                      if float(st[i][K_EVIDENCE]) >= top_evidence - _VIABLE_MARGIN_BEAMS]
        where = ""
        if initial:
            zone_end = self.arena.start_zone.x_max_m + cfg.start_zone_margin_m
            admissible = [i for i in admissible if self._body_x_m(candidates[i]) <= zone_end]
            if not admissible:
                return failed("no viable candidate has the rover in the start zone")
            where = " in the start zone"
        if yaw_hint_rad is not None:
            limit = math.radians(cfg.max_yaw_hint_error_deg)
            admissible = [i for i in admissible if abs(wrap_pi(candidates[i].yaw_rad - yaw_hint_rad)) <= limit]
            if not admissible:
                # The walls near the hint may be seen too little to fix the pose: say so.
                near = [r for r in kept if abs(wrap_pi(r[C_YAW] - yaw_hint_rad)) <= limit]
                if near and not any(abs(wrap_pi(kept[i][C_YAW] - yaw_hint_rad)) <= limit for i in usable):
                    return too_few(near[0])
                return failed(f"no viable candidate within {cfg.max_yaw_hint_error_deg:g} deg of the yaw hint")
            where = " near the yaw hint"
        prior_beams = [0.0] * len(kept)
        if prior is not None:
            gate2 = cfg.prior_gate_sigmas**2
            d2 = {i: prior.mahalanobis2(candidates[i]) for i in admissible}
            admissible = [i for i in admissible if d2[i] <= gate2]
            if not admissible:
                return failed(f"{_PRIOR_GATE_REASON} {cfg.prior_gate_sigmas:g} sigma of the prior")
            for i in admissible:
                prior_beams[i] = -0.5 * _PRIOR_BEAMS * d2[i]
            where = " near the prior"
        admissible.sort(key=lambda i: -(float(st[i][K_EVIDENCE]) + prior_beams[i]))
        best = admissible[0]
        def nats(a: int, b: int) -> float:
            # The evidence margin counts against the uncertainty of the anomalies that both
            # candidates must posit (their costs are rough priors, known to about a factor 1.5):
            # two poses that differ only in which wall they take to be missing are ambiguous
            # however their opening costs happen to compare. The prior's margin is exact.
            common = min(_anomaly_cost(st[a]), _anomaly_cost(st[b]))
            return ((float(st[a][K_EVIDENCE]) - float(st[b][K_EVIDENCE]))
                    / (_SEPARATION_BEAMS + _COST_UNCERTAINTY * common)
                    + (prior_beams[a] - prior_beams[b]) / _SEPARATION_BEAMS)

        # Candidates within the refinement's capture range of the best are the same answer (a
        # local optimum of it): the runner-up is the best admissible candidate beyond it.
        near_m, near_rad = cfg.coarse_tolerance_m, self._angle_tol_rad
        rivals = [i for i in admissible[1:]
                  if math.hypot(candidates[i].x_m - candidates[best].x_m, candidates[i].y_m - candidates[best].y_m)
                  > near_m or abs(wrap_pi(candidates[i].yaw_rad - candidates[best].yaw_rad)) > near_rad]
        margin = nats(best, rivals[0]) if rivals else math.inf
        separation = 1.0 - math.exp(-margin) if margin > 0.0 else 0.0
        k = st[best]
        conflict = _anomaly_cost(k) / n_valid
        consistent = min(1.0, max(0.0, (_CONFLICT_MAX - conflict) / (_CONFLICT_MAX - _CONFLICT_OK)))
        consistent *= min(1.0, max(0.0, (float(k[K_EVIDENCE]) - _EVIDENCE_NONE) / (_EVIDENCE_OK - _EVIDENCE_NONE)))
        confidence = consistent * separation
        if confidence < cfg.min_fix_confidence:
            if consistent < 1.0 and consistent < separation:
                return failed(f"inconsistent: {100.0 * conflict:.0f} % of the returns contradict the best "
                              f"candidate (confidence {confidence:.2f} < {cfg.min_fix_confidence:g})", confidence)
            viable = 1 + sum(1 for i in rivals if nats(best, i) < -math.log(1.0 - cfg.min_fix_confidence))
            if not (initial or yaw_hint_rad is not None or prior is not None):
                return failed(f"ambiguous: {viable} viable candidates (symmetric arena); "
                              "give the start zone, a yaw hint or a prior", confidence)
            return failed(f"ambiguous: {viable} viable candidates{where} "
                          f"(confidence {confidence:.2f} < {cfg.min_fix_confidence:g})", confidence)
        c, r = candidates[best], kept[best]
        cov = np.asarray(r[C_COV:C_COV + 9], dtype=np.float64).reshape(3, 3) + self._floor
        if not np.isfinite(cov).all() or not _positive_definite((0.5 * (cov + cov.T)).tolist()):
            return failed("degenerate geometry: the walls seen do not fix the pose", confidence)
        return Fix(True, c.x_m, c.y_m, c.yaw_rad, cov, candidates, "", n_valid, n_lines, confidence)

    def _body_x_m(self, c: Candidate) -> float:
        # The sensor sits lidar_forward_m ahead of the body origin.
        return c.x_m - self.lidar_forward_m * math.cos(c.yaw_rad)
