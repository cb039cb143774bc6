"""Offline AHRS over an IMU CSV: parsing, bad rows, NaN, timestamps, the CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from marted import cli
from marted.attitude import drive_profile, imu_csv
from marted.bench import attitude_campaign as campaign
from marted.config import AttitudeConfig, Config

HEADER = "t_ms,ax_g,ay_g,az_g,gx_dps,gy_dps,gz_dps"


def recording(seed: int = 2, duration_s: float = 40.0) -> tuple[drive_profile.DriveProfile, list[str]]:
    config = Config()
    profile = drive_profile.generate(seed, duration_s, 0.016, 5.0)
    samples = campaign.simulate_samples(profile, config, seed)
    rows = [f"{s.device_t_ms:g},{s.accel_g[0]!r},{s.accel_g[1]!r},{s.accel_g[2]!r},"
            f"{s.gyro_dps[0]!r},{s.gyro_dps[1]!r},{s.gyro_dps[2]!r}" for s in samples]
    return profile, rows


def run_lines(lines: list[str], mode: str = "fused") -> tuple[list[str], list[tuple[int, str]]]:
    reports: list[tuple[int, str]] = []
    out = list(imu_csv.run(imu_csv.parse(lines), AttitudeConfig(), 16, mode,  # type: ignore[arg-type]
                           lambda line, reason: reports.append((line, reason))))
    return out, reports


def test_header_is_required() -> None:
    with pytest.raises(imu_csv.ImuCsvError, match="line 1: header must be"):
        list(imu_csv.parse(["t,ax,ay\n"]))
    with pytest.raises(imu_csv.ImuCsvError, match="empty file: no header"):
        list(imu_csv.parse(["", "  "]))


def test_recording_tracks_the_truth_one_row_per_sample() -> None:
    profile, rows = recording()
    out, reports = run_lines([HEADER, *rows])
    assert reports == []
    assert out[0] == "t_ms,roll_deg,pitch_deg,yaw_deg" and len(out) == len(rows) + 1
    got = np.array([[float(v) for v in line.split(",")] for line in out[1:]])
    assert np.allclose(got[:, 0], profile.t_s * 1000.0)
    err = np.abs(got[:, 1:3] - np.degrees(np.stack([profile.roll_rad, profile.pitch_rad], axis=1)))
    assert err.max() < 0.3


def test_bad_rows_are_reported_and_never_poison_the_output() -> None:
    _, rows = recording(duration_s=12.0)
    k = 400  # after the zeroing window
    bad = list(rows)
    bad[k] = "1,2,3"  # wrong field count: skipped, no output row
    bad[k + 1] = bad[k + 1].replace(",", ",abc,", 1).rsplit(",", 1)[0]  # 7 fields, one not a number
    t_nan = bad[k + 2].split(",")[0]
    bad[k + 2] = f"{t_nan},nan,0,-1,0,0,0"  # NaN sample: rejected, row holds the estimate
    t_rep = bad[k + 4].split(",")[0]
    bad[k + 5] = ",".join([t_rep, *bad[k + 5].split(",")[1:]])  # repeated timestamp
    t_jump = float(bad[k + 8].split(",")[0]) + 2000.0
    bad[k + 8] = ",".join([f"{t_jump:g}", *bad[k + 8].split(",")[1:]])  # 2 s jump, then back
    out, reports = run_lines([HEADER, *bad])
    by_line = dict(reports)
    base = 2  # the header is line 1
    assert by_line[k + base] == "expected 7 fields, got 3"
    assert by_line[k + 1 + base] == "ax_g is not a number ('abc')"
    assert by_line[k + 2 + base].startswith("sample rejected: accel (nan, 0.0, -1.0) g is not finite")
    assert by_line[k + 5 + base] == "timestamp repeats; dt clamped to 1 ms"
    assert by_line[k + 8 + base].startswith("timestamp jumped 20")
    assert by_line[k + 9 + base].startswith("timestamp went back")
    assert len(out) == 1 + len(bad) - 2
    for line in out[1:]:
        assert all(math.isfinite(float(v)) for v in line.split(","))
    # The NaN row repeats the estimate of the row before it.
    i_nan = next(i for i, line in enumerate(out) if line.startswith(f"{t_nan},"))
    assert out[i_nan].split(",")[1:] == out[i_nan - 1].split(",")[1:]


def test_moving_zeroing_window_is_refused() -> None:
    lines = [HEADER] + [f"{16 * k},0,0,-1,0,0,{5 * math.sin(0.2 * k)!r}" for k in range(400)]
    from marted.attitude.zeroing import RoverMoving

    with pytest.raises(RoverMoving, match=r"in the zeroing window \(first 3 s\) gyro varies"):
        run_lines(lines)


def test_cli_writes_csv_to_stdout_and_reasons_to_stderr(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, rows = recording(duration_s=8.0)
    rows[350] = f"{rows[350].split(',')[0]},0,0,-1,nan,0,0"
    path = tmp_path / "imu.csv"
    path.write_text("\n".join([HEADER, *rows]) + "\n")
    assert cli.main(["attitude", "--imu", str(path), "--mode", "thesis"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[0] == "t_ms,roll_deg,pitch_deg,yaw_deg" and len(lines) == len(rows) + 1
    assert "gyro (nan, 0.0, 0.0) deg/s is not finite" in captured.err and "line=352" in captured.err


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["attitude", "--imu", str(tmp_path / "missing.csv")]) == 2
    assert "cannot read" in capsys.readouterr().err
    moving = tmp_path / "moving.csv"
    moving.write_text("\n".join([HEADER] + [f"{16 * k},{0.05 * math.sin(k)!r},0,-1,0,0,0" for k in range(300)]))
    assert cli.main(["attitude", "--imu", str(moving)]) == 3
    assert "rover is not still" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("time,x\n")
    assert cli.main(["attitude", "--imu", str(bad)]) == 2
    assert "header must be" in capsys.readouterr().err
