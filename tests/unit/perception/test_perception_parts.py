"""Voxel grid, Euclidean clustering, RANSAC tiles and the ground surface (pure, synthetic data)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from marted.bench.peers.cluster import euclidean_clusters
from marted.bench.peers.ransac_tiles import ransac_tiles
from marted.bench.peers.voxel import voxel_downsample
from marted.perception.ground import surface_from_blocks
from marted.perception.result import PerceptionError


def test_voxel_averages_points_per_cube() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.06, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    out, counts = voxel_downsample(pts, 0.05)
    assert out.shape == (3, 3)
    rows = {tuple(np.round(r, 6)): int(c) for r, c in zip(out, counts, strict=True)}
    assert rows[(0.02, 0.015, 0.025)] == 2
    assert rows[(0.06, 0.0, 0.0)] == 1
    assert rows[(-0.01, 0.0, 0.0)] == 1


def test_voxel_keeps_at_most_one_point_per_cube_and_the_mean() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (20_000, 3))
    out, counts = voxel_downsample(pts, 0.1)
    assert counts.sum() == pts.shape[0]
    cells = np.floor(out / 0.1).astype(int)
    assert len({tuple(c) for c in cells}) == out.shape[0]  # every centroid in its own cube
    assert np.allclose((out * counts[:, None]).sum(axis=0), pts.sum(axis=0))


def test_voxel_rejects_bad_size() -> None:
    with pytest.raises(PerceptionError, match="voxel size must be positive"):
        voxel_downsample(np.zeros((3, 3)), 0.0)


def test_euclidean_clusters_match_brute_force_linkage() -> None:
    rng = np.random.default_rng(7)
    centres = rng.uniform(0, 3, (12, 3))
    pts = np.concatenate([c + 0.04 * rng.standard_normal((30, 3)) for c in centres]
                         + [rng.uniform(0, 3, (80, 3))])
    labels = euclidean_clusters(pts, 0.1)
    pairs = cKDTree(pts).query_pairs(0.1, output_type="ndarray")
    from scipy.sparse import coo_matrix

    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts)))
    n, ref = connected_components(graph, directed=False)
    assert labels.max() + 1 == n
    # Same partition: each of our labels maps to exactly one reference label and back.
    assert len(set(zip(labels.tolist(), ref.tolist(), strict=True))) == n


def test_euclidean_clusters_chain_and_gap() -> None:
    chain = np.stack([np.arange(10) * 0.09, np.zeros(10), np.zeros(10)], axis=1)
    far = chain + np.array([0.0, 0.11, 0.0])  # 110 mm away: a separate cluster
    labels = euclidean_clusters(np.concatenate([chain, far]), 0.1)
    assert set(labels[:10]) == {0} and set(labels[10:]) == {1}
    assert euclidean_clusters(np.zeros((0, 3)), 0.1).shape == (0,)
    with pytest.raises(PerceptionError, match="N x 3"):
        euclidean_clusters(np.zeros((4, 2)), 0.1)


def _plane_cloud(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    xy = rng.uniform(0, 3, (n, 2))
    z = 0.03 * xy[:, 0] - 0.02 * xy[:, 1] + 0.005 * rng.standard_normal(n)
    return np.column_stack([xy, z])


def test_ransac_tiles_find_the_ground_and_leave_the_rock() -> None:
    rng = np.random.default_rng(3)
    ground = _plane_cloud(rng)
    rock = np.column_stack([1.5 + 0.05 * rng.standard_normal((60, 2)), 0.04 + 0.15 * rng.uniform(0.6, 1, 60)])
    pts = np.concatenate([ground, rock])
    tiles, candidate = ransac_tiles(pts, 1.0, 0.075, 100, seed=5)
    assert tiles.valid.any()
    # Every valid plane is the true one: normal ~ (-0.03, 0.02, 1) normalised.
    n_true = np.array([-0.03, 0.02, 1.0]) / np.linalg.norm([-0.03, 0.02, 1.0])
    normals = tiles.planes[tiles.valid][:, :3]
    assert np.all(normals @ n_true > 0.999)
    assert candidate[len(ground):].mean() > 0.9  # the rock survives
    assert candidate[:len(ground)].mean() < 0.01  # the ground goes


def test_ransac_tiles_repeat_with_the_seed() -> None:
    pts = _plane_cloud(np.random.default_rng(4))
    a = ransac_tiles(pts, 1.0, 0.01, 20, seed=11)
    b = ransac_tiles(pts, 1.0, 0.01, 20, seed=11)
    c = ransac_tiles(pts, 1.0, 0.01, 20, seed=12)
    assert np.array_equal(a[0].planes, b[0].planes) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0].planes, c[0].planes)


def test_surface_follows_undulation_and_ignores_obstacle_blocks() -> None:
    nb = 30
    u = np.arange(nb) * 0.2
    X, Y = np.meshgrid(u, u, indexing="ij")
    truth = 0.02 * np.sin(2 * np.pi * X / 1.2) * np.cos(2 * np.pi * Y / 1.5)
    z = truth.copy()
    z[10:12, 10:12] += 0.15  # a rock on four blocks
    z[20:22, 5:8] -= 0.12  # a crater floor
    valid = np.ones_like(z, dtype=bool)
    valid[3:6, 20:24] = False  # a hole in the data
    G, support = surface_from_blocks(z, valid, 2, 0.03, 0.0, 0.25)
    assert support > 0.9 * nb * nb
    err = np.abs(G - truth)
    assert err[10:12, 10:12].max() < 0.012
    assert err[20:22, 5:8].max() < 0.012
    assert np.percentile(err, 95) < 0.008
    assert np.isfinite(G).all()


def test_surface_reports_no_support_far_from_expected_level() -> None:
    z = np.full((10, 10), 1.5)
    G, support = surface_from_blocks(z, np.ones_like(z, dtype=bool), 2, 0.03, 0.0, 0.25)
    assert support == 0 and np.isnan(G).all()
