"""The calibration file: round trip, atomic replacement, and malformed files refused."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from marted.attitude import rotation as rot
from marted.attitude import zeroing
from marted.config import AttitudeConfig, SimImuConfig
from marted.io import atomic
from marted.io.calibration import read_calibration, write_calibration
from marted.messages import ImuSample
from marted.sim.imu_model import ImuModel

DEG = math.pi / 180.0
CFG = AttitudeConfig()


def window(roll: float, pitch: float, seed: int = 0) -> list[ImuSample]:
    """A still window on a plane (the simulated 1044 after its device zeroing)."""
    model = ImuModel(SimImuConfig(), np.random.default_rng(seed))
    model.zero_gyro()
    R = np.array(rot.from_euler(roll, pitch, 0.4)).reshape(3, 3)
    return [model.sample(0.016 * k, R, np.zeros(3), np.zeros(3)) for k in range(188)]


def test_calibration_file_round_trip_and_atomic_replace(tmp_path: Path) -> None:
    cal = zeroing.calibrate(window(1 * DEG, -2 * DEG), CFG, 5.0, device_zeroed=True)
    path = tmp_path / "state" / "calibration.json"
    assert write_calibration(path, cal) == path
    assert read_calibration(path) == cal
    doc = json.loads(path.read_text())
    assert doc["version"] == 1 and doc["roll_deg"] == pytest.approx(1.0, abs=0.01)
    # A second write replaces it whole and leaves no temporary file behind.
    cal2 = zeroing.calibrate(window(0.0, 0.0, seed=3), CFG, 9.0, device_zeroed=False)
    write_calibration(path, cal2)
    assert read_calibration(path) == cal2
    assert sorted(p.name for p in path.parent.iterdir()) == ["calibration.json"]


def test_failed_replace_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cal = zeroing.calibrate(window(0.0, 0.0), CFG, 5.0, device_zeroed=True)
    path = tmp_path / "calibration.json"
    write_calibration(path, cal)
    before = path.read_bytes()

    def broken_replace(src: object, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(OSError, match="No space left"):
        write_calibration(path, zeroing.calibrate(window(0.0, 0.0, seed=9), CFG, 6.0, True))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]


@pytest.mark.parametrize(("text", "message"), [
    ("not json", "cannot read calibration"),
    ("[1, 2]", "is not a JSON object"),
    ('{"version": 7}', "calibration version 7 is not 1"),
    ('{"version": 1, "t_s": 0}', "calibration is malformed: KeyError"),
])
def test_malformed_calibration_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "c.json"
    path.write_text(text)
    with pytest.raises(zeroing.ZeroingError, match=message):
        read_calibration(path)


def test_non_finite_calibration_is_rejected(tmp_path: Path) -> None:
    cal = zeroing.calibrate(window(0.0, 0.0), CFG, 5.0, device_zeroed=True)
    doc = cal.to_json()
    doc["roll_rad"] = math.nan
    path = tmp_path / "c.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(zeroing.ZeroingError, match="non-finite"):
        read_calibration(path)
