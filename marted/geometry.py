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
