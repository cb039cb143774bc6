"""``marted localize`` and the scan CSV reader."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from marted.bench.cases_localization import Scene, campaign_config
from marted.cli import main
from marted.geometry import lidar_step_angles_rad
from marted.io.scans import ScanFileError, format_scan_csv, parse_scan_csv

ScanFiles = tuple[Path, Path, tuple[float, float, float]]
BODY = np.array([1.0, 2.0, math.pi / 2])  # in the start zone, facing the left wall


@pytest.fixture(scope="module")
def scan_files(tmp_path_factory: pytest.TempPathFactory) -> ScanFiles:
    scene = Scene(campaign_config())
    rng = np.random.default_rng(21)
    angles, ranges = scene.scan(BODY, rng)
    d = tmp_path_factory.mktemp("scans")
    one = d / "one.csv"
    one.write_text(format_scan_csv(ranges))
    two = d / "two.csv"
    rows = [f"{math.degrees(a):.4f},{'' if not math.isfinite(r) else f'{r:.4f}'}"
            for a, r in zip(angles, ranges, strict=True)]
    # Rows in reverse order: the reader sorts by angle.
    two.write_text("angle_deg,range_m\n" + "\n".join(reversed(rows)) + "\n")
    return one, two, scene.sensor_truth(BODY)


def _lines(capsys: pytest.CaptureFixture[str]) -> list[dict[str, Any]]:
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_initial_fix_from_both_csv_layouts(scan_files: ScanFiles, capsys: pytest.CaptureFixture[str]) -> None:
    one, two, (xs, ys, yaws) = scan_files
    assert main(["localize", "--scan", str(one), str(two), "--initial", "--config", "configs/sim.toml"]) == 0
    out = _lines(capsys)
    assert len(out) == 2
    for rec in out:
        assert rec["ok"] is True and rec["reason"] is None
        assert math.hypot(rec["x_m"] - xs, rec["y_m"] - ys) < 0.01
        assert abs(rec["yaw_deg"] - math.degrees(yaws)) < 0.3
        assert 0 < rec["sigma_x_m"] < 0.01
        cands = rec["candidates"]
        assert isinstance(cands, list) and len(cands) >= 2
        assert {"x_m", "y_m", "yaw_deg", "score", "inliers"} <= set(cands[0])
        assert rec["elapsed_ms"] >= 0


def test_yaw_hint_and_ambiguity(scan_files: ScanFiles, capsys: pytest.CaptureFixture[str]) -> None:
    one, _, (xs, ys, yaws) = scan_files
    assert main(["localize", "--scan", str(one), "--yaw-hint", str(math.degrees(yaws) - 25.0)]) == 0
    rec = _lines(capsys)[0]
    assert rec["ok"] and math.hypot(rec["x_m"] - xs, rec["y_m"] - ys) < 0.01
    # The twin's yaw as hint gives the twin: the hint decides.
    assert main(["localize", "--scan", str(one), "--yaw-hint", str(math.degrees(yaws) + 180.0)]) == 0
    rec = _lines(capsys)[0]
    assert math.hypot(rec["x_m"] - (7.38 - xs), rec["y_m"] - (3.78 - ys)) < 0.01
    # Neither: ambiguous, every file failed -> exit 1, candidates still listed.
    assert main(["localize", "--scan", str(one)]) == 1
    rec = _lines(capsys)[0]
    assert rec["ok"] is False and str(rec["reason"]).startswith("ambiguous: 2 viable candidates")
    assert rec["x_m"] is None and len(rec["candidates"]) >= 2


def test_bad_files_fail_alone(scan_files: ScanFiles, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    one, _, _ = scan_files
    short = tmp_path / "short.csv"
    short.write_text("1.0\n" * 1000)
    junk = tmp_path / "junk.csv"
    junk.write_text("1.0\n" * 10 + "abc\n" + "1.0\n" * 1070)
    missing = tmp_path / "missing.csv"
    # Bad files get their JSON line (ok false, the reason) and one stderr line each: exit 2.
    assert main(["localize", "--scan", str(short), str(one), str(junk), str(missing), "--initial"]) == 2
    captured = capsys.readouterr()
    out = [json.loads(line) for line in captured.out.splitlines()]
    err = captured.err.splitlines()
    assert len(err) == 3 and err[0] == f"marted localize: {out[0]['reason']}"
    assert [r["ok"] for r in out] == [False, True, False, False]
    assert out[0]["reason"] == (f"{short}: wrong length: 1000 ranges, a one-column scan needs 1081 "
                                "(UTM-30LX steps 0..1080)")
    assert out[2]["reason"] == f"{junk}: line 11: range 'abc' is not a number"
    assert str(out[3]["reason"]).startswith(f"{missing}: cannot read")
    assert main(["localize", "--scan", str(short), str(missing)]) == 2
    _lines(capsys)


def test_initial_and_yaw_hint_exclude_each_other(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["localize", "--scan", "x.csv", "--initial", "--yaw-hint", "10"])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


# -- the reader -------------------------------------------------------------------------------


def test_one_column_no_return_markers() -> None:
    cells = ["2.5"] * 1081
    cells[0], cells[1], cells[2], cells[3] = "", "0", "-1", "nan"
    data = parse_scan_csv("\n".join(cells) + "\n")
    assert np.isnan(data.ranges_m[:4]).all() and (data.ranges_m[4:] == 2.5).all()
    assert data.angles_rad[0] == pytest.approx(math.radians(-135.0))
    assert data.angles_rad[540] == 0.0 and data.angles_rad[1080] == pytest.approx(math.radians(135.0))
    np.testing.assert_array_equal(data.angles_rad, lidar_step_angles_rad())


def test_header_and_comments_are_skipped() -> None:
    text = "# recorded on the rover\nrange_m\n" + "3.0\n" * 1081
    assert parse_scan_csv(text).ranges_m.shape == (1081,)


@pytest.mark.parametrize(("text", "message"), [
    ("", "<text>: no data rows"),
    ("1,2,3\n", "<text>: 3 fields a row; expected 1 (range_m) or 2 (angle_deg,range_m)"),
    ("0,1\n1\n", "<text>: line 2: 1 fields, expected 2 like the first row"),
    ("0,1\nnan,2\n", "<text>: line 2: the angle must be a finite number"),
    ("0,1\n0,2\n", "<text>: two rows have the same angle"),
    ("0,1\nx,2\n", "<text>: line 2: angle 'x' is not a number"),
])
def test_malformed_csv_names_the_problem(text: str, message: str) -> None:
    with pytest.raises(ScanFileError) as exc:
        parse_scan_csv(text)
    assert str(exc.value) == message


def test_prior_option(scan_files: ScanFiles, capsys: pytest.CaptureFixture[str]) -> None:
    one, _, (xs, ys, yaws) = scan_files
    prior = f"{xs + 0.1:.3f},{ys - 0.1:.3f},{math.degrees(yaws) + 5.0:.2f},0.2"
    assert main(["localize", "--scan", str(one), "--prior", prior]) == 0
    rec = _lines(capsys)[0]
    assert rec["ok"] is True and math.hypot(rec["x_m"] - xs, rec["y_m"] - ys) < 0.01
    assert 0.5 <= rec["confidence"] <= 1.0
    with pytest.raises(SystemExit):
        main(["localize", "--scan", str(one), "--prior", "1,2"])
    assert "X,Y,YAW" in capsys.readouterr().err
