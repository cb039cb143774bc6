"""Every subcommand against the bad-input corpus (``tests/corpus/bad``): one line on stderr, exit 2.

Each case names the exact problem the line must state. Most run in-process through
``marted.cli.main``; a few run as real processes to show that no traceback reaches a user.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from marted.cli import main

BAD = Path(__file__).resolve().parents[2] / "corpus" / "bad"
UNWRITABLE = "/proc/marted-no-such-dir/out"  # cannot be created, not even by root

# (argv with {bad} and {tmp} placeholders, text the one stderr line must contain)
CASES: list[tuple[str, str]] = [
    # configs, through several commands
    ("world --out {tmp}/w --config {bad}/config/png.toml", "not UTF-8 text (byte 0x89 on line 1"),
    ("attitude --imu {bad}/imu/short.csv --config {bad}/config/png.toml", "not UTF-8 text"),
    ("run --config {bad}/config/latin1.toml", "not UTF-8 text (byte 0xe9 on line 1"),
    ("sim --config {bad}/config/unknown_key.toml", "rover.lenght_m: unknown key"),
    ("detect --cloud x.npy --config {bad}/config/wrong_type.toml", "rover.length_m: Input should be a valid number"),
    ("plan --map x.yaml --start 1,1,0 --goal 2,2 --config {bad}/config/nan.toml",
     "rover.length_m: must be a finite number (got nan)"),
    ("world --out {tmp}/w --config {bad}/config/huge_arena.toml",
     "arena.length_m: Input should be less than or equal to 20"),
    ("zero-gyro --config {bad}/config/tiny_period.toml",
     "tasks.gimbal_period_ms: Input should be greater than or equal to 1"),
    ("localize --scan x.csv --config {bad}/config/tiny_resolution.toml",
     "perception.grid_resolution_m: Input should be greater than or equal to 0.005"),
    ("replay x.mcap --config {bad}/config/truncated.toml", "not valid TOML"),
    ("world --out {tmp}/w --config {bad}/config/negative_seed.toml",
     "sim.seed: Input should be greater than or equal to 0 (got -1)"),
    ("lidar-emulator --port 0 --config {bad}/config/missing.toml", "cannot read file: no such file"),
    ("can-emulator --config {bad}/config", "cannot read file: not a regular file"),
    # IMU logs
    ("attitude --imu {bad}/imu/png.csv", "not UTF-8 text (not an IMU CSV?)"),
    ("attitude --imu {bad}/imu/empty.csv", "empty file: no header"),
    ("attitude --imu {bad}/imu/wrong_header.csv", "line 1: header must be"),
    ("attitude --imu {bad}/imu/header_only.csv", "no usable samples"),
    ("attitude --imu {bad}/imu/short.csv", "the log holds 0.944 s of samples, shorter than the zeroing window"),
    ("attitude --imu {bad}/imu/backwards.csv", "line 42: t_ms 80 is before the previous sample's 624"),
    ("attitude --imu {bad}/imu/nan_times.csv", "no usable samples"),
    ("attitude --imu {bad}/imu/rejected.csv",
     "no usable samples: every sample is rejected (line 2: accel (1e+300, 0.0, -1.0) g is not finite"),
    ("attitude --imu {bad}", "not a regular file"),
    # scans
    ("localize --scan {bad}/scan/png.csv", "cannot read"),
    ("localize --scan {bad}/scan/empty.csv", "no data rows"),
    ("localize --scan {bad}/scan/three_columns.csv", "3 fields a row"),
    ("localize --scan {bad}/scan/short.csv", "wrong length: 1000 ranges"),
    ("localize --scan {bad}/scan/nan_angle.csv", "line 1: the angle must be a finite number"),
    # clouds
    ("detect --cloud {bad}/cloud/empty.npy", "cannot read as .npy: empty"),
    ("detect --cloud {bad}/cloud/corrupt_lzf.pcd", "binary_compressed data is corrupt (LZF: error in compressed data)"),
    ("detect --cloud {bad}/cloud/lzf_bomb.pcd", "binary_compressed sizes do not match the header (8, 12000000)"),
    ("detect --cloud {bad}/cloud/complex.npy", "N x 3 array of real numbers (got dtype complex128)"),
    ("detect --cloud {bad}/cloud/truncated.npy", "cannot read as .npy: bad header"),
    ("detect --cloud {bad}/cloud/corrupt_header.npy", "cannot read as .npy: bad header"),
    ("detect --cloud {bad}/cloud/lying_shape.npy", "data is 240 bytes, the header's shape (99, 3)"),
    ("detect --cloud {bad}/cloud/archive.npy", "cannot read as .npy: an .npz archive"),
    ("detect --cloud {bad}/cloud/png.pcd", "header is not ASCII text"),
    ("detect --cloud {bad}/cloud/no_points.pcd", "header has neither POINTS nor WIDTH"),
    ("detect --cloud {bad}/cloud/duplicate_field.pcd", "field 'x' appears twice in FIELDS"),
    ("detect --cloud {bad}/cloud/truncated_binary.pcd", "binary data is 100 bytes, header says 100 x 12"),
    ("detect --cloud {bad}/cloud/huge_points.pcd", "POINTS 99999999999 outside 0..50000000"),
    ("detect --cloud {bad}/cloud/nan_viewpoint.pcd", "VIEWPOINT needs 7 finite numbers"),
    ("detect --cloud {bad}/cloud/not_a_cloud.ply", "unknown cloud file type"),
    ("detect --cloud {bad}/cloud/missing.pcd", "cannot read file: no such file"),
    ("detect --cloud x.npy --pose 1,2,nan", "expected three finite numbers"),
    # grids
    ("plan --map {bad}/grid/misspelt_classes.yaml --start 1,1,0 --goal 2,2", "unknown key(s) marted_clases"),
    ("plan --map {bad}/grid/trailing.yaml --start 1,1,0 --goal 2,2", "4 byte(s) after the PGM data"),
    ("plan --map {bad}/grid/escape.yaml --start 1,1,0 --goal 2,2", "image must be a file name beside the YAML"),
    ("plan --map {bad}/grid/device.yaml --start 1,1,0 --goal 2,2", "image must be a file name beside the YAML"),
    ("plan --map {bad}/grid/directory.yaml --start 1,1,0 --goal 2,2", "image must be a file name beside the YAML"),
    ("plan --map {bad}/grid/p2_huge.yaml --start 1,1,0 --goal 2,2", "not an integer 0..65535"),
    ("plan --map {bad}/grid/bomb.yaml --start 1,1,0 --goal 2,2", "image size 8000 x 8000 is above 16000000 cells"),
    ("plan --map {bad}/grid/nan_resolution.yaml --start 1,1,0 --goal 2,2", "resolution must be a finite number"),
    ("plan --map {bad}/grid/tiny_resolution.yaml --start 1,1,0 --goal 2,2", "resolution must be within 0.001..10 m"),
    ("plan --map {bad}/grid/not_a_mapping.yaml --start 1,1,0 --goal 2,2", "map YAML must be a mapping"),
    ("plan --map {bad}/grid/png_as_yaml.yaml --start 1,1,0 --goal 2,2", "not UTF-8 text"),
    ("plan --map {bad}/grid/missing_image.yaml --start 1,1,0 --goal 2,2", "cannot read map image: no such file"),
    ("plan --map {bad}/grid --start 1,1,0 --goal 2,2", "cannot read map YAML: not a regular file"),
    ("plan --map x.yaml --start 1,1 --goal 2,2", "expected X,Y,YAW_DEG"),
    ("plan --map x.yaml --start 1,1,inf --goal 2,2", "coordinates must be finite"),
    # recordings
    ("replay {bad}/mcap/corrupt_middle.mcap", "is corrupt near byte"),
    ("replay {bad}/mcap/not_mcap.mcap", "is not an MCAP file"),
    ("replay {bad}/mcap/empty.mcap", "is not an MCAP file"),
    ("plot {bad}/mcap/corrupt_middle.mcap --out {tmp}/fig", "is corrupt near byte"),
    ("plot {bad}/mcap/png.mcap --out {tmp}/fig", "is not an MCAP file"),
    ("plot {bad}/mcap/missing.mcap --out {tmp}/fig", "cannot read"),
    # out-of-range numbers and unusable outputs
    ("world --seed -5 --out {tmp}/w", "--seed must be within 0..9223372036854775807 (got -5)"),
    ("world --seed 1 --out {tmp}/w --px-per-m nan", "--px-per-m must be within 20..400 (got nan)"),
    ("world --seed 1 --out {bad}/key/short.key", "exists and is not a directory"),
    ("world --seed 1 --out " + UNWRITABLE, "cannot create the directory"),
    ("world --seed 1 --out {tmp}/w --sweep 1 1 nan", "--sweep needs finite numbers"),
    ("world --seed x --out {tmp}/w", "argument --seed: invalid int value: 'x'"),
    ("sim --seed -1", "--seed must be within 0..9223372036854775807 (got -1)"),
    ("sim --duration-s -5", "--duration-s must be within 0.001..86400 (got -5.0)"),
    ("sim --duration-s nan", "--duration-s must be within 0.001..86400 (got nan)"),
    ("sim --runs 0", "--runs must be within 1..100000 (got 0)"),
    ("sim --out {bad}/key/short.key", "exists and is not a directory"),
    ("plot {bad}/mcap/not_mcap.mcap --out {bad}/key/short.key", "exists and is not a directory"),
    ("plot {bad}/mcap/not_mcap.mcap --out " + UNWRITABLE, "cannot create the directory"),
    ("replay {bad}/mcap/not_mcap.mcap --json " + UNWRITABLE, "directory /proc/marted-no-such-dir does not exist"),
    ("detect --cloud x.npy --grid-out {bad}", "is a directory, expected a file name"),
    ("bench --json " + UNWRITABLE, "directory /proc/marted-no-such-dir does not exist"),
    ("operator status --port 99999", "--port must be within 1..65535 (got 99999)"),
    ("operator status --port -1", "--port must be within 1..65535 (got -1)"),
    ("operator status --timeout-ms 0", "--timeout-ms must be within 1..600000 (got 0)"),
    ("operator status --key {bad}/key/short.key", "short.key"),
    ("lidar-emulator --port 70000", "--port must be in 0..65535 (got 70000)"),
    ("can-emulator --slcan-port 70000", "--slcan-port must be in 0..65535 (got 70000)"),
    ("can-emulator --udp-port 0", "--udp-port must be within 1..65535 (got 0)"),
    ("can-emulator --duration-s -5", "--duration-s must be within 0..1e+06 (got -5.0)"),
    # usage
    ("no-such-command", "argument COMMAND: invalid choice: 'no-such-command'"),
    ("world --out", "argument --out: expected one argument"),
]


def _argv(case: str, tmp_path: Path) -> list[str]:
    return case.format(bad=BAD, tmp=tmp_path).split()


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """(exit code, stderr) of ``marted argv`` run in this process."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(("case", "expected"), CASES, ids=[c for c, _ in CASES])
def test_bad_input_is_one_line_and_exit_2(case: str, expected: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    argv = _argv(case, tmp_path)
    rc, err = run_cli(argv, capsys)
    lines = err.splitlines()
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("marted"), err
    assert expected in lines[0], err
    assert "Traceback" not in err


def test_negative_numbers_are_values(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--start -5,1.9,0`` is a pose: the planner, not argparse, reports it off the grid (exit 1)."""
    import numpy as np

    from marted.io.grid import write_grid
    from marted.messages import Cell, OccupancyGrid

    grid = OccupancyGrid(0.0, 0.0, 0.1, np.full((20, 30), Cell.FREE, dtype=np.uint8))
    write_grid(tmp_path / "g.yaml", grid)
    rc, err = run_cli(["plan", "--map", str(tmp_path / "g.yaml"), "--start", "-5,1.9,0", "--goal", "2,1"], capsys)
    assert rc == 1
    assert err.splitlines() == ["marted plan: start (-5.000, 1.900) m is off the grid x [0.000, 3.000) "
                                "y [0.000, 2.000)"]


def test_localize_keeps_the_json_line_of_a_bad_file(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    rc = main(["localize", "--scan", str(BAD / "scan" / "short.csv")])
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert rc == 2
    assert doc["ok"] is False and doc["reason"].endswith("wrong length: 1000 ranges, a one-column scan needs "
                                                         "1081 (UTM-30LX steps 0..1080)")
    assert captured.err == f"marted localize: {doc['reason']}\n"


def test_default_config_works_outside_the_repository(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from marted.commands import REPO_ROOT, config_from_args

    monkeypatch.chdir(tmp_path)
    config = config_from_args(argparse.Namespace(config=None))
    assert config.paths.state_dir == str(REPO_ROOT / "run" / "state")
    assert config.can.dbc_path == str(REPO_ROOT / "configs" / "marted_drive.dbc")


def test_keygen_creates_the_state_directory_owner_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "c.toml"
    state = tmp_path / "state" / "deeper"
    config.write_text(f'[paths]\nstate_dir = "{state}"\n')
    assert main(["operator", "keygen", "--config", str(config)]) == 0
    assert (state / "operator.key").is_file()
    assert (state.stat().st_mode & 0o777) == 0o700
    assert capsys.readouterr().err == ""


def test_zero_gyro_needs_no_dbc_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "c.toml"
    config.write_text(f'[can]\ndbc_path = "{tmp_path}/missing.dbc"\n[paths]\nstate_dir = "{tmp_path}"\n')
    assert main(["zero-gyro", "--no-write", "--config", str(config)]) == 0
    assert capsys.readouterr().err == ""


SUBPROCESS_CASES = [
    "world --seed -5 --out {tmp}/w",
    "detect --cloud {bad}/cloud/empty.npy",
    "attitude --imu {bad}/imu/png.csv",
    "operator status --port 99999",
]


@pytest.mark.parametrize("case", SUBPROCESS_CASES)
def test_a_real_process_prints_no_traceback(case: str, tmp_path: Path) -> None:
    """Run from a directory outside the repository: the default config is still found."""
    env = {k: v for k, v in os.environ.items() if k != "MARTED_TRACEBACK"}
    proc = subprocess.run([sys.executable, "-m", "marted.cli", *_argv(case, tmp_path)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_an_unexpected_error_is_one_line_exit_1(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    import marted.commands.bench as bench

    def broken(args: object) -> int:
        raise ZeroDivisionError("division by zero\nsecond line")

    monkeypatch.setattr(bench, "run", broken)
    monkeypatch.delenv("MARTED_TRACEBACK", raising=False)
    assert main(["bench", "--list"]) == 1
    assert capsys.readouterr().err == ("marted bench: internal error: ZeroDivisionError: division by zero; second line "
                                       "(MARTED_TRACEBACK=1 shows where)\n")
    monkeypatch.setenv("MARTED_TRACEBACK", "1")
    with pytest.raises(ZeroDivisionError):
        main(["bench", "--list"])
