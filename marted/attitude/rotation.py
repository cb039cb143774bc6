"""Rotation algebra on row-major 3x3 tuples for the 16 ms AHRS loop (pure Python: faster than
numpy at this size); the elementary rotations and angle wrapping are :mod:`marted.geometry`.

A matrix is a 9-tuple ``(r00, r01, r02, r10, ..., r22)``. Attitude is the rotation body -> arena,
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (see :mod:`marted.messages`), so ``R @ v_body = v_arena``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from marted.geometry import FloatArray

Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]

IDENTITY: Mat3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

# Below this rotation angle the Rodrigues coefficients come from their series (no 0/0).
_SERIES_SIGMA_RAD = 1e-4


def from_array(m: FloatArray) -> Mat3:
    """A numpy 3x3 matrix (e.g. :func:`marted.geometry.rot_z`) as a 9-tuple, values unchanged."""
    a = m.ravel().tolist()
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]), float(a[4]), float(a[5]),
            float(a[6]), float(a[7]), float(a[8]))


def from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, written out."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return (
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    )


def to_euler(r: Mat3) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of ``r``; finite everywhere, including pitch = +-90 deg.

    Pitch uses asin of the clamped element (rounding can push it past 1). Roll and yaw use
    atan2, which agrees with the asin forms of eqs. (25)-(26) inside +-90 deg, keeps the
    quadrant outside it, and never divides by cos(pitch); at the singularity (cos(pitch) = 0)
    roll and yaw are not separable, so roll is set to 0 and yaw takes the whole rotation.
    """
    s = -r[6]
    s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
    pitch = math.asin(s)
    if abs(r[7]) < 1e-12 and abs(r[8]) < 1e-12:
        return 0.0, pitch, math.atan2(-r[1], r[4])
    return math.atan2(r[7], r[8]), pitch, math.atan2(r[3], r[0])


def mul(a: Mat3, b: Mat3) -> Mat3:
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    )


def transpose(a: Mat3) -> Mat3:
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


def apply(a: Mat3, v: Vec3) -> Vec3:
    x, y, z = v
    return (a[0] * x + a[1] * y + a[2] * z, a[3] * x + a[4] * y + a[5] * z, a[6] * x + a[7] * y + a[8] * z)


def rodrigues(tx: float, ty: float, tz: float) -> Mat3:
    """``I + sin(s)/s B + (1 - cos s)/s^2 B^2`` with ``B = [theta]x``, ``s = |theta|``: eqs. (20)-(22).

    ``theta`` is the rotation vector ``omega * dt`` (rad). For small ``s`` the coefficients come
    from their series (hardware.md section 6) so a still gyro never produces 0/0.
    """
    s2 = tx * tx + ty * ty + tz * tz
    if s2 < _SERIES_SIGMA_RAD * _SERIES_SIGMA_RAD:
        a = 1.0 - s2 / 6.0
        b = 0.5 - s2 / 24.0
    else:
        s = math.sqrt(s2)
        a = math.sin(s) / s
        b = (1.0 - math.cos(s)) / s2
    # B^2 = theta theta^T - s^2 I, written out.
    xx, yy, zz = tx * tx, ty * ty, tz * tz
    xy, xz, yz = tx * ty, tx * tz, ty * tz
    return (
        1.0 - b * (yy + zz), -a * tz + b * xy, a * ty + b * xz,
        a * tz + b * xy, 1.0 - b * (xx + zz), -a * tx + b * yz,
        -a * ty + b * xz, a * tx + b * yz, 1.0 - b * (xx + yy),
    )


def orthonormalize(r: Mat3) -> Mat3:
    """Nearest-rotation repair of a DCM after many products (rounding drifts it off SO(3)).

    The symmetric split of the row-orthogonality error between the first two rows, the third
    as their cross product, and a first-order renormalisation of each row (the standard DCM
    repair; the error per step is near machine precision, so first order is exact enough).
    """
    x0, x1, x2, y0, y1, y2 = r[0], r[1], r[2], r[3], r[4], r[5]
    half_err = 0.5 * (x0 * y0 + x1 * y1 + x2 * y2)
    x0, x1, x2, y0, y1, y2 = (x0 - half_err * y0, x1 - half_err * y1, x2 - half_err * y2,
                              y0 - half_err * r[0], y1 - half_err * r[1], y2 - half_err * r[2])
    z0, z1, z2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    kx = 0.5 * (3.0 - (x0 * x0 + x1 * x1 + x2 * x2))
    ky = 0.5 * (3.0 - (y0 * y0 + y1 * y1 + y2 * y2))
    kz = 0.5 * (3.0 - (z0 * z0 + z1 * z1 + z2 * z2))
    return (kx * x0, kx * x1, kx * x2, ky * y0, ky * y1, ky * y2, kz * z0, kz * z1, kz * z2)


def angle_between(u: Vec3, v: Vec3) -> float:
    """Angle (rad) between two vectors; atan2 form, accurate near 0 where acos is not."""
    cx = u[1] * v[2] - u[2] * v[1]
    cy = u[2] * v[0] - u[0] * v[2]
    cz = u[0] * v[1] - u[1] * v[0]
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), u[0] * v[0] + u[1] * v[1] + u[2] * v[2])
