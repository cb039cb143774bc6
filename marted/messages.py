"""Messages that flow between devices, tasks and algorithms.

Frozen dataclasses with units in every field name and a timestamp ``t_s`` on the shared clock
(:mod:`marted.clock`). Frames, used everywhere:

* **arena frame**: origin where the starting-end wall meets the right-hand wall (looking from
  the starting area toward the mining area), x along the length toward the mining area, y to
  the left, z up, ground at z = 0.
* **body frame**: origin on the ground midway between the wheels, x forward, y left, z up.
  Attitude is the rotation body -> arena, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
* **mount frame**: the gimbal base, fixed in the body at ``lidar_offset`` (see config). The
  roll servo turns about the mount x axis, the pitch servo (carried by the roll stage) about
  the rolled y axis: ``R_sensor_in_body = Rx(gimbal_roll) @ Ry(gimbal_pitch)``.
* **sensor frame** (LIDAR): x toward step 540, y toward step 1080 (left), z up out of the top;
  beam ``i`` points at angle ``(i - 540) * 2*pi/1440`` counter-clockwise about z.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One Phidgets 1044 sample in the device's own units and signs.

    The accelerometer reports the gravity direction: flat and at rest it reads (0, 0, -1) g.
    Gyro rates are right-handed about the body axes.
    """

    t_s: float
    device_t_ms: float
    accel_g: tuple[float, float, float]
    gyro_dps: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Attitude:
    """Body -> arena attitude from the AHRS."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    gyro_bias_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # 1-sigma estimate of roll/pitch error; the mission recalibrates when it grows too large.
    tilt_sigma_rad: float = 0.0
    still: bool = False


class RangeCode(enum.IntEnum):
    """Why a LIDAR step has no distance: SCIP 2.0 error codes (values below DMIN)."""

    VALID = 0
    NO_OBJECT = 1
    TOO_NEAR = 2
    MEASUREMENT_ERROR = 3
    OUT_OF_RANGE_NEAR = 4
    OTHER = 5


@dataclass(frozen=True, slots=True)
class LidarScan:
    """One 2D scan. ``ranges_m[i]`` is NaN where ``codes[i] != RangeCode.VALID``.

    Scans asked for with intensity (GE/ME/HE/NE) carry ``intensities`` (the sensor's unitless
    reflected-light strength of the first echo, 0 where there is no echo); multi-echo scans
    (HD/HE/ND/NE) carry ``echo_ranges_m`` of shape (steps, 3): every echo of each step, first
    (nearest) echo first, NaN where a step has fewer echoes. ``echo_intensities`` matches it
    (0 where there is no echo). A consumer picks what it wants; ``ranges_m`` is always the first echo.
    """

    t_s: float
    device_t_ms: int
    first_step: int
    angle_min_rad: float
    angle_increment_rad: float
    ranges_m: FloatArray
    codes: UInt8Array
    scan_period_s: float = 0.025
    # Gimbal angles of the scan's mean plane, filled in by whoever knows them (``gimbal_known``):
    # a sensor on the gimbal that reports them, or the daemon from its servo history. The steps
    # are measured over 1081/1440 of the period while the servos move, so this is the angle at
    # mid-scan (at the stamp for a sensor whose steps are not spread over time).
    gimbal_roll_rad: float = 0.0
    gimbal_pitch_rad: float = 0.0
    gimbal_known: bool = False
    intensities: FloatArray | None = None
    echo_ranges_m: FloatArray | None = None
    echo_intensities: FloatArray | None = None

    @property
    def angles_rad(self) -> FloatArray:
        n = self.ranges_m.shape[0]
        return self.angle_min_rad + self.angle_increment_rad * np.arange(n, dtype=np.float64)

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        valid: npt.NDArray[np.bool_] = self.codes == RangeCode.VALID
        return valid


@dataclass(frozen=True, slots=True)
class GimbalState:
    """Servo angles of the two-axis mount (see the module docstring for the axis order)."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    target_roll_rad: float = 0.0
    target_pitch_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """Wheel speed command for the left and right skid-steer sides."""

    t_s: float
    left_m_s: float
    right_m_s: float


@dataclass(frozen=True, slots=True)
class WheelOdometry:
    """Cumulative wheel travel and current wheel speeds, per side."""

    t_s: float
    left_m: float
    right_m: float
    left_m_s: float
    right_m_s: float
    faults: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Planar pose in the arena frame with a 3x3 covariance over (x_m, y_m, yaw_rad)."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    cov: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))


@dataclass(frozen=True, slots=True)
class PointCloud:
    """3D points in the arena frame (N x 3, metres, z up)."""

    t_s: float
    points_m: FloatArray
    sensor_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Cell(enum.IntEnum):
    """Occupancy grid classes (the ROS map encoding is in :mod:`marted.io.grid`)."""

    FREE = 0
    CONVEX = 1
    CONCAVE = 2
    UNKNOWN = 3


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """A 2D grid over the arena; ``cells[row, col]`` with row along y and col along x.

    Cell (row, col) covers x in [origin_x_m + col*res, origin_x_m + (col+1)*res) and likewise y.
    ``depth_m`` optionally gives the depth of concave cells (for traversal tiers); NaN elsewhere.
    """

    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    cells: UInt8Array
    depth_m: FloatArray | None = None
    t_s: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        rows, cols = self.cells.shape
        return int(rows), int(cols)

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(row, col) of a point; may lie outside the grid (callers check)."""
        col = int(np.floor((x_m - self.origin_x_m) / self.resolution_m))
        row = int(np.floor((y_m - self.origin_y_m) / self.resolution_m))
        return row, col

    def centre_of(self, row: int, col: int) -> tuple[float, float]:
        return (self.origin_x_m + (col + 0.5) * self.resolution_m,
                self.origin_y_m + (row + 0.5) * self.resolution_m)


@dataclass(frozen=True, slots=True)
class Waypoint:
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A detected (or simulated) rock or crater in the arena frame."""

    kind: str  # "rock" (convex) or "crater" (concave)
    x_m: float
    y_m: float
    size_m: float
    # Height above the local ground for rocks, depth below it for craters (both positive).
    height_m: float
    points: int = 0
