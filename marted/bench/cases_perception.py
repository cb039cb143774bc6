"""Obstacle detection bench cases: marted's detector on a full sweep and on a bare cloud, the
thesis pipeline (section 4.2) beside it, and the thesis pipeline in Open3D on the same clouds in
the same run (``perception.vs_open3d.*``: medians, their ratio, and found / missed / false
obstacles against the simulated truth for both). The scenes are
:mod:`marted.bench.perception_scenes`' (thesis section 4.3: sensor 0.35 m, undulating terrain).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from functools import lru_cache

import numpy as np

from marted.bench import BenchCase, BenchSkipped
from marted.bench.peers.thesis_detector import detect_by_method, detect_sweep_by_method
from marted.bench.perception_scenes import (
    THESIS_CRATER,
    THESIS_ROCK_HEIGHTS_M,
    Scene,
    detected_tolerance_m,
    layout_scene,
    thesis_scene,
)
from marted.messages import FloatArray, Obstacle
from marted.perception.detect import detect
from marted.perception.result import crop_cloud


def _setup_sweep(method: str) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        from marted.arena import ArenaMap
        from marted.perception.grid import arena_grid, mark_detection

        scene = layout_scene(3)  # the daemon's sweep (config.sass): about 91 000 points
        n = int(np.isfinite(scene.sweep.ranges_m).sum())
        if n < 90_000:
            raise RuntimeError(f"bench sweep has only {n} points; it must have at least 90 000")
        pc = scene.config.perception
        base = arena_grid(ArenaMap.from_config(scene.config.arena), pc.grid_resolution_m)

        def run() -> object:
            det = detect_sweep_by_method(method, scene.sweep, pc, scene.region)
            return mark_detection(base, det)

        run()  # JIT warm-up
        return run

    return setup


CLOUD_POINTS = 46_000


def shuffled_cloud(scene: Scene, points: int = CLOUD_POINTS, seed: int = 0) -> FloatArray:
    """``points`` returns of a scene's sweep in random order (no sweep order survives)."""
    cloud = scene.sweep.cloud()
    if cloud.shape[0] < points:
        raise RuntimeError(f"bench cloud has only {cloud.shape[0]} points; it needs {points}")
    rng = np.random.default_rng(seed)
    return np.ascontiguousarray(cloud[rng.permutation(cloud.shape[0])[:points]])


def bench_cloud() -> tuple[FloatArray, Scene]:
    """A shuffled N x 3 cloud (no sweep order): ``CLOUD_POINTS`` returns drawn from the thesis
    test's sweep of a 475 mm crater 2.5 m ahead, seed 1 (walls included: the detector's region
    leaves them out), and the scene it came from."""
    scene = thesis_scene("crater", THESIS_CRATER[1], 2.5, 1)
    return shuffled_cloud(scene), scene


def _setup_cloud(method: str) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        cloud, scene = bench_cloud()
        pc = scene.config.perception
        sensor = scene.sweep.sensor_xyz_m()

        def run() -> object:
            return detect_by_method(method, cloud, pc, sensor, scene.region)

        run()
        return run

    return setup


# The peer comparison's clouds: the thesis test (section 4.3) at 1.5 and 2.5 m, every rock and
# the crater, two terrain seeds each, as shuffled 46 000-point clouds.
PEER_SEEDS = (1, 2)
PEER_DISTANCES_M = (1.5, 2.5)
PEER_REPEATS = 5


def _found(obstacles: Sequence[Obstacle], scene: Scene) -> tuple[int, int]:
    """(truths found, false obstacles): found when an obstacle of its kind is centred within
    its radius (100 mm at least); false when further than radius + 0.15 m from every truth."""
    found = sum(any(o.kind == t.kind and math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= detected_tolerance_m(t)
                    for o in obstacles) for t in scene.truth)
    false = sum(1 for o in obstacles
                if not any(math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= t.size_m / 2 + 0.15 for t in scene.truth))
    return found, false


@lru_cache(maxsize=1)
def peer_run() -> dict[str, list[float]]:
    """marted's detector and Open3D's thesis pipeline on the same clouds, interleaved: per-cloud
    median times (ms), their ratio, and the truths found / missed and false obstacles of each."""
    try:
        import open3d as o3d
    except ImportError:
        raise BenchSkipped("open3d is not installed (the test extra has it: bash tools/setup.sh)") from None
    clouds: list[tuple[FloatArray, Scene]] = []
    for seed in PEER_SEEDS:
        for d in PEER_DISTANCES_M:
            for kind, size in [("rock", h) for h in THESIS_ROCK_HEIGHTS_M] + [("crater", THESIS_CRATER[1])]:
                scene = thesis_scene(kind, size, d, seed)
                pc = scene.config.perception
                # Both get the same input: the returns inside the detection region and range.
                pts, _ = crop_cloud(shuffled_cloud(scene, seed=seed), scene.sweep.sensor_xyz_m(), pc.max_range_m,
                                    scene.region)
                clouds.append((np.ascontiguousarray(pts), scene))
    out: dict[str, list[float]] = {k: [] for k in ("marted", "open3d", "ratio")}
    score = {"marted": [0, 0, 0], "open3d": [0, 0, 0]}  # found, missed, false
    for pts, scene in clouds:
        pc = scene.config.perception
        sensor = scene.sweep.sensor_xyz_m()
        runs: dict[str, Callable[[], list[Obstacle]]] = {
            "marted": lambda: list(detect(pts, pc, sensor, scene.region).obstacles),  # noqa: B023
            "open3d": lambda: _open3d(o3d, pts, pc),  # noqa: B023
        }
        times: dict[str, list[float]] = {k: [] for k in runs}
        for name, fn in runs.items():
            found, false = _found(fn(), scene)  # untimed first call: caches, compilation
            score[name][0] += found
            score[name][1] += len(scene.truth) - found
            score[name][2] += false
        for _ in range(PEER_REPEATS):
            for name, fn in runs.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(1e3 * (time.perf_counter() - t0))
        for name in runs:
            out[name].append(float(np.median(times[name])))
        out["ratio"].append(out["marted"][-1] / out["open3d"][-1])
    for name, (found, missed, false) in score.items():
        out[f"{name}_found"] = [float(found)]
        out[f"{name}_missed"] = [float(missed)]
        out[f"{name}_false"] = [float(false)]
    return out


def _open3d(o3d: object, pts: FloatArray, pc: object) -> list[Obstacle]:
    from marted.bench.peers.open3d_thesis import open3d_thesis

    return open3d_thesis(o3d, pts, pc)  # type: ignore[arg-type]


def _peer(key: str) -> Callable[[], Callable[[], list[float]]]:
    def setup() -> Callable[[], list[float]]:
        samples = peer_run()[key]
        return lambda: samples

    return setup


_PEER_NOTE = (f"{len(PEER_SEEDS) * len(PEER_DISTANCES_M) * 4} shuffled thesis-test clouds (rocks 85/115/150 mm, "
              "crater 475 mm, at 1.5 and 2.5 m)")
CASES: list[BenchCase] = [
    BenchCase("perception.detect_cloud", "ms", _setup_cloud("default"), repeats=50, goal=5.8,
              note=f"default pipeline, one shuffled {CLOUD_POINTS}-point cloud (no sweep order, about 35 000 on "
                   "the arena floor), crater at 2.5 m"),
    BenchCase("perception.detect_cloud_thesis", "ms", _setup_cloud("thesis"), repeats=20,
              note="marted's thesis pipeline on the same cloud"),
    BenchCase("perception.vs_open3d.marted", "ms", _peer("marted"), samples=True,
              note=f"marted's detector, per-cloud median: {_PEER_NOTE}"),
    BenchCase("perception.vs_open3d.open3d", "ms", _peer("open3d"), samples=True,
              note="the thesis pipeline in Open3D (voxel grid, RANSAC per 1 m tile, DBSCAN), same clouds, same run"),
    BenchCase("perception.vs_open3d.ratio", "x", _peer("ratio"), samples=True, goal=0.5,
              note="marted / Open3D time per cloud (goal: at most half)"),
    *[BenchCase(f"perception.vs_open3d.{who}_{what}", "n", _peer(f"{who}_{what}"), samples=True,
                note=f"{who}: obstacles {what} over the clouds (truth: the simulated obstacle)")
      for who in ("marted", "open3d") for what in ("found", "missed", "false")],
    BenchCase("perception.detect_sweep", "ms", _setup_sweep("default"), repeats=50, goal=15.0,
              note="default pipeline, the configured 100-scan sweep (>= 90 000 points): assembly, detection, grid"),
    BenchCase("perception.detect_sweep_thesis", "ms", _setup_sweep("thesis"), repeats=20,
              note="thesis pipeline (voxel, RANSAC tiles, Euclidean clusters) on the same sweep"),
]
