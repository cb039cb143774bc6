"""The thesis pipeline (section 4.2), kept for side-by-side comparison with the default detector.

1. 50 mm voxel downsampling, the points of a voxel averaged (:mod:`marted.bench.peers.voxel`);
2. overlapping 1 m tiles, a seeded RANSAC ground plane per tile, inliers removed
   (:func:`marted.bench.peers.ransac_tiles.ransac_tiles`; the RANSAC distance is the obstacle
   threshold of section 4.3, ``obstacle_height_m`` = 75 mm);
3. the remaining points clustered by Euclidean distance (100 mm), clusters smaller than
   ``min_cluster_points`` dropped as dust;
4. each cluster convex or concave by its mean signed distance to the plane of the tile nearest
   its centroid ("comparing the data points with the local ground plane").

Its known faults are reproduced on purpose: a rock whose top is within 75 mm of a tilted local
plane is lost, the inside of a crater seen from a low sensor has too few points, and a tile
edge through a crater tilts that tile's plane so the far rim can come out convex (the R4
artifact of figure 4.4).
"""

from __future__ import annotations

import numpy as np

from marted.bench.peers.cluster import euclidean_clusters
from marted.bench.peers.ransac_tiles import ransac_tiles
from marted.bench.peers.voxel import voxel_downsample
from marted.config import PerceptionConfig
from marted.messages import FloatArray, Obstacle
from marted.perception.detect import detect, detect_sweep
from marted.perception.result import Detection, NoGroundError, PerceptionError, Region, checked_cloud
from marted.perception.sweep import Sweep


def detect_thesis(points_m: FloatArray, config: PerceptionConfig, sensor_xyz_m: tuple[float, float, float],
                  region: Region | None = None, ground_z_m: float = 0.0) -> Detection:
    """Rocks and craters by the thesis pipeline; raises :class:`NoGroundError` without ground."""
    pts, n_in, rejected = checked_cloud(points_m, sensor_xyz_m, config.max_range_m, region)

    vox, _ = voxel_downsample(pts, config.voxel_m)
    tiles, candidate = ransac_tiles(vox, config.tile_m, config.obstacle_height_m, config.ransac_iterations,
                                    config.seed)
    if not bool(tiles.valid.any()):
        raise NoGroundError("no tile holds a ground plane", n_in, n_in - rejected)
    # Ground must be near the expected level somewhere, or every "plane" is a wall or a roof.
    heights = [-(tiles.planes[i, j, 3] + tiles.planes[i, j, 0] * (tiles.x0_m + (i + 1) * tiles.stride_m)
                 + tiles.planes[i, j, 1] * (tiles.y0_m + (j + 1) * tiles.stride_m)) / tiles.planes[i, j, 2]
               for i, j in zip(*np.nonzero(tiles.valid), strict=True)]
    if not any(abs(h - ground_z_m) < config.ground_tolerance_m for h in heights):
        raise NoGroundError(f"no tile plane within {config.ground_tolerance_m} m of z = {ground_z_m}",
                            n_in, n_in - rejected)

    cand = vox[candidate]
    obstacles: list[Obstacle] = []
    footprints: list[FloatArray] = []
    if cand.shape[0]:
        labels = euclidean_clusters(cand, config.cluster_distance_m)
        sizes = np.bincount(labels)
        for label in np.nonzero(sizes >= config.min_cluster_points)[0]:
            members = cand[labels == label]
            c = members.mean(axis=0)
            tile = tiles.nearest_tile(float(c[0]), float(c[1]))
            if tile is None:
                continue
            dist = tiles.signed_distance(members, tile)
            convex = float(dist.mean()) > 0.0
            lo = members[:, :2].min(axis=0)
            hi = members[:, :2].max(axis=0)
            size = float(max(hi[0] - lo[0], hi[1] - lo[1]))
            height = float(dist.max()) if convex else float(-dist.min())
            obstacles.append(Obstacle("rock" if convex else "crater", float(c[0]), float(c[1]), size, height,
                                      int(members.shape[0])))
            footprints.append(np.ascontiguousarray(members[:, :2]))
    return Detection(
        method="thesis",
        obstacles=tuple(obstacles),
        footprints_xy_m=tuple(footprints),
        points_in=n_in,
        points_rejected=rejected,
        points_used=int(pts.shape[0]),
        sensor_xyz_m=(float(sensor_xyz_m[0]), float(sensor_xyz_m[1]), float(sensor_xyz_m[2])),
    )


METHODS = ("default", "thesis")


def detect_by_method(method: str, points_m: FloatArray, config: PerceptionConfig,
                     sensor_xyz_m: tuple[float, float, float], region: Region | None = None) -> Detection:
    """Either pipeline on a bare cloud, by name (``METHODS``), for side-by-side comparisons."""
    if method == "thesis":
        return detect_thesis(points_m, config, sensor_xyz_m, region)
    if method == "default":
        return detect(points_m, config, sensor_xyz_m, region)
    raise PerceptionError(f"unknown detection method {method!r}; known: {', '.join(METHODS)}")


def detect_sweep_by_method(method: str, sweep: Sweep, config: PerceptionConfig,
                           region: Region | None = None) -> Detection:
    """Either pipeline on an ordered sweep: the default one also reads its scan order and lost
    beams, the thesis one only its cloud."""
    if method == "default":
        return detect_sweep(sweep, config, region)
    return detect_by_method(method, sweep.cloud(), config, sweep.sensor_xyz_m(), region)


def warm_up(config: PerceptionConfig, height_m: float = 0.35) -> None:
    """Load or compile the thesis pipeline's kernels (voxels, RANSAC tiles, clusters)."""
    from marted.perception.warm import tiny_sweep

    sweep = tiny_sweep(height_m)
    detect_thesis(sweep.cloud(), config, sweep.sensor_xyz_m(), Region(-5.0, 5.0, -5.0, 5.0))
