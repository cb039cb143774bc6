"""SASS: servo angles that keep the LIDAR scan plane level (thesis section 2.3.2), pure.

The body attitude is ``R_b = Rz(yaw) Ry(pitch) Rx(roll)``, the mount ``Rx(g_roll) Ry(g_pitch)``
(:mod:`marted.messages`). The wanted scan-plane normal is arena z tipped by the user offsets in
the heading frame, ``d = Rz(yaw) Rx(roll_off) Ry(pitch_off) e_z``; in the body
``v = Rx(roll)^T Ry(pitch)^T Rx(roll_off) Ry(pitch_off) e_z`` (yaw cancels), and since
``Rx(a) Ry(b) e_z = (sin b, -sin a cos b, cos a cos b)`` the exact inverse is
``g_pitch = atan2(v_x, hypot(v_y, v_z))``, ``g_roll = atan2(-v_y, v_z)``. The thesis' inverse
angle method (negate roll and pitch) is exact only without a roll offset (10 deg of roll offset
at 10 deg body roll and pitch leaves 0.21 deg of tilt). Two axes fix the normal, not the
scan-plane yaw. The targets lead the attitude by ``lead_s`` (the servos hold each target a
whole period and need time to slew), are clamped to the travel and rate-limited; the residual
tilt is the angle between the normal those angles give and the wanted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from marted.attitude import rotation as rot
from marted.attitude.rotation import Vec3

if TYPE_CHECKING:
    from marted.config import GimbalConfig, SassConfig

_DEG = math.pi / 180.0


@dataclass(frozen=True, slots=True)
class SassParams:
    travel_rad: float = 40.0 * _DEG
    rate_rad_s: float = 260.0 * _DEG
    lead_s: float = 0.05
    roll_offset_rad: float = 0.0
    pitch_offset_rad: float = 0.0

    @classmethod
    def from_config(cls, gimbal: GimbalConfig, sass: SassConfig) -> SassParams:
        return cls(
            travel_rad=gimbal.travel_deg * _DEG,
            rate_rad_s=gimbal.rate_dps * _DEG,
            lead_s=sass.lead_ms / 1000.0,
            roll_offset_rad=sass.roll_offset_deg * _DEG,
            pitch_offset_rad=sass.pitch_offset_deg * _DEG,
        )


@dataclass(frozen=True, slots=True)
class GimbalCommand:
    """One SASS update: the angles to send and what they achieve."""

    t_s: float
    roll_rad: float  # to send: clamped to travel, rate-limited
    pitch_rad: float
    ideal_roll_rad: float  # the exact solution before clamping and rate limiting
    ideal_pitch_rad: float
    clamped: bool
    rate_limited: bool
    residual_tilt_rad: float  # of the sent angles, at the (predicted) attitude used


def wanted_normal_body(roll_rad: float, pitch_rad: float, roll_off_rad: float, pitch_off_rad: float) -> Vec3:
    """The wanted scan-plane normal in body axes: ``Rx(roll)^T Ry(pitch)^T Rx(ro) Ry(po) e_z``."""
    spo, cpo = math.sin(pitch_off_rad), math.cos(pitch_off_rad)
    sro, cro = math.sin(roll_off_rad), math.cos(roll_off_rad)
    w0, w1, w2 = spo, -sro * cpo, cro * cpo
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    v0, v1, v2 = cp * w0 - sp * w2, w1, sp * w0 + cp * w2  # Ry(pitch)^T w
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    return v0, cr * v1 + sr * v2, -sr * v1 + cr * v2  # Rx(roll)^T


def solve(roll_rad: float, pitch_rad: float, roll_off_rad: float = 0.0,
          pitch_off_rad: float = 0.0) -> tuple[float, float]:
    """Exact gimbal (roll, pitch) that puts the sensor z axis on the wanted normal (no clamping)."""
    v0, v1, v2 = wanted_normal_body(roll_rad, pitch_rad, roll_off_rad, pitch_off_rad)
    return math.atan2(-v1, v2), math.atan2(v0, math.sqrt(v1 * v1 + v2 * v2))


def sensor_normal_body(g_roll_rad: float, g_pitch_rad: float) -> Vec3:
    """``Rx(g_roll) Ry(g_pitch) e_z``."""
    cp = math.cos(g_pitch_rad)
    return math.sin(g_pitch_rad), -math.sin(g_roll_rad) * cp, math.cos(g_roll_rad) * cp


def residual_tilt(roll_rad: float, pitch_rad: float, g_roll_rad: float, g_pitch_rad: float,
                  roll_off_rad: float = 0.0, pitch_off_rad: float = 0.0) -> float:
    """Angle (rad) between the scan-plane normal the gimbal gives and the wanted one."""
    return rot.angle_between(sensor_normal_body(g_roll_rad, g_pitch_rad),
                             wanted_normal_body(roll_rad, pitch_rad, roll_off_rad, pitch_off_rad))


def predict_roll_pitch(roll_rad: float, pitch_rad: float, rate_rad_s: Vec3, lead_s: float) -> tuple[float, float]:
    """Roll and pitch ``lead_s`` ahead at constant body rates (yaw does not matter for the plane)."""
    if lead_s == 0.0:
        return roll_rad, pitch_rad
    wx, wy, wz = rate_rad_s
    r = rot.mul(rot.from_euler(roll_rad, pitch_rad, 0.0), rot.rodrigues(wx * lead_s, wy * lead_s, wz * lead_s))
    roll, pitch, _ = rot.to_euler(r)
    return roll, pitch


def _limit(previous: float | None, target: float, max_step: float) -> tuple[float, bool]:
    if previous is None or abs(target - previous) <= max_step:
        return target, False
    return previous + math.copysign(max_step, target - previous), True


def command(
    t_s: float,
    roll_rad: float,
    pitch_rad: float,
    rate_rad_s: Vec3,
    params: SassParams,
    previous: GimbalCommand | None = None,
    roll_off_rad: float | None = None,
    pitch_off_rad: float | None = None,
) -> GimbalCommand:
    """One SASS update from the AHRS roll, pitch and body rates; ``previous`` for the rate limit.

    Offsets default to the configured ones; a sweep passes its own. Non-finite inputs raise
    ``ValueError`` (the caller keeps the previous command).
    """
    ro = params.roll_offset_rad if roll_off_rad is None else roll_off_rad
    po = params.pitch_offset_rad if pitch_off_rad is None else pitch_off_rad
    if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad) and math.isfinite(ro) and math.isfinite(po)
            and all(math.isfinite(w) for w in rate_rad_s) and math.isfinite(t_s)):
        raise ValueError(f"SASS inputs must be finite (roll {roll_rad!r}, pitch {pitch_rad!r}, "
                         f"rates {rate_rad_s!r}, offsets {ro!r}/{po!r}, t {t_s!r})")
    roll_p, pitch_p = predict_roll_pitch(roll_rad, pitch_rad, rate_rad_s, params.lead_s)
    ideal_r, ideal_p = solve(roll_p, pitch_p, ro, po)
    lim = params.travel_rad
    cr = lim if ideal_r > lim else (-lim if ideal_r < -lim else ideal_r)
    cp = lim if ideal_p > lim else (-lim if ideal_p < -lim else ideal_p)
    clamped = cr != ideal_r or cp != ideal_p
    limited = False
    if previous is not None:
        dt = t_s - previous.t_s
        max_step = params.rate_rad_s * (dt if dt > 0.0 else 0.0)
        cr, lr = _limit(previous.roll_rad, cr, max_step)
        cp, lp = _limit(previous.pitch_rad, cp, max_step)
        limited = lr or lp
    return GimbalCommand(
        t_s=t_s, roll_rad=cr, pitch_rad=cp, ideal_roll_rad=ideal_r, ideal_pitch_rad=ideal_p,
        clamped=clamped, rate_limited=limited,
        residual_tilt_rad=residual_tilt(roll_p, pitch_p, cr, cp, ro, po),
    )


class GimbalRateLimiter:
    """The small stateful wrapper a task holds: remembers the last command, carries the offsets."""

    def __init__(self, params: SassParams) -> None:
        self.params = params
        self.last: GimbalCommand | None = None
        self.roll_off_rad = params.roll_offset_rad
        self.pitch_off_rad = params.pitch_offset_rad

    def set_offsets(self, roll_off_rad: float, pitch_off_rad: float) -> None:
        if not (math.isfinite(roll_off_rad) and math.isfinite(pitch_off_rad)):
            raise ValueError(f"offsets must be finite (got {roll_off_rad!r}, {pitch_off_rad!r})")
        self.roll_off_rad, self.pitch_off_rad = roll_off_rad, pitch_off_rad

    def update(self, t_s: float, roll_rad: float, pitch_rad: float, rate_rad_s: Vec3) -> GimbalCommand:
        self.last = command(t_s, roll_rad, pitch_rad, rate_rad_s, self.params, self.last,
                            self.roll_off_rad, self.pitch_off_rad)
        return self.last
