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


def test_a_prior_far_off_cannot_pull_the_fix_to_it(localizer: Localizer) -> None:
    ranges, (x, y, yaw) = _failing_case_scan(3)
    good = localizer.fix(gen.ANGLES_RAD, ranges, prior=PosePrior(x + 0.1, y - 0.1, yaw + 0.05, 0.2))
    assert good.ok and math.hypot(good.x_m - x, good.y_m - y) < 0.005
    # A prior 2.5 m off (at the hall-wall pose) with a tight sigma has no candidate within its
    # gate: its yaw alone breaks the symmetry, and the fix is the true pose, not the prior's.
    off = PosePrior(x - 2.5, y, yaw, 0.1)
    fix = localizer.fix(gen.ANGLES_RAD, ranges, prior=off)
    assert fix.ok and math.hypot(fix.x_m - x, fix.y_m - y) < 0.005
    codes = np.where(np.isfinite(ranges), RangeCode.VALID, RangeCode.NO_OBJECT).astype(np.uint8)
    a = gen.ANGLES_RAD
    scan = LidarScan(0.0, 0, 0, float(a[0]), float(a[1] - a[0]), np.nan_to_num(ranges), codes)
    tracked = localizer.fix_tracked(scan, yaw, off)
    assert tracked.ok and math.hypot(tracked.x_m - x, tracked.y_m - y) < 0.005
    # With the prior's yaw 180 deg off as well, the fix follows that yaw to the twin (as a yaw
    # hint would): the tracker's own gate, not the localizer, catches a prior that wrong.
    twin = localizer.fix(gen.ANGLES_RAD, ranges, prior=PosePrior(x - 2.5, y, yaw + math.pi, 0.1))
    assert not twin.ok or math.hypot(twin.x_m - (gen.L_M - x), twin.y_m - (gen.W_M - y)) < 0.01


def _missing_end_scene(hall_m: float, pillar: bool) -> gen.Scene:
    """The start end of the right wall missing (2.6 m) with the hall wall ``hall_m`` behind it, a
    1.2 m gap in the left wall and optionally a pillar in the start wall's left corner: seen from
    near the start wall, the hall is as good a right wall as the real left wall is a left one."""
    scene = gen.Scene(gen.arena_walls({"right": [(0.0, 2.6)], "left": [(1.4, 2.6)]}))
    gen._hall_behind("right", hall_m - gen.WALL_THICKNESS_M, scene)
    if pillar:
        scene.segments += [(0.0, 2.9, 0.3, 2.9), (0.3, 2.9, 0.3, 3.2), (0.3, 3.2, 0.0, 3.2)]
    return scene


@pytest.mark.parametrize("hall_m", [0.8, 1.3, 2.0])
@pytest.mark.parametrize("pillar", [False, True])
def test_a_hall_behind_a_missing_wall_end_is_never_taken_for_the_wall(localizer: Localizer, hall_m: float,
                                                                       pillar: bool) -> None:
    x, y, yaw = 0.26, 1.82, math.radians(170.0)
    for seed in range(4):
        ranges = gen.simulate(_missing_end_scene(hall_m, pillar), x, y, yaw, np.random.default_rng(seed))
        fix = localizer.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=yaw - math.radians(10.0))
        # A refusal is allowed (the pillar can hide what tells the two apart); a wrong fix is not.
        assert not fix.ok or math.hypot(fix.x_m - x, fix.y_m - y) < 0.01, (seed, fix)


def test_a_wall_running_on_past_a_corner_counts_against_the_candidate(localizer: Localizer) -> None:
    from marted.localization.consistency import K_EVIDENCE, K_OVERHANG, consistency
    from marted.localization.lines import compact_points, extract_line_table

    # Along the start wall, 3.5 m of one straight line: a candidate shifted 1 m along it puts
    # 1 m of the line past the corner.
    cfg = Config().localization
    x, y, yaw = 1.0, 1.5, math.pi
    ranges = gen.simulate(gen.Scene(gen.arena_walls({})), x, y, yaw, np.random.default_rng(0))
    px, py, _rr, start = compact_points(gen.ANGLES_RAD, ranges, cfg.min_range_m, cfg.max_range_m,
                                        cfg.break_distance_m)
    lines = extract_line_table(px, py, start, cfg.split_threshold_m, cfg.min_segment_points)
    none = np.empty((0, 3))
    k_true = consistency(px, py, yaw, x, y, gen.L_M, gen.W_M, 0.05, none, lines, cfg.min_segment_points)
    k_shift = consistency(px, py, yaw, x, y + 1.0, gen.L_M, gen.W_M, 0.05, none, lines, cfg.min_segment_points)
    assert k_true[K_OVERHANG] == 0.0
    # The returns past the corner (on the start wall's line beyond y = W) condemn their line.
    c, s = math.cos(yaw), math.sin(yaw)
    qx, qy = c * px - s * py + x, s * px + c * py + y + 1.0
    past = int(np.count_nonzero((np.abs(qx) < 0.05) & (qy > gen.W_M + 0.05)))
    assert past >= cfg.min_segment_points
    assert k_shift[K_OVERHANG] >= past
    assert k_shift[K_EVIDENCE] < k_true[K_EVIDENCE] - k_shift[K_OVERHANG]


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
