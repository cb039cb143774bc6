"""Frames shared by the simulator and the perception pipeline (conventions: marted.messages).

Attitude is body -> arena, ``R = Rz(yaw) Ry(pitch) Rx(roll)``; the LIDAR mount sits at
``(lidar_forward_m, 0, lidar_height_m)`` in the body and turns the sensor by
``Rx(gimbal_roll) Ry(gimbal_pitch)``. The simulator casts its rays with these and the sweep
assembly places the returns with these, so both sides agree by construction.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# UTM-30LX-EW step geometry (hardware.md section 2): steps 0..1080, step i at
# ``(i - 540) * 2 pi / 1440`` counter-clockwise about the sensor z axis, step 540 along sensor x.
LIDAR_STEPS = 1081
LIDAR_FRONT_STEP = 540
LIDAR_STEPS_PER_REV = 1440
LIDAR_STEP_RAD = 2.0 * math.pi / LIDAR_STEPS_PER_REV


def lidar_step_angles_rad(steps: int = LIDAR_STEPS, first_step: int = 0) -> FloatArray:
    """Beam angles of ``steps`` consecutive steps starting at ``first_step``."""
    idx = np.arange(first_step, first_step + steps, dtype=np.float64)
    out: FloatArray = (idx - LIDAR_FRONT_STEP) * LIDAR_STEP_RAD
    return out


def wrap_pi(a_rad: float) -> float:
    """An angle in [-pi, pi)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def wrap_pi_array(a_rad: FloatArray) -> FloatArray:
    """Element-wise :func:`wrap_pi`."""
    out: FloatArray = (a_rad + np.pi) % (2.0 * np.pi) - np.pi
    return out


def rot_x(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sensor_transform(x_m: float, y_m: float, z_m: float, roll_rad: float, pitch_rad: float, yaw_rad: float,
                     gimbal_roll_rad: float, gimbal_pitch_rad: float,
                     lidar_forward_m: float, lidar_height_m: float) -> tuple[FloatArray, FloatArray]:
    """``(R sensor -> arena, sensor position in the arena)`` for a body pose and gimbal angles."""
    R_body = rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)
    p = np.array([x_m, y_m, z_m]) + R_body @ np.array([lidar_forward_m, 0.0, lidar_height_m])
    return R_body @ rot_x(gimbal_roll_rad) @ rot_y(gimbal_pitch_rad), p
