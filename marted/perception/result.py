"""What a detection pipeline returns, and the errors it raises.

Both pipelines (:mod:`marted.perception.thesis` and :mod:`marted.perception.detect`) return a
:class:`Detection`: the obstacles found (``marted.messages.Obstacle``, arena or cloud frame) and,
for each one, the x/y footprint that :mod:`marted.perception.grid` marks in the occupancy grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from marted.errors import MartedError
from marted.messages import FloatArray, Obstacle


class PerceptionError(MartedError):
    """Base of the errors the obstacle detection raises on purpose."""


class NoGroundError(PerceptionError):
    """The cloud holds no usable ground (empty, all non-finite, or nothing near ground level).

    Without ground nothing can be called an obstacle, and reporting "no obstacles" would claim
    a free arena that was never seen, so this is an error the caller must handle.
    """

    def __init__(self, message: str, points_in: int, points_finite: int) -> None:
        self.points_in = points_in
        self.points_finite = points_finite
        super().__init__(f"no ground in the cloud: {message} ({points_in} points in, {points_finite} finite)")


@dataclass(frozen=True, slots=True)
class Detection:
    """Obstacles found in one cloud.

    ``footprints_xy_m[i]`` is a K x 2 array of x/y positions (cell centres or points) covered
    by ``obstacles[i]``. ``points_rejected`` counts NaN/inf points dropped on the way in;
    ``points_used`` the finite points inside the detection region.
    """

    method: str
    obstacles: tuple[Obstacle, ...]
    footprints_xy_m: tuple[FloatArray, ...]
    points_in: int
    points_rejected: int
    points_used: int
    sensor_xyz_m: tuple[float, float, float]
    # Ground that should have been in view but returned nothing and is not explained as an
    # obstacle (K x 2 cell centres): the grid marks it UNKNOWN.
    unknown_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    # Cells seen as plain ground (K x 2 cell centres): returns at the local ground height, none
    # above or below it, no beam through it below the ground, not near an obstacle. A map that
    # fuses sweeps clears earlier marks there (see ``marted.perception.grid.MapFusion``).
    ground_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def rocks(self) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.obstacles if o.kind == "rock")

    @property
    def craters(self) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.obstacles if o.kind == "crater")

    def to_json(self) -> dict[str, object]:
        return {
            "method": self.method,
            "points_in": self.points_in,
            "points_rejected": self.points_rejected,
            "points_used": self.points_used,
            "sensor_xyz_m": [round(v, 4) for v in self.sensor_xyz_m],
            "obstacles": [obstacle_json(o) for o in self.obstacles],
        }


def obstacle_json(o: Obstacle) -> dict[str, object]:
    out: dict[str, object] = {"kind": o.kind, "x_m": round(o.x_m, 4), "y_m": round(o.y_m, 4),
                              "size_m": round(o.size_m, 4)}
    out["height_m" if o.kind == "rock" else "depth_m"] = round(o.height_m, 4)
    out["points"] = o.points
    return out


@dataclass(frozen=True, slots=True)
class Region:
    """An axis-aligned x/y box the detector looks in (e.g. the arena inside its walls)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float


def arena_region(length_m: float, width_m: float, wall_margin_m: float) -> Region:
    """The arena floor without a margin along the walls (wall returns are not obstacles there:
    the walls are pre-marked in the grid)."""
    return Region(wall_margin_m, length_m - wall_margin_m, wall_margin_m, width_m - wall_margin_m)


@njit(cache=True, nogil=True)
def _crop(points: np.ndarray, sx: float, sy: float, r2: float, x0: float, x1: float, y0: float,
          y1: float) -> tuple[np.ndarray, int]:
    n = points.shape[0]
    keep = np.zeros(n, dtype=np.bool_)
    m = 0
    finite = 0
    for k in range(n):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        finite += 1
        if (x - sx) ** 2 + (y - sy) ** 2 <= r2 and x0 <= x <= x1 and y0 <= y <= y1:
            keep[k] = True
            m += 1
    out = np.empty((m, 3))
    m = 0
    for k in range(n):
        if keep[k]:
            out[m] = points[k]
            m += 1
    return out, finite


def crop_cloud(points_m: FloatArray, sensor_xyz_m: tuple[float, float, float], max_range_m: float,
               region: Region | None) -> tuple[FloatArray, int]:
    """(The finite points within ``max_range_m`` (horizontal) of the sensor and inside
    ``region``, how many points of the cloud are finite)."""
    r = region or Region(-np.inf, np.inf, -np.inf, np.inf)
    pts = np.ascontiguousarray(points_m, dtype=np.float64)
    if not pts.flags.writeable:
        # A read-only array (a cloud read by np.frombuffer) is another numba type: a copy costs
        # 0.1 ms per 46 000 points, loading the kernel's second signature tens of milliseconds.
        pts = pts.copy()
    out, finite = _crop(pts, float(sensor_xyz_m[0]), float(sensor_xyz_m[1]), float(max_range_m) ** 2,
                        float(r.x_min_m), float(r.x_max_m), float(r.y_min_m), float(r.y_max_m))
    return np.asarray(out), int(finite)


def checked_cloud(points_m: FloatArray, sensor_xyz_m: tuple[float, float, float], max_range_m: float,
                  region: Region | None) -> tuple[FloatArray, int, int]:
    """The input checks both pipelines share: (cropped finite points, points in, points rejected).

    An empty, all-non-finite or out-of-range cloud has no ground: :class:`NoGroundError`; a
    cloud of the wrong shape is a :class:`PerceptionError`.
    """
    pts_in = np.asarray(points_m)
    if pts_in.size == 0:
        raise NoGroundError("the cloud is empty", 0, 0)
    if pts_in.ndim != 2 or pts_in.shape[1] != 3:
        raise PerceptionError(f"a cloud is an N x 3 array of x, y, z in metres (got shape {pts_in.shape})")
    n_in = int(pts_in.shape[0])
    pts, finite = crop_cloud(pts_in, sensor_xyz_m, max_range_m, region)
    if finite == 0:
        raise NoGroundError("the cloud has no finite points", n_in, 0)
    if pts.shape[0] == 0:
        raise NoGroundError(f"no points within {max_range_m} m of the sensor", n_in, finite)
    return pts, n_in, n_in - finite
