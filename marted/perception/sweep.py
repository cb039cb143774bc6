"""Sweep assembly: the scans of one gimbal sweep into one arena-frame cloud (thesis section 4.2).

During a sweep the gimbal pitches the LIDAR through a range of angles; every scan is placed
with the rover pose and the gimbal angles at its own timestamp. The frames are those of
:mod:`marted.messages`: body -> arena ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` about the body
origin on the ground, the gimbal base at ``(lidar_forward_m, 0, lidar_height_m)`` in the body,
sensor in body ``Rx(gimbal_roll) @ Ry(gimbal_pitch)``, beam ``i`` along
``(cos a_i, sin a_i, 0)`` in the sensor frame.

The sweep keeps its rays in scan order (:class:`Sweep`): the default detector uses the rays that
returned nothing as shadow evidence, which a bare cloud cannot give. A step whose echoes were
all rejected as dust (:mod:`marted.perception.echo`) is no such ray: its beam stopped in the
cloud, so what lies behind it was not seen (``Sweep.occluded``), as behind a rock.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from marted.config import RoverConfig, SassConfig
from marted.geometry import sensor_transform
from marted.messages import Attitude, FloatArray, LidarScan, Pose2D, RangeCode
from marted.perception.result import PerceptionError

# UTM-30LX-EW step geometry (hardware.md section 2): step 540 is the front, 1440 steps a turn.
FRONT_STEP = 540
STEP_RAD = 2.0 * math.pi / 1440.0


@dataclass(frozen=True, slots=True)
class BodyPose:
    """Full 3D body pose in the arena frame (body origin on the ground, midway between wheels)."""

    x_m: float
    y_m: float
    z_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


def sensor_pose(body: BodyPose, gimbal_roll_rad: float, gimbal_pitch_rad: float,
                rover: RoverConfig) -> tuple[FloatArray, FloatArray]:
    """(R sensor -> arena, sensor position in the arena) for one body pose and gimbal state."""
    return sensor_transform(body.x_m, body.y_m, body.z_m, body.roll_rad, body.pitch_rad, body.yaw_rad,
                            gimbal_roll_rad, gimbal_pitch_rad, rover.lidar_forward_m, rover.lidar_height_m)


def ground_range_pitches(height_m: float, near_m: float, far_m: float, scans: int) -> FloatArray:
    """Gimbal pitches (rad, positive nose down) whose front beams meet flat ground evenly spaced
    in range from ``near_m`` to ``far_m``, nearest first.

    Even steps in angle put scan lines ``h / sin^2(theta) * dtheta`` apart on the ground: at
    2.5 m from a 0.35 m sensor a 0.33 deg step leaves 0.12 m between lines, enough to step over
    the whole visible inside of a 475 mm crater. Even steps in range keep the far lines as
    dense as the near ones.
    """
    if not (height_m > 0 and 0 < near_m < far_m and scans >= 2):
        raise PerceptionError(f"ground-range sweep needs height > 0, 0 < near < far, scans >= 2 "
                              f"(got {height_m}, {near_m}, {far_m}, {scans})")
    r = np.linspace(near_m, far_m, scans)
    return np.arctan2(height_m, r)


def configured_pitches(sass: SassConfig, lidar_height_m: float) -> FloatArray:
    """The gimbal pitch offsets (rad, positive nose down) of one sweep as the daemon takes it,
    far ground first: ``sass.sweep_spacing`` "ground_range" (:func:`ground_range_pitches` over
    ``sweep_near_m .. sweep_far_m``) or "angle" (even steps between the two pitch limits)."""
    if sass.sweep_spacing == "ground_range":
        return ground_range_pitches(lidar_height_m, sass.sweep_near_m, sass.sweep_far_m, sass.sweep_scans)[::-1]
    top, bottom = math.radians(sass.sweep_max_pitch_deg), math.radians(sass.sweep_min_pitch_deg)
    return -(top + (bottom - top) * np.arange(sass.sweep_scans) / (sass.sweep_scans - 1))


@dataclass(frozen=True, slots=True)
class Sweep:
    """The scans of one sweep in order: ``ranges_m[s, i]`` is NaN where beam ``i`` of scan ``s``
    returned nothing. ``rotations[s]`` / ``positions_m[s]`` place scan ``s`` in the arena.
    ``occluded[s, i]`` (None: no step) marks a NaN step whose echoes were all dust."""

    rotations: FloatArray  # S x 3 x 3, sensor -> arena
    positions_m: FloatArray  # S x 3
    angles_rad: FloatArray  # N, beam angles in the sensor frame
    ranges_m: FloatArray  # S x N
    occluded: np.ndarray | None = None  # S x N bool

    def __post_init__(self) -> None:
        s = self.ranges_m.shape[0] if self.ranges_m.ndim == 2 else -1
        if s < 0 or self.rotations.shape != (s, 3, 3) or self.positions_m.shape != (s, 3) \
                or self.angles_rad.shape != (self.ranges_m.shape[1],) \
                or (self.occluded is not None and self.occluded.shape != self.ranges_m.shape):
            raise PerceptionError(
                f"inconsistent sweep arrays: ranges {self.ranges_m.shape}, rotations {self.rotations.shape}, "
                f"positions {self.positions_m.shape}, angles {self.angles_rad.shape}"
                + ("" if self.occluded is None else f", occluded {self.occluded.shape}"))

    def occluded_mask(self) -> np.ndarray:
        """S x N: the steps whose echoes were all dust (all False when none are marked)."""
        if self.occluded is None:
            return np.zeros(self.ranges_m.shape, dtype=np.bool_)
        return np.asarray(self.occluded, dtype=np.bool_) & ~np.isfinite(self.ranges_m)

    @property
    def scans(self) -> int:
        return int(self.ranges_m.shape[0])

    def cloud(self) -> FloatArray:
        """Every valid return as an M x 3 arena-frame array (scan order kept)."""
        return np.asarray(_sweep_points(self.rotations, self.positions_m, self.angles_rad, self.ranges_m))

    def missing_rays(self) -> tuple[FloatArray, FloatArray]:
        """(origins K x 3, unit directions K x 3) of the beams that returned nothing (not those
        stopped by dust: they say nothing of the ground behind it)."""
        o, d = _missing_rays(self.rotations, self.positions_m, self.angles_rad, self.ranges_m, self.occluded_mask())
        return np.asarray(o), np.asarray(d)

    def occluded_rays(self) -> tuple[FloatArray, FloatArray]:
        """(origins K x 3, unit directions K x 3) of the beams stopped by dust."""
        hidden = self.occluded_mask()
        o, d = _missing_rays(self.rotations, self.positions_m, self.angles_rad,
                             np.where(hidden, np.nan, 0.0), np.zeros(hidden.shape, dtype=np.bool_))
        return np.asarray(o), np.asarray(d)

    def sensor_xyz_m(self) -> tuple[float, float, float]:
        m = self.positions_m.mean(axis=0)
        return float(m[0]), float(m[1]), float(m[2])

    @classmethod
    def from_transforms(cls, scans: Sequence[tuple[FloatArray, FloatArray, FloatArray, object]],
                        first_step: int = 0) -> Sweep:
        """From ``(R, p, ranges_m, codes)`` tuples, as the simulator's ``simulate_sweep`` gives."""
        if not scans:
            raise PerceptionError("a sweep needs at least one scan")
        n = {np.asarray(s[2]).shape[0] for s in scans}
        if len(n) != 1:
            raise PerceptionError(f"all scans of a sweep need the same number of steps (got {sorted(n)})")
        count = n.pop()
        angles = (first_step - FRONT_STEP + np.arange(count)) * STEP_RAD
        return cls(
            rotations=np.stack([np.asarray(s[0], dtype=np.float64) for s in scans]),
            positions_m=np.stack([np.asarray(s[1], dtype=np.float64) for s in scans]),
            angles_rad=angles.astype(np.float64),
            ranges_m=np.stack([np.asarray(s[2], dtype=np.float64) for s in scans]),
        )


@njit(cache=True, nogil=True)
def _sweep_points(R: np.ndarray, p: np.ndarray, angles: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    S, N = ranges.shape
    c = np.cos(angles)
    s = np.sin(angles)
    m = 0
    for k in range(S):
        for i in range(N):
            if np.isfinite(ranges[k, i]):
                m += 1
    out = np.empty((m, 3))
    m = 0
    for k in range(S):
        for i in range(N):
            r = ranges[k, i]
            if not np.isfinite(r):
                continue
            # Beam along (cos a, sin a, 0) in the sensor frame: R times it is R's first two columns.
            for a in range(3):
                out[m, a] = p[k, a] + r * (R[k, a, 0] * c[i] + R[k, a, 1] * s[i])
            m += 1
    return out


@njit(cache=True, nogil=True)
def _missing_rays(R: np.ndarray, p: np.ndarray, angles: np.ndarray, ranges: np.ndarray,
                  skip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S, N = ranges.shape
    c = np.cos(angles)
    s = np.sin(angles)
    m = 0
    for k in range(S):
        for i in range(N):
            if not np.isfinite(ranges[k, i]) and not skip[k, i]:
                m += 1
    origins = np.empty((m, 3))
    dirs = np.empty((m, 3))
    m = 0
    for k in range(S):
        for i in range(N):
            if np.isfinite(ranges[k, i]) or skip[k, i]:
                continue
            for a in range(3):
                origins[m, a] = p[k, a]
                dirs[m, a] = R[k, a, 0] * c[i] + R[k, a, 1] * s[i]
            m += 1
    return origins, dirs


def assemble_sweep(scans: Sequence[LidarScan], pose_at: Callable[[float], BodyPose],
                   rover: RoverConfig) -> Sweep:
    """Place every scan with the body pose at its timestamp and its own gimbal angles; a step
    without a surface return whose echoes (multi-echo scans) were all rejected is occluded."""
    if not scans:
        raise PerceptionError("a sweep needs at least one scan")
    count = scans[0].ranges_m.shape[0]
    rotations, positions, ranges, occluded = [], [], [], []
    for scan in scans:
        if scan.ranges_m.shape[0] != count or scan.first_step != scans[0].first_step:
            raise PerceptionError("all scans of a sweep need the same step range")
        R, p = sensor_pose(pose_at(scan.t_s), scan.gimbal_roll_rad, scan.gimbal_pitch_rad, rover)
        rotations.append(R)
        positions.append(p)
        valid = np.asarray(scan.codes) == RangeCode.VALID
        r = np.where(valid, scan.ranges_m, np.nan)
        ranges.append(r.astype(np.float64))
        occluded.append(~valid & dust_stopped(scan))
    return Sweep(np.stack(rotations), np.stack(positions), scans[0].angles_rad.astype(np.float64),
                 np.stack(ranges), np.stack(occluded))


def dust_stopped(scan: LidarScan) -> np.ndarray:
    """Per step: echoes came back (multi-echo or intensity scans) although no surface did, i.e.
    the echo filter rejected them all as dust and the beam was stopped short."""
    n = scan.ranges_m.shape[0]
    if scan.echo_ranges_m is not None:
        e = np.asarray(scan.echo_ranges_m, dtype=np.float64).reshape(n, -1)
        return np.asarray(np.isfinite(e).any(axis=1))
    return np.zeros(n, dtype=np.bool_)


def _lerp_angle(a: float, b: float, f: float) -> float:
    d = math.atan2(math.sin(b - a), math.cos(b - a))
    return a + f * d


def pose_interpolator(poses: Sequence[Pose2D], attitudes: Sequence[Attitude]) -> Callable[[float], BodyPose]:
    """Linear interpolation of planar pose and attitude histories (each sorted by ``t_s``).

    Times outside a history take its nearest end: a sweep is taken standing still, so holding
    the last estimate is right and extrapolating a rate would only add noise.
    """
    if not poses or not attitudes:
        raise PerceptionError("pose interpolation needs at least one pose and one attitude")
    pose_t = [p.t_s for p in poses]
    att_t = [a.t_s for a in attitudes]

    def bracket(ts: list[float], t: float) -> tuple[int, int, float]:
        k = bisect.bisect_right(ts, t)
        if k == 0:
            return 0, 0, 0.0
        if k >= len(ts):
            return len(ts) - 1, len(ts) - 1, 0.0
        span = ts[k] - ts[k - 1]
        return k - 1, k, 0.0 if span <= 0 else (t - ts[k - 1]) / span

    def at(t_s: float) -> BodyPose:
        i, j, f = bracket(pose_t, t_s)
        a, b = poses[i], poses[j]
        u, v, g = bracket(att_t, t_s)
        c, d = attitudes[u], attitudes[v]
        return BodyPose(
            x_m=a.x_m + f * (b.x_m - a.x_m),
            y_m=a.y_m + f * (b.y_m - a.y_m),
            z_m=0.0,
            roll_rad=_lerp_angle(c.roll_rad, d.roll_rad, g),
            pitch_rad=_lerp_angle(c.pitch_rad, d.pitch_rad, g),
            yaw_rad=_lerp_angle(a.yaw_rad, b.yaw_rad, f),
        )

    return at
