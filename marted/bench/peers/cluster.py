"""Euclidean clustering (thesis section 4.2, PCL's EuclideanClusterExtraction).

Two points belong to one cluster when a chain of points links them with every link at most
``distance_m`` long. Instead of a k-d tree the points are hashed into cubes of side
``distance_m``: any neighbour within the distance lies in one of the 27 cubes around a point,
found by binary search in the sorted keys, and links are merged with union-find. Cost is
O(N log N) and independent of how the points are spread.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from marted.messages import FloatArray
from marted.perception.result import PerceptionError


@njit(cache=True, nogil=True)
def _find(parent: np.ndarray, i: int) -> int:
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@njit(cache=True, nogil=True)
def _cluster(points: np.ndarray, distance: float) -> np.ndarray:
    n = points.shape[0]
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return labels
    cells = np.floor(points / distance).astype(np.int64)
    lo0, lo1, lo2 = cells[:, 0].min() - 1, cells[:, 1].min() - 1, cells[:, 2].min() - 1
    s1 = cells[:, 1].max() - lo1 + 2
    s2 = cells[:, 2].max() - lo2 + 2
    keys = ((cells[:, 0] - lo0) * s1 + (cells[:, 1] - lo1)) * s2 + (cells[:, 2] - lo2)
    order = np.argsort(keys)
    sk = keys[order]
    parent = np.arange(n)
    d2 = distance * distance
    for a in range(n):
        i = order[a]
        ci0, ci1, ci2 = cells[i, 0] - lo0, cells[i, 1] - lo1, cells[i, 2] - lo2
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    k = ((ci0 + dx) * s1 + (ci1 + dy)) * s2 + (ci2 + dz)
                    lo = np.searchsorted(sk, k)
                    b = lo
                    while b < n and sk[b] == k:
                        j = order[b]
                        if j > i:
                            ex = points[i, 0] - points[j, 0]
                            ey = points[i, 1] - points[j, 1]
                            ez = points[i, 2] - points[j, 2]
                            if ex * ex + ey * ey + ez * ez <= d2:
                                ri = _find(parent, i)
                                rj = _find(parent, j)
                                if ri != rj:
                                    parent[max(ri, rj)] = min(ri, rj)
                        b += 1
    nxt = 0
    root_label = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        r = _find(parent, i)
        if root_label[r] < 0:
            root_label[r] = nxt
            nxt += 1
        labels[i] = root_label[r]
    return labels


def euclidean_clusters(points_m: FloatArray, distance_m: float) -> np.ndarray:
    """Cluster label (0, 1, ...) of every point; labels are numbered in order of first point."""
    if not distance_m > 0:
        raise PerceptionError(f"cluster distance must be positive (got {distance_m})")
    pts = np.ascontiguousarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PerceptionError(f"clustering needs an N x 3 array (got shape {pts.shape})")
    return np.asarray(_cluster(pts, float(distance_m)))
