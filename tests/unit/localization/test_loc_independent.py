"""Localization on scans from the independent generator (tools/independent_scans.py, issue 18)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from marted.config import ArenaConfig, Config, LocalizationConfig, RoverConfig
from marted.localization import Localizer, PosePrior
from marted.messages import LidarScan, RangeCode

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))
import independent_scans as gen
import localization_independent as campaign


def _sections(config: Config) -> tuple[RoverConfig, ArenaConfig, LocalizationConfig]:
    return config.rover, config.arena, config.localization


@pytest.fixture(scope="module")
def localizer() -> Localizer:
    return Localizer(*_sections(Config()))


def _failing_case_scan(seed: int = 1) -> tuple[np.ndarray, tuple[float, float, float]]:
    scene, pose = gen.failing_case_scene()
    return gen.simulate(scene, *pose, np.random.default_rng(seed)), pose


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_hall_wall_behind_an_end_wall_gap_is_not_taken_for_the_end_wall(localizer: Localizer, seed: int) -> None:
    # Issue 18: sensor at x = 6.83 (0.55 m from the mining-end wall) facing 31 deg, a 1 m gap in
    # that wall ahead and the hall's wall 2.5 m behind it; the hint was 31.7 deg and the answer
    # used to be x = 4.33 with ok: true.
    ranges, (x, y, yaw) = _failing_case_scan(seed)
    fix = localizer.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=math.radians(31.7))
    assert fix.ok, fix.reason
    assert math.hypot(fix.x_m - x, fix.y_m - y) < 0.005
    assert abs(math.degrees(fix.yaw_rad - yaw)) < 0.1
    assert fix.confidence >= 0.9
    # The hall's wall taken as the end wall is a candidate, but far weaker on the whole scan.
    shifted = [c for c in fix.candidates if abs(c.x_m - (x - 2.5)) < 0.05 and abs(c.yaw_rad - yaw) < 0.05]
    assert shifted and shifted[0].evidence < fix.candidates[0].evidence - 100.0


def test_a_known_opening_from_the_config_is_expected(localizer: Localizer) -> None:
    scene, (x, y, yaw) = gen.failing_case_scene()
    ranges = gen.simulate(scene, x, y, yaw, np.random.default_rng(7))
    u0, u1 = scene.notes["openings"]["far"][0]  # type: ignore[index]
    opening = {"wall": "far", "from_m": u0, "to_m": u1}
    known = Localizer(*_sections(Config().with_updates(arena={"openings": [opening]})))
    a = localizer.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=yaw)
    b = known.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=yaw)
    assert a.ok and b.ok
    assert math.hypot(b.x_m - x, b.y_m - y) < 0.005
    # Returns through a known opening cost nothing: more evidence for the true pose.
    assert b.candidates[0].evidence > a.candidates[0].evidence


def test_prior_rejects_far_candidates_and_the_tracked_fix_falls_back_to_the_hint(localizer: Localizer) -> None:
    ranges, (x, y, yaw) = _failing_case_scan(3)
    good = localizer.fix(gen.ANGLES_RAD, ranges, prior=PosePrior(x + 0.1, y - 0.1, yaw + 0.05, 0.2))
    assert good.ok and math.hypot(good.x_m - x, good.y_m - y) < 0.005
    # A prior 2.5 m off (the hall-wall pose) with a tight sigma admits no well-supported pose.
    off = PosePrior(x - 2.5, y, yaw, 0.1)
    bad = localizer.fix(gen.ANGLES_RAD, ranges, prior=off)
    assert not bad.ok and bad.reason.startswith("no viable candidate within")
    codes = np.where(np.isfinite(ranges), RangeCode.VALID, RangeCode.NO_OBJECT).astype(np.uint8)
    a = gen.ANGLES_RAD
    scan = LidarScan(0.0, 0, 0, float(a[0]), float(a[1] - a[0]), np.nan_to_num(ranges), codes)
    tracked = localizer.fix_tracked(scan, yaw, off)
    assert tracked.ok and math.hypot(tracked.x_m - x, tracked.y_m - y) < 0.005


def test_every_answer_carries_a_confidence(localizer: Localizer) -> None:
    ranges, (_x, _y, yaw) = _failing_case_scan(4)
    fix = localizer.fix(gen.ANGLES_RAD, ranges)  # no hint: the 180 deg twin is as good
    assert not fix.ok and fix.reason.startswith("ambiguous")
    assert 0.0 <= fix.confidence < 0.5
    strict = Localizer(*_sections(Config().with_updates(localization={"min_fix_confidence": 1.0})))
    hinted = strict.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=yaw)
    assert hinted.ok == (hinted.confidence >= 1.0)


def test_independent_campaign_200_scans() -> None:
    # Seeds outside the tuning range (0..7999): 200 scans, each with a yaw hint and with a prior.
    s = campaign.summarize(campaign.run(range(200000, 200200)))
    assert s["wrong_fixes_accepted"] == 0, s["wrong_seeds"]
    assert s["refusals_hint"] <= 1, s["refused_seeds_hint"]
    assert s["refusals_prior"] == 0, s["refused_seeds_prior"]
    pos, yaw = s["position_mm"], s["yaw_deg"]
    assert isinstance(pos, dict) and isinstance(yaw, dict)
    assert pos["p95"] <= 3.0
    assert yaw["p99"] <= 0.1


def test_generator_scenes_have_their_disturbances() -> None:
    scene, (x, y, yaw) = gen.failing_case_scene()
    ranges = gen.simulate(scene, x, y, yaw, np.random.default_rng(0))
    ahead = np.abs(gen.ANGLES_RAD) < math.radians(10)
    # Through the gap the hall's wall, 2.5 m behind the end wall, answers.
    q = x + ranges[ahead] * np.cos(gen.ANGLES_RAD[ahead] + yaw)
    assert np.nanmedian(q) == pytest.approx(gen.L_M + 2.5, abs=0.05)
    kinds = {"gap": 0, "missing_end": 0}
    for seed in range(200):
        notes = gen.random_scene(np.random.default_rng(seed)).notes
        for k in kinds:
            kinds[k] += k in notes
    assert kinds["gap"] > 80 and kinds["missing_end"] > 20
