"""Voxel-grid downsampling (thesis section 4.2): the points in each cube are replaced by their mean.

As PCL's VoxelGrid: "no more than one point of data within 50 mm^3", the new point being the
average of the points that fell into the cube. It evens out the density (scans bunch up near
the sensor) and shrinks the data. Voxels are found by hashing integer cell coordinates into
one int64 key and sorting (``np.unique``), so the cost is one sort of N keys.
"""

from __future__ import annotations

import numpy as np

from marted.messages import FloatArray
from marted.perception.result import PerceptionError

IntArray = np.ndarray


def voxel_keys(points_m: FloatArray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(int64 key per point, integer cell coordinates N x 3) for cubes of side ``voxel_m``."""
    if not voxel_m > 0:
        raise PerceptionError(f"voxel size must be positive (got {voxel_m})")
    cells = np.floor(points_m / voxel_m).astype(np.int64)
    lo = cells.min(axis=0)
    span = cells.max(axis=0) - lo + 1
    c = cells - lo
    keys = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
    return keys, cells


def voxel_downsample(points_m: FloatArray, voxel_m: float) -> tuple[FloatArray, np.ndarray]:
    """(voxel centroids M x 3, number of points in each voxel) of a finite N x 3 cloud."""
    if points_m.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    keys, _ = voxel_keys(points_m, voxel_m)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    m = counts.shape[0]
    out = np.empty((m, 3))
    for axis in range(3):
        out[:, axis] = np.bincount(inverse, weights=points_m[:, axis], minlength=m) / counts
    return out, counts.astype(np.int64)
