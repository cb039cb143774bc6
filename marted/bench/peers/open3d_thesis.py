"""The thesis pipeline (section 4.2) in Open3D, the bench's outside peer of marted's detector.

Voxel grid (``voxel_down_sample``), a RANSAC ground plane per overlapping tile (``segment_plane``,
stride half a tile, the obstacle threshold as its inlier distance), the points no tile takes as
ground clustered by Euclidean distance (DBSCAN with one point per core: single linkage), clusters
smaller than ``min_cluster_points`` dropped as dust, and each cluster convex or concave by its
mean signed distance to the plane of the tile nearest its centroid, as the thesis classifies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from marted.config import PerceptionConfig
from marted.messages import FloatArray, Obstacle


def open3d_thesis(o3d: Any, points_m: FloatArray, pc: PerceptionConfig) -> list[Obstacle]:
    """Rocks and craters of a cloud by the thesis pipeline, run in Open3D (RANSAC seeded from
    ``perception.seed``, as marted's own thesis pipeline is, so runs repeat)."""
    o3d.utility.random.seed(pc.seed)
    vox = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m)).voxel_down_sample(pc.voxel_m)
    v = np.asarray(vox.points)
    stride = pc.tile_m / 2.0
    x0, y0 = float(v[:, 0].min()), float(v[:, 1].min())
    ix = np.floor((v[:, 0] - x0) / stride).astype(np.int64)
    iy = np.floor((v[:, 1] - y0) / stride).astype(np.int64)
    candidate = np.zeros(v.shape[0], dtype=bool)
    centres: list[tuple[float, float]] = []
    planes: list[FloatArray] = []
    for i in range(-1, int(ix.max()) + 1):
        for j in range(-1, int(iy.max()) + 1):
            idx = np.nonzero((ix >= i) & (ix <= i + 1) & (iy >= j) & (iy <= j + 1))[0]
            if idx.size < 10:
                candidate[idx] = True
                continue
            model, inliers = vox.select_by_index(idx).segment_plane(pc.obstacle_height_m, 3, pc.ransac_iterations)
            plane = np.asarray(model, dtype=np.float64)
            plane = plane / np.linalg.norm(plane[:3]) * (1.0 if plane[2] >= 0 else -1.0)
            out = np.ones(idx.size, dtype=bool)
            out[np.asarray(inliers, dtype=np.int64)] = False
            candidate[idx[out]] = True
            centres.append((x0 + (i + 1) * stride, y0 + (j + 1) * stride))
            planes.append(plane)
    cand = vox.select_by_index(np.nonzero(candidate)[0])
    labels = np.asarray(cand.cluster_dbscan(eps=pc.cluster_distance_m, min_points=1))
    pts = np.asarray(cand.points)
    if not labels.size or not planes:
        return []
    tile_xy = np.asarray(centres)
    obstacles: list[Obstacle] = []
    for k in range(int(labels.max()) + 1):
        members = pts[labels == k]
        if members.shape[0] < pc.min_cluster_points:
            continue
        c = members.mean(axis=0)
        plane = planes[int(np.argmin(np.hypot(tile_xy[:, 0] - c[0], tile_xy[:, 1] - c[1])))]
        dist = members @ plane[:3] + plane[3]
        convex = float(dist.mean()) > 0.0
        size = float(np.max(members[:, :2].max(axis=0) - members[:, :2].min(axis=0)))
        height = float(dist.max()) if convex else float(-dist.min())
        obstacles.append(Obstacle("rock" if convex else "crater", float(c[0]), float(c[1]), size, height,
                                  int(members.shape[0])))
    return obstacles
