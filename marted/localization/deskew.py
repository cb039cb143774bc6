"""Deskew a scan taken on the move: every return seen from the sensor pose at the scan's time stamp.

The UTM-30LX measures its steps one after another, anti-clockwise, one turn per ``scan_period_s``
(SCIP 2.0: the stamp is step 0's time), so step ``s`` is measured ``tau = s * period / steps_per_rev``
after the stamp; at 0.4 m/s and 45 deg/s the last step is taken 7.5 mm and 0.84 deg later.
Over 19 ms the body moves as a unicycle with constant forward speed ``v``, lateral speed ``u`` (0
for skid steer) and yaw rate ``w``: in the body frame at the stamp it has turned ``th = w tau``
and moved ``d = S (v, u) + C (-u, v)``, ``S = sin(th) / w``, ``C = (1 - cos th) / w`` (the planar
case of the constant-rate rotation of thesis eq. (20)-(22); ``S -> tau``, ``C -> 0`` as
``w -> 0``). The sensor sits ``lidar_forward_m`` ahead of the body origin, ``m = (f, 0)``, so a
return at range ``r`` and beam angle ``a`` is, in the stamp's sensor frame,
``q = d + R(th) (m + r (cos a, sin a)) - m``. The fix of these points (thesis 3.2) is the sensor
pose at the stamp. The scan plane is taken as level (a fix scan). Pure, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marted.messages import FloatArray, LidarScan, RangeCode


@dataclass(frozen=True, slots=True)
class BodyMotion:
    """The body's motion during a scan, constant over it: body-frame speeds and the yaw rate."""

    speed_m_s: float
    yaw_rate_rad_s: float
    lateral_m_s: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.speed_m_s, self.yaw_rate_rad_s, self.lateral_m_s)):
            raise ValueError(f"body motion must be finite (got {self.speed_m_s}, {self.yaw_rate_rad_s}, "
                             f"{self.lateral_m_s})")


def step_offsets_s(scan: LidarScan) -> FloatArray:
    """Time after the stamp at which each step of ``scan`` was measured."""
    if not (scan.angle_increment_rad > 0.0 and scan.scan_period_s > 0.0 and scan.first_step >= 0):
        raise ValueError(f"scan needs a positive angle increment and period and first_step >= 0 "
                         f"(got {scan.angle_increment_rad}, {scan.scan_period_s}, {scan.first_step})")
    step_s = scan.scan_period_s * scan.angle_increment_rad / (2.0 * math.pi)
    steps = scan.first_step + np.arange(scan.ranges_m.shape[0], dtype=np.float64)
    return np.asarray(steps * step_s)


def body_displacement(motion: BodyMotion, tau_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(dx_m, dy_m, dyaw_rad)`` of the body after ``tau_s``, in its frame at ``tau = 0`` (unicycle)."""
    tau = np.asarray(tau_s, dtype=np.float64)
    th = motion.yaw_rate_rad_s * tau
    # sin(th) / w = tau sinc(th); (1 - cos th) / w = tau (th / 2) sinc(th / 2)^2: exact at w = 0.
    s = tau * np.sinc(th / math.pi)
    c = tau * 0.5 * th * np.sinc(th / (2.0 * math.pi)) ** 2
    v, u = motion.speed_m_s, motion.lateral_m_s
    return s * v - c * u, s * u + c * v, th


def deskew_points(scan: LidarScan, motion: BodyMotion, lidar_forward_m: float) -> tuple[FloatArray, FloatArray]:
    """Every step's return as ``(x_m, y_m)`` in the sensor frame at the scan's stamp (NaN where
    the step has no valid return)."""
    if not math.isfinite(lidar_forward_m):
        raise ValueError(f"lidar_forward_m must be finite (got {lidar_forward_m})")
    r = np.where(np.asarray(scan.codes) == RangeCode.VALID, np.asarray(scan.ranges_m, dtype=np.float64), np.nan)
    a = scan.angles_rad
    dx, dy, th = body_displacement(motion, step_offsets_s(scan))
    mx = lidar_forward_m + r * np.cos(a)
    my = r * np.sin(a)
    c, s = np.cos(th), np.sin(th)
    return dx + c * mx - s * my - lidar_forward_m, dy + s * mx + c * my


def deskew_scan(scan: LidarScan, motion: BodyMotion, lidar_forward_m: float) -> tuple[FloatArray, FloatArray]:
    """``(angles_rad, ranges_m)`` of the deskewed returns, in increasing angle as a localizer wants
    them. A step without a return stays in the sequence (NaN range, at its beam angle turned by the
    body's yaw since the stamp), so it still breaks a run of points; of steps at one angle the
    first measured is kept."""
    x, y = deskew_points(scan, motion, lidar_forward_m)
    ok = np.isfinite(x) & np.isfinite(y)
    ref = scan.angles_rad
    turned = ref + motion.yaw_rate_rad_s * step_offsets_s(scan)
    seen = np.arctan2(np.where(ok, y, 0.0), np.where(ok, x, 1.0))
    # About the scan's own angles, so a scan across +-pi stays in order.
    seen = ref + (seen - ref + math.pi) % (2.0 * math.pi) - math.pi
    angles = np.where(ok, seen, turned)
    ranges = np.where(ok, np.hypot(x, y), np.nan)
    order = np.argsort(angles, kind="stable")
    angles, ranges = angles[order], ranges[order]
    keep = np.ones(angles.shape[0], dtype=bool)
    keep[1:] = np.diff(angles) > 0.0
    return angles[keep], ranges[keep]
