"""The perception bench cases on a bare cloud: the cloud, the detection it times, the Open3D peer."""

from __future__ import annotations

import math
import sys

import pytest

from marted.bench import run_cases
from marted.bench.cases_perception import CLOUD_POINTS, bench_cloud
from marted.perception.detect import detect


def test_bench_cloud_is_an_unordered_cloud_the_detector_reads() -> None:
    cloud, scene = bench_cloud()
    assert cloud.shape == (CLOUD_POINTS, 3)
    # Shuffled: consecutive returns are not neighbours along a scan.
    steps = (abs(cloud[1:] - cloud[:-1]).sum(axis=1) < 0.02).mean()
    assert steps < 0.05
    det = detect(cloud, scene.config.perception, scene.sweep.sensor_xyz_m(), scene.region)
    t = scene.truth[0]
    assert any(o.kind == "crater" and math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) < t.size_m / 2 for o in det.obstacles)
    assert det.rocks == ()


def test_open3d_peer_skips_with_a_reason_when_open3d_is_missing(monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d raises ImportError
    assert run_cases(["perception.vs_open3d.ratio"], None) == 0
    out = capsys.readouterr().out
    assert "perception.vs_open3d.ratio" in out and "skipped: open3d is not installed" in out


def test_open3d_thesis_pipeline_finds_a_large_rock_and_loses_the_far_crater() -> None:
    o3d = pytest.importorskip("open3d")
    from marted.bench.cases_perception import shuffled_cloud
    from marted.bench.peers.open3d_thesis import open3d_thesis
    from marted.bench.perception_scenes import thesis_scene
    from marted.perception.result import crop_cloud

    for kind, size, found in (("rock", 0.150, True), ("crater", 0.150, False)):
        s = thesis_scene(kind, size, 2.5 if kind == "crater" else 1.5, 1)
        pc = s.config.perception
        pts, _ = crop_cloud(shuffled_cloud(s), s.sweep.sensor_xyz_m(), pc.max_range_m, s.region)
        t = s.truth[0]
        obstacles = open3d_thesis(o3d, pts, pc)
        hit = any(o.kind == kind and math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= max(0.1, t.size_m / 2)
                  for o in obstacles)
        assert hit == found, (kind, obstacles)
