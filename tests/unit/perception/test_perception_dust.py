"""Steps whose echoes were all dust are ground not seen, not beams that went far (issue 17)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from marted.config import Config
from marted.messages import LidarScan, RangeCode
from marted.perception.echo import EchoParams, surface_scan
from marted.perception.sweep import BodyPose, assemble_sweep, dust_stopped

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "tools"))
import dust_campaign

STEP = 2 * math.pi / 1440


def _scan() -> LidarScan:
    # Step 0: dust then a surface; 1: a lone dust echo (rejected); 2: nothing came back; 3: a surface.
    r = np.array([[1.0, 3.0, np.nan], [0.7, np.nan, np.nan], [np.nan, np.nan, np.nan], [3.0, np.nan, np.nan]])
    i = np.array([[4000 * 0.01, 4000 * 0.5 / 9, 0], [4000 * 0.01 / 0.49, 0, 0], [0, 0, 0], [4000 * 0.5 / 9, 0, 0]])
    codes = np.array([RangeCode.VALID, RangeCode.VALID, RangeCode.NO_OBJECT, RangeCode.VALID], dtype=np.uint8)
    raw = LidarScan(0.0, 0, 0, -0.1, STEP, r[:, 0].copy(), codes, intensities=i[:, 0].copy(),
                    echo_ranges_m=r, echo_intensities=i, gimbal_pitch_rad=0.3, gimbal_known=True)
    return surface_scan(raw, EchoParams())[0]


def test_assembly_marks_the_steps_stopped_by_dust() -> None:
    scan = _scan()
    assert list(dust_stopped(scan)) == [True, True, False, True]  # echoes came back
    rover = Config().rover
    sweep = assemble_sweep([scan, scan], lambda t: BodyPose(1.0, 1.0, 0.0, 0.0, 0.0, 0.0), rover)
    assert sweep.occluded is not None
    np.testing.assert_array_equal(sweep.occluded_mask(), [[False, True, False, False]] * 2)
    # The lone dust step is neither a return nor a lost beam; the empty step is a lost beam.
    assert sweep.missing_rays()[0].shape[0] == 2
    assert sweep.occluded_rays()[0].shape[0] == 2
    # A scan without echoes (plain GD) marks nothing.
    plain = LidarScan(0.0, 0, 0, -0.1, STEP, np.array([1.0, np.nan, 2.0, 3.0]),
                      np.array([0, 1, 0, 0], dtype=np.uint8), gimbal_pitch_rad=0.3, gimbal_known=True)
    bare = assemble_sweep([plain], lambda t: BodyPose(1.0, 1.0, 0.0, 0.0, 0.0, 0.0), rover)
    assert not bare.occluded_mask().any() and bare.missing_rays()[0].shape[0] == 1


def test_ground_behind_a_dense_cloud_is_no_crater() -> None:
    # Seed 1 at 4 /m: with the dust steps taken as lost beams the detector reads the ground
    # behind the cloud as a crater; taken as not seen, it does not, and finds what it found.
    r = dust_campaign.sweep_trial(1, 4.0)
    assert r["dust_steps"] > 1000
    assert r["lost"]["false_from_dust"] >= 1
    assert r["occluded"]["false_from_dust"] == 0
    assert r["occluded"]["found"] >= r["lost"]["found"]
