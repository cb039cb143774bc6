"""A seeded ground-truth drive for validating the AHRS and the SASS (no I/O, numpy only).

The rover drives legs across the arena: turn in place toward the next leg, drive 1-4 m
(smooth speed ramps up to 0.8 m/s^2, cruise 0.2-0.4 m/s, sometimes on an arc), pause or not,
repeat. While it drives the ground tilts it: a slowly varying slope of up to 3 deg,
undulations of 0.3-1 deg at 1.2 m wavelength, and bumps (rocks, crater rims) of 1-5 deg in roll
and pitch lasting one wheelbase of travel, each with a vertical heave of 1-5 cm. Attitude is
``R = Rz(yaw) Ry(pitch) Rx(roll)``, body -> arena.

Consistency: the body rate at sample ``k`` is the exact mean rate over ``(t_{k-1}, t_k]``
(the rotation vector of ``R_{k-1}^T R_k`` over dt, what an IMU's internal filtering reports);
the arena acceleration comes from the same speed and heading profiles (tangential plus
centripetal) and the heave's second derivative, all analytic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marted.messages import FloatArray

_DEG = math.pi / 180.0
WHEELBASE_M = 0.8


@dataclass(frozen=True)
class DriveProfile:
    """Samples at ``t_s[k]``; ``R[k]`` is body -> arena, ``omega_body_rad_s[k]`` the mean rate
    over the interval ending at ``t_s[k]``, ``accel_arena_m_s2[k]`` the linear acceleration."""

    t_s: FloatArray
    roll_rad: FloatArray
    pitch_rad: FloatArray
    yaw_rad: FloatArray
    R: FloatArray  # (N, 3, 3)
    omega_body_rad_s: FloatArray  # (N, 3)
    accel_arena_m_s2: FloatArray  # (N, 3)
    speed_m_s: FloatArray
    moving: np.ndarray  # bool: any rotation or translation at this sample


def _ramp(s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Smooth 0 -> 1 over s in [0, 1] with zero slope at both ends, and its slope."""
    return s - np.sin(2.0 * np.pi * s) / (2.0 * np.pi), 1.0 - np.cos(2.0 * np.pi * s)


def euler_to_matrices(roll: FloatArray, pitch: FloatArray, yaw: FloatArray) -> FloatArray:
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty((roll.shape[0], 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def rotation_log(D: FloatArray) -> FloatArray:
    """Rotation vectors of a stack of rotation matrices (angles well below pi)."""
    tr = D[:, 0, 0] + D[:, 1, 1] + D[:, 2, 2]
    angle = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    v = np.stack([D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], axis=1)
    sin_a = np.sin(angle)
    small = angle < 1e-6
    # angle / (2 sin angle) -> 1/2 + angle^2/12 for small angles.
    scale = np.where(small, 0.5 + angle * angle / 12.0, angle / (2.0 * np.where(small, 1.0, sin_a)))
    out: FloatArray = v * scale[:, None]
    return out


def generate(seed: int, duration_s: float = 600.0, dt_s: float = 0.016, still_start_s: float = 5.0,
             initial_tilt: bool = True) -> DriveProfile:
    """A drive of ``duration_s`` that starts with ``still_start_s`` at rest (the zeroing window)."""
    if not (duration_s > still_start_s >= 0.0 and dt_s > 0.0):
        raise ValueError(f"need duration_s > still_start_s >= 0 and dt_s > 0 (got {duration_s}, "
                         f"{still_start_s}, {dt_s})")
    rng = np.random.default_rng(seed)
    n = round(duration_s / dt_s) + 1
    t = np.arange(n, dtype=np.float64) * dt_s
    yaw_rate = np.zeros(n)
    speed = np.zeros(n)

    def idx(t0: float, t1: float) -> slice:
        return slice(math.ceil(t0 / dt_s - 1e-9), min(n, math.ceil(t1 / dt_s - 1e-9)))

    clock = still_start_s
    legs: list[tuple[float, float]] = []  # (start, end) of drive phases
    while clock < duration_s:
        # Turn in place toward the next leg (raised-cosine rate profile).
        turn = rng.uniform(20.0, 180.0) * _DEG * rng.choice([-1.0, 1.0])
        peak = rng.uniform(20.0, 45.0) * _DEG
        T = 2.0 * abs(turn) / peak
        sl = idx(clock, clock + T)
        s = (t[sl] - clock) / T
        yaw_rate[sl] += turn / T * _ramp(s)[1]
        clock += T
        # Drive a leg: smooth ramp up, cruise, ramp down; sometimes on an arc.
        v = rng.uniform(0.2, 0.4)
        accel_peak = rng.uniform(0.4, 0.8)
        Ta = 2.0 * v / accel_peak
        dist = rng.uniform(1.0, 4.0)
        cruise = max(0.0, dist / v - Ta)
        T = 2.0 * Ta + cruise
        curvature = rng.uniform(-0.4, 0.4) if rng.random() < 0.4 else 0.0  # 1/m
        sl = idx(clock, clock + T)
        tt = t[sl] - clock
        up, _ = _ramp(np.clip(tt / Ta, 0.0, 1.0))
        down, _ = _ramp(np.clip((tt - Ta - cruise) / Ta, 0.0, 1.0))
        speed[sl] = v * (up - down)
        yaw_rate[sl] += curvature * speed[sl]
        legs.append((clock, clock + T))
        clock += T
        if rng.random() < 0.6:
            clock += rng.uniform(0.5, 4.0)

    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt_s)])
    travelled = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt_s)])

    # Ground under the rover, as functions of the distance travelled (so they stop with it).
    roll = np.zeros(n)
    pitch = np.zeros(n)
    heave = np.zeros(n)
    if initial_tilt:
        for arr in (roll, pitch):
            amp = rng.uniform(1.0, 3.0) * _DEG
            wave = rng.uniform(3.0, 8.0)
            arr += amp * np.sin(2.0 * np.pi * travelled / wave + rng.uniform(0, 2 * np.pi))
        for arr in (roll, pitch):
            amp = rng.uniform(0.3, 1.0) * _DEG
            arr += amp * np.sin(2.0 * np.pi * travelled / 1.2 + rng.uniform(0, 2 * np.pi))
    for t0, t1 in legs:
        d0, d1 = np.interp([t0, t1], t, travelled)
        n_bumps = rng.poisson((d1 - d0) / 1.5)
        for _ in range(n_bumps):
            at = rng.uniform(d0, max(d0, d1 - WHEELBASE_M))
            k0 = int(np.searchsorted(travelled, at))
            k1 = int(np.searchsorted(travelled, at + WHEELBASE_M))
            if k1 - k0 < 4 or k1 >= n:
                continue
            s = (travelled[k0:k1] - at) / WHEELBASE_M
            shape = 0.5 * (1.0 - np.cos(2.0 * np.pi * s))
            roll[k0:k1] += rng.uniform(1.0, 5.0) * _DEG * rng.choice([-1.0, 1.0]) * shape
            pitch[k0:k1] += rng.uniform(1.0, 5.0) * _DEG * rng.choice([-1.0, 1.0]) * shape
            heave[k0:k1] += rng.uniform(0.01, 0.05) * shape

    R = euler_to_matrices(roll, pitch, yaw)
    omega = np.zeros((n, 3))
    D = np.einsum("kji,kjl->kil", R[:-1], R[1:])  # R_{k-1}^T R_k
    omega[1:] = rotation_log(D) / dt_s
    # The wheels carry the body along its own x axis (up and down the local slope), the
    # bumps heave it; the acceleration is the derivative of that velocity.
    velocity = speed[:, None] * R[:, :, 0]
    velocity[:, 2] += np.gradient(heave, dt_s)
    accel = np.gradient(velocity, dt_s, axis=0)
    moving = (np.abs(yaw_rate) > 1e-9) | (speed > 1e-9)
    return DriveProfile(t_s=t, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, R=R, omega_body_rad_s=omega,
                        accel_arena_m_s2=accel, speed_m_s=speed, moving=moving)
