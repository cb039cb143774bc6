"""What localizing one scan gives: a :class:`Fix` (the sensor pose in the arena or a reason), the
:class:`Candidate` transforms behind it, and the :class:`PosePrior` a caller may give."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marted.geometry import wrap_pi
from marted.messages import FloatArray

DEFAULT_PRIOR_YAW_DEG = 10.0


@dataclass(frozen=True, slots=True)
class Candidate:
    """One refined transform: the sensor pose in the arena, the fraction of the scan its walls
    explain (``score``, range-weighted) and its whole-scan ``evidence`` (in beams: marted.localization.consistency)."""

    x_m: float
    y_m: float
    yaw_rad: float
    score: float
    inliers: int
    evidence: float = math.nan


@dataclass(frozen=True, slots=True)
class PosePrior:
    """Where the sensor is believed to be (the tracker's pose), with its uncertainty."""

    x_m: float
    y_m: float
    yaw_rad: float
    sigma_m: float
    sigma_yaw_rad: float = math.radians(DEFAULT_PRIOR_YAW_DEG)

    def valid(self) -> bool:
        return (all(math.isfinite(v) for v in (self.x_m, self.y_m, self.yaw_rad, self.sigma_m, self.sigma_yaw_rad))
                and self.sigma_m > 0.0 and self.sigma_yaw_rad > 0.0)

    def mahalanobis2(self, c: Candidate) -> float:
        d = math.hypot(c.x_m - self.x_m, c.y_m - self.y_m) / self.sigma_m
        e = wrap_pi(c.yaw_rad - self.yaw_rad) / self.sigma_yaw_rad
        return d * d + e * e


@dataclass(frozen=True, slots=True)
class Fix:
    """The outcome of localizing one scan: the sensor pose in the arena frame, or a reason.

    ``cov`` is over (x_m, y_m, yaw_rad). ``candidates`` holds every distinct refined transform,
    best evidence first, so a caller can see ambiguity; the chosen one is among them.
    ``confidence`` (0..1) grades the chosen candidate (also on a refusal, when there was one):
    a fix is ``ok`` only at ``min_fix_confidence`` or above.
    """

    ok: bool
    x_m: float
    y_m: float
    yaw_rad: float
    cov: FloatArray = field(compare=False)
    candidates: tuple[Candidate, ...]
    reason: str
    valid_points: int = 0
    lines: int = 0
    confidence: float = 0.0

    @classmethod
    def failed(cls, reason: str, candidates: tuple[Candidate, ...] = (), valid_points: int = 0,
               lines: int = 0, confidence: float = 0.0) -> Fix:
        nan = float("nan")
        return cls(False, nan, nan, nan, np.full((3, 3), nan), candidates, reason, valid_points, lines,
                   confidence)
