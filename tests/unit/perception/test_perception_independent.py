"""The default detector on clouds from the independent generator (tools/independent_clouds.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from marted.config import Config
from marted.perception.detect import detect

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))
from independent_clouds import SENSOR_HEIGHT_M, campaign_scene, render

SENSOR = (0.0, 0.0, SENSOR_HEIGHT_M)


def _found(truth: object, det: object) -> bool:
    tol = max(0.1, truth.size_m / 2)  # type: ignore[attr-defined]
    return any(o.kind == truth.kind and math.hypot(o.x_m - truth.x_m, o.y_m - truth.y_m) <= tol  # type: ignore
               for o in det.obstacles)  # type: ignore[attr-defined]


def test_a_far_crater_shown_by_its_rim_shadow_and_three_low_returns_is_found() -> None:
    # Seed 201, rough ground: a 369 x 113 mm crater 2.88 m out shows its far wall in three
    # returns below the ground (fewer than min_cluster_points) behind its near rim's shadow.
    truth = campaign_scene(201, "rough")
    cloud = render(truth, "rough", 201)[0]
    det = detect(cloud, Config().perception, SENSOR)
    crater = next(t for t in truth if t.kind == "crater" and abs(t.size_m - 0.369) < 0.001)
    assert _found(crater, det)
    craters = [o for o in det.obstacles if o.kind == "crater"
               and math.hypot(o.x_m - crater.x_m, o.y_m - crater.y_m) <= crater.size_m / 2]
    # Hidden behind its rim the bowl gives no depth: it is reported as deep as the rules allow.
    assert craters and craters[0].height_m >= Config().perception.hidden_crater_depth_m
    for o in det.obstacles:
        assert any(math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= t.size_m / 2 + 0.15 for t in truth)


@pytest.mark.parametrize("seed", [201, 202])
def test_no_false_obstacle_on_rough_ground_without_obstacles(seed: int) -> None:
    cloud = render([], "rough", seed + 50_000)[0]
    assert detect(cloud, Config().perception, SENSOR).obstacles == ()


def test_a_read_only_cloud_and_integer_sensor_give_the_same_detection() -> None:
    truth = campaign_scene(201, "rough")
    cloud = render(truth, "rough", 201)[0]
    frozen = np.frombuffer(cloud.tobytes(), dtype=np.float64).reshape(cloud.shape)
    assert not frozen.flags.writeable
    pc = Config().perception
    a = detect(cloud, pc, SENSOR)
    b = detect(frozen, pc, (0, 0, SENSOR_HEIGHT_M))
    assert a.obstacles == b.obstacles
