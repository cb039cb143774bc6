"""Single-scan localization against simulated ground truth (issue 4 scene) and its failure modes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.bench.cases_localization import (
    WRONG_CANDIDATE_M,
    Scene,
    campaign_config,
    run_campaign,
    sample_poses,
    summarize,
)
from marted.config import Config
from marted.localization import Fix, Localizer
from marted.messages import LidarScan, RangeCode


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene(campaign_config())


def _check_goals(s: dict[str, object], trials: int) -> None:
    assert s["trials"] == trials
    assert s["failed"] == 0, s["failure_reasons"]
    assert s["wrong_candidate"] == 0
    pos = s["position_mm"]
    yaw = s["yaw_deg"]
    assert isinstance(pos, dict) and isinstance(yaw, dict)
    assert pos["p95"] <= 10.0
    assert pos["p99.9"] <= 25.0
    assert yaw["p99"] <= 0.3


def test_thesis_protocol_20_poses_5_scans() -> None:
    # Every 5th pose lies in the start zone and is localized both as an initial fix and with a
    # yaw hint: 20 x 5 hinted scans plus 4 x 5 initial ones.
    trials = run_campaign(campaign_config(), poses=20, scans_per_pose=5, seed=2015)
    _check_goals(summarize(trials), 120)


def test_1000_random_poses_over_the_arena_and_all_headings() -> None:
    # Every 5th pose in the start zone, localized also as an initial fix: 1200 trials (about 2 s).
    trials = run_campaign(campaign_config(), poses=1000, scans_per_pose=1, seed=4)
    _check_goals(summarize(trials), 1200)


def test_scene_really_has_gap_pillar_and_dust(scene: Scene) -> None:
    rng = np.random.default_rng(0)
    # Looking at the entrance gap (left wall, x in [3, 4]) from (3.5, 1.0): no wall there.
    angles, ranges = scene.scan(np.array([3.5, 1.0, math.pi / 2]), rng)
    ahead = np.abs(angles) < math.radians(5)
    assert np.isnan(ranges[ahead]).mean() > 0.9
    # Looking at the pillar (x 5.10-5.40, y 0.06-0.36) along the right wall.
    angles, ranges = scene.scan(np.array([3.5, 0.21, 0.0]), rng)
    # The pose is the body's; the sensor sits lidar_forward_m ahead of it.
    sensor_x = 3.5 + scene.config.rover.lidar_forward_m
    assert np.nanmedian(ranges[np.abs(angles) < math.radians(1)]) == pytest.approx(5.10 - sensor_x, abs=0.03)
    # Dust: 2 % of beams, half lost (measurement error), half short spurious returns.
    clear = Scene(campaign_config().with_updates(sim={"lidar": {"dust_dropout": 0.0}}))
    body = np.array([3.7, 1.9, 0.0])
    lost = np.mean([np.isnan(scene.scan(body, rng)[1]).mean() - np.isnan(clear.scan(body, rng)[1]).mean()
                    for _ in range(20)])
    assert 0.005 < lost < 0.015


def test_every_candidate_is_reported_and_the_twins_score_alike(scene: Scene) -> None:
    rng = np.random.default_rng(5)
    body = np.array([2.5, 1.2, 0.4])
    angles, ranges = scene.scan(body, rng)
    fix = scene.localizer.fix(angles, ranges)  # neither start zone nor yaw hint
    assert not fix.ok and fix.reason.startswith("ambiguous")
    xs, ys, yaws = scene.sensor_truth(body)
    L, W = 7.38, 3.78
    truth = [c for c in fix.candidates if math.hypot(c.x_m - xs, c.y_m - ys) < 0.01]
    twin = [c for c in fix.candidates if math.hypot(c.x_m - (L - xs), c.y_m - (W - ys)) < 0.01]
    assert len(truth) == 1 and len(twin) == 1
    assert abs(math.remainder(twin[0].yaw_rad - yaws - math.pi, 2 * math.pi)) < 0.01
    assert truth[0].score == pytest.approx(twin[0].score, abs=0.02)
    assert fix.candidates[0].score >= fix.candidates[-1].score


@pytest.mark.parametrize("hint_error_deg", [-30.0, -15.0, 0.0, 15.0, 30.0])
@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 180.0, -90.0, 37.0])
def test_yaw_hint_picks_the_right_twin(scene: Scene, heading_deg: float, hint_error_deg: float) -> None:
    rng = np.random.default_rng(int(heading_deg * 10 + hint_error_deg) + 2000)
    body = np.array([4.0, 2.3, math.radians(heading_deg)])
    angles, ranges = scene.scan(body, rng)
    xs, ys, yaws = scene.sensor_truth(body)
    fix = scene.localizer.fix(angles, ranges, yaw_hint_rad=yaws + math.radians(hint_error_deg))
    assert fix.ok, fix.reason
    assert math.hypot(fix.x_m - xs, fix.y_m - ys) < 0.01


def test_a_yaw_hint_far_from_every_candidate_gives_no_fix(scene: Scene) -> None:
    rng = np.random.default_rng(6)
    body = np.array([4.0, 2.3, 0.0])
    angles, ranges = scene.scan(body, rng)
    fix = scene.localizer.fix(angles, ranges, yaw_hint_rad=math.radians(90.0))
    assert not fix.ok
    assert fix.reason == "no viable candidate within 45 deg of the yaw hint"
    assert len(fix.candidates) >= 2


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 180.0, -90.0])
def test_initial_fix_in_the_start_zone_at_cardinal_headings(scene: Scene, heading_deg: float) -> None:
    rng = np.random.default_rng(7)
    for body in sample_poses(scene.config, 10, rng, start_zone=True):
        body[2] = math.radians(heading_deg)
        angles, ranges = scene.scan(body, rng)
        xs, ys, _ = scene.sensor_truth(body)
        fix = scene.localizer.fix(angles, ranges, initial=True)
        assert fix.ok, fix.reason
        assert math.hypot(fix.x_m - xs, fix.y_m - ys) < WRONG_CANDIDATE_M / 10


def test_initial_fix_outside_the_start_zone_is_refused(scene: Scene) -> None:
    rng = np.random.default_rng(8)
    angles, ranges = scene.scan(np.array([3.7, 1.9, 0.3]), rng)
    fix = scene.localizer.fix(angles, ranges, initial=True)
    assert not fix.ok
    assert fix.reason == "no viable candidate has the rover in the start zone"


def test_covariance_matches_the_scatter_of_repeated_fixes(scene: Scene) -> None:
    rng = np.random.default_rng(9)
    body = np.array([2.0, 1.5, 0.8])
    xs, ys, yaws = scene.sensor_truth(body)
    fixes = [scene.localizer.fix(*scene.scan(body, rng), yaw_hint_rad=yaws) for _ in range(40)]
    assert all(f.ok for f in fixes)
    err = np.array([[f.x_m - xs, f.y_m - ys, f.yaw_rad - yaws] for f in fixes])
    sd_reported = np.sqrt(np.mean([np.diag(f.cov) for f in fixes], axis=0))
    sd_seen = err.std(axis=0)
    # The reported sigma includes the floor for map errors, so it bounds the scatter from above,
    # but not by more than the floor.
    floor = np.array([0.003, 0.003, math.radians(0.05)])
    assert (sd_seen <= sd_reported * 1.5).all()
    assert (sd_reported <= np.hypot(sd_seen * 2.0, floor * 1.01)).all()


def test_scan_message_input_uses_the_codes(scene: Scene) -> None:
    rng = np.random.default_rng(10)
    body = np.array([5.0, 2.0, 2.5])
    angles, ranges = scene.scan(body, rng)
    codes = np.where(np.isfinite(ranges), RangeCode.VALID, RangeCode.NO_OBJECT).astype(np.uint8)
    scan = LidarScan(0.0, 0, 0, float(angles[0]), float(angles[1] - angles[0]), np.nan_to_num(ranges), codes)
    xs, ys, yaws = scene.sensor_truth(body)
    fix = scene.localizer.fix_scan(scan, yaw_hint_rad=yaws)
    assert fix.ok and math.hypot(fix.x_m - xs, fix.y_m - ys) < 0.01
    # Codes that disagree in length with the ranges: a clean no fix.
    bad = LidarScan(0.0, 0, 0, float(angles[0]), float(angles[1] - angles[0]), ranges, codes[:-1])
    assert scene.localizer.fix_scan(bad).reason == "wrong length: (1081,) ranges but (1080,) codes"


# -- no fix, never an exception ---------------------------------------------------------------


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    c = Config()
    return Localizer(c.rover, c.arena, c.localization)


def _angles(n: int = 1081) -> np.ndarray:
    return (np.arange(n) - 540) * 2 * math.pi / 1440


def _no_fix(fix: Fix, reason: str) -> None:
    assert isinstance(fix, Fix)
    assert not fix.ok
    assert fix.reason == reason
    assert math.isnan(fix.x_m) and math.isnan(fix.yaw_rad)


def test_all_invalid_scan(localizer: Localizer) -> None:
    _no_fix(localizer.fix(_angles(), np.full(1081, np.nan)), "no valid returns")
    _no_fix(localizer.fix(_angles(), np.zeros(1081)), "no valid returns")


def test_too_few_wall_points(localizer: Localizer) -> None:
    ranges = np.full(1081, np.nan)
    ranges[500:510] = 2.0
    _no_fix(localizer.fix(_angles(), ranges), "too few wall points: 10 valid returns")


def test_one_wall_only_is_not_enough(scene: Scene) -> None:
    rng = np.random.default_rng(11)
    angles, ranges = scene.scan(np.array([3.7, 1.9, 0.0]), rng)
    keep = np.abs(angles) < math.radians(15)  # the far wall straight ahead, nothing else
    fix = scene.localizer.fix(angles, np.where(keep, ranges, np.nan), yaw_hint_rad=0.0)
    assert not fix.ok
    assert fix.reason.startswith("too few wall points: best candidate has")


def test_nan_angles_and_wrong_lengths(localizer: Localizer) -> None:
    a = _angles()
    a[3] = np.nan
    _no_fix(localizer.fix(a, np.ones(1081)), "angles must be finite")
    _no_fix(localizer.fix(_angles(), np.ones(1080)), "wrong length: (1081,) angles but (1080,) ranges")
    _no_fix(localizer.fix(_angles()[::-1], np.ones(1081)), "angles must increase (scan order)")
    _no_fix(localizer.fix(_angles(), np.ones((1081, 1))), "wrong length: (1081,) angles but (1081, 1) ranges")
    _no_fix(localizer.fix(_angles(), ["x"] * 1081), "not numeric: could not convert string to float: 'x'")
    _no_fix(localizer.fix(_angles(), np.ones(1081), yaw_hint_rad=math.nan), "yaw hint must be finite (got nan)")


def test_garbage_ranges_never_raise(localizer: Localizer) -> None:
    rng = np.random.default_rng(12)
    for _ in range(20):
        ranges = rng.uniform(-5, 20, 1081)
        ranges[rng.random(1081) < 0.2] = np.nan
        ranges[rng.random(1081) < 0.05] = np.inf
        fix = localizer.fix(_angles(), ranges, yaw_hint_rad=0.0)
        assert isinstance(fix, Fix)
        assert fix.ok or fix.reason


# -- beyond the level scan of the issue: tilt, and a pillar posing as an end wall -----------------


def test_unstabilized_tilt_never_gives_a_wrong_candidate(scene: Scene) -> None:
    """Scan plane tilted up to 2 deg (no gimbal levelling): beams pass over far walls, so some
    scans lose an axis. Those must end as a clean no fix, never as a confident wrong pose."""
    from marted.sim.lidar_model import sensor_pose, simulate_scan, step_angles_rad

    config = scene.config
    rng = np.random.default_rng(13)
    failed = 0
    for body in sample_poses(config, 300, rng):
        roll, pitch = np.radians(rng.uniform(-2.0, 2.0, 2))
        R, p = sensor_pose(body[0], body[1], 0.0, roll, pitch, body[2], 0.0, 0.0, config.rover)
        ranges, _ = simulate_scan(scene.world, R, p, rng, config.sim.lidar)
        hint = body[2] + math.radians(rng.uniform(-30, 30))
        fix = scene.localizer.fix(step_angles_rad(), ranges, yaw_hint_rad=hint)
        if not fix.ok:
            failed += 1
            assert fix.reason.startswith("too few wall points"), fix.reason
            continue
        # The thesis's own success criterion (75 mm); the bin behind the start wall can stand in
        # for it when a beam passes over the wall, 5 cm further out.
        assert math.hypot(fix.x_m - p[0], fix.y_m - p[1]) < 0.075
        assert abs(math.degrees(math.remainder(fix.yaw_rad - body[2], 2 * math.pi))) < 0.5
    assert failed <= 6  # about 1 %


def test_a_pillar_face_cannot_stand_in_for_an_end_wall(scene: Scene) -> None:
    rng = np.random.default_rng(14)
    body = np.array([3.0, 1.0, -0.05])  # looking along the right wall toward the pillar
    angles, ranges = scene.scan(body, rng)
    xs, ys, yaws = scene.sensor_truth(body)
    ok = scene.localizer.fix(angles, ranges, yaw_hint_rad=yaws)
    assert ok.ok and math.hypot(ok.x_m - xs, ok.y_m - ys) < 0.01
    # Remove every return of the start and far walls: only the side walls and the pillar are left.
    qx = xs + ranges * np.cos(angles + yaws)
    ends = (qx < 0.02) | (qx > 7.36)
    fix = scene.localizer.fix(angles, np.where(ends, np.nan, ranges), yaw_hint_rad=yaws)
    assert not fix.ok
    assert fix.reason.startswith("too few wall points: best candidate has")


def test_localization_config_is_checked() -> None:
    from marted.config import ConfigError

    with pytest.raises(ConfigError, match="needs min_range_m < max_range_m"):
        Config().with_updates(localization={"min_range_m": 13.0})
    with pytest.raises(ConfigError, match="needs coarse_tolerance_m >= inlier_tolerance_m"):
        Config().with_updates(localization={"coarse_tolerance_m": 0.01})
    with pytest.raises(ConfigError, match="viable_score_ratio"):
        Config().with_updates(localization={"viable_score_ratio": 0.5})
