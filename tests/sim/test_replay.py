"""A recorded sim mission replayed through localization, detection and planning (``marted replay``)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import Writer

from marted import clock
from marted.cli import main
from marted.config import Config, load
from marted.io.recording import RecordedMessage, read_recording
from marted.io.recording_schemas import SCHEMAS
from marted.replay import ReplayError, replay, replay_file
from marted.simrun import SimOutcome, run_mission

SHIFT_M = 0.01


@pytest.fixture(scope="module")
def config() -> Config:
    return load("configs/sim.toml").with_updates(sim={"seed": 2}, mission={"duration_s": 75.0})


@pytest.fixture(scope="module")
def mission(config: Config, tmp_path_factory: pytest.TempPathFactory) -> tuple[SimOutcome, Path]:
    out_dir = tmp_path_factory.mktemp("replay")
    outcome = clock.run(run_mission(config, record_dir=out_dir), virtual=True)
    files = outcome.summary["recording"]
    assert len(files) == 1
    return outcome, Path(files[0])


def _rewrite(src: Path, dst: Path, edit: Callable[[RecordedMessage, int], bytes]) -> None:
    """Copy a recording message by message; ``edit(message, index on its topic)`` gives the new data."""
    seen: dict[str, int] = {}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for m in read_recording(src).messages:
            s = SCHEMAS[m.schema_name]
            if m.schema_name not in schemas:
                schemas[m.schema_name] = w.register_schema(s.name, s.encoding, s.data)
            if m.topic not in channels:
                channels[m.topic] = w.register_channel(m.topic, s.message_encoding, schemas[m.schema_name])
            k = seen.get(m.topic, 0)
            seen[m.topic] = k + 1
            w.add_message(channels[m.topic], m.log_time_ns, edit(m, k), m.log_time_ns)
        w.finish()  # type: ignore[no-untyped-call]


def _run_cli(path: Path, out: Path, *extra: str) -> tuple[int, dict[str, Any]]:
    code = main(["replay", str(path), "--json", str(out), *extra])
    return code, json.loads(out.read_text())


def test_replay_reproduces_every_recorded_decision(mission: tuple[SimOutcome, Path], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    outcome, path = mission
    m = outcome.daemon.metrics
    code, report = _run_cli(path, tmp_path / "r.json")
    assert code == 0, capsys.readouterr().out
    assert report["ok"] is True and report["complete"] is True and report["errors"] == []
    # Every decision the daemon recorded was replayed, and each one matched.
    assert report["fixes"]["replayed"] == m.fixes >= 3
    assert report["detections"]["replayed"] == m.sweeps >= 1
    assert report["plans"]["replayed"] == len(m.planned_paths) >= 1
    for section in ("fixes", "detections", "plans"):
        s = report[section]
        assert s["matched"] == s["replayed"] and s["mismatches"] == [] and s["skipped"] == 0
        assert s["max_dxy_m"] <= 1e-6 and s["max_dyaw_deg"] <= 1e-4
    d = report["detections"]
    assert d["clouds_matched"] == d["grids_matched"] == d["grids_replayed"] == m.sweeps
    table = capsys.readouterr().out
    assert f"fixes{'':6}{m.fixes:>9}{m.fixes:>9}" in table and "OK: every replayed decision" in table


def test_shifted_fix_is_reported(mission: tuple[SimOutcome, Path], tmp_path: Path) -> None:
    _, path = mission
    target = 2  # the third fix (not the initial one)
    shifted: list[float] = []

    def shift(m: RecordedMessage, k: int) -> bytes:
        if m.topic != "/fix/lidar" or k != target:
            return m.data
        msg = PoseInFrame.FromString(m.data)
        msg.pose.position.x += SHIFT_M
        shifted.append(m.log_time_ns / 1e9)
        return msg.SerializeToString()

    bad = tmp_path / "shifted.mcap"
    _rewrite(path, bad, shift)
    code, report = _run_cli(bad, tmp_path / "r.json")
    assert code == 1 and report["ok"] is False
    fixes = report["fixes"]
    assert fixes["matched"] == fixes["replayed"] - 1
    (mm,) = fixes["mismatches"]
    assert mm["what"] == "fix differs" and mm["initial"] is False
    assert mm["t_s"] == pytest.approx(shifted[0], abs=1e-6)
    assert mm["dxy_m"] == pytest.approx(SHIFT_M, abs=1e-6) and fixes["max_dxy_m"] == pytest.approx(SHIFT_M, abs=1e-6)
    # Within the replay's 1 um tolerance: the daemon's fix also refined the tracker's prior as a
    # candidate, which the replay does not have, and that moves the answer by far less than 1 um.
    assert mm["recorded"]["x_m"] - mm["replayed"]["x_m"] == pytest.approx(SHIFT_M, abs=1e-6)
    # The other decisions do not depend on the recorded fix.
    for section in ("detections", "plans"):
        assert report[section]["mismatches"] == [] and report[section]["matched"] == report[section]["replayed"]


def test_changed_config_is_reported_per_decision(mission: tuple[SimOutcome, Path], config: Config) -> None:
    _, path = mission
    recording = read_recording(path)
    clean = replay(recording, config)
    assert clean.ok
    # A tighter final inlier gate moves the refined fixes; a lower rock threshold changes the
    # obstacles; a wider planning margin changes the paths. Each section reports only its own.
    loc = replay(recording, config.with_updates(localization={"inlier_tolerance_m": 0.03}))
    assert not loc.ok and loc.fixes["mismatches"] and loc.fixes["max_dxy_m"] > 1e-6
    assert not loc.detections["mismatches"] and not loc.plans["mismatches"]
    det = replay(recording, config.with_updates(perception={"rock_min_height_m": 0.06}))
    assert not det.ok and det.detections["matched"] < det.detections["replayed"]
    assert not det.fixes["mismatches"] and not det.plans["mismatches"]
    assert all(mm["what"] in ("obstacles differ", "grid") for mm in det.detections["mismatches"])
    plan = replay(recording, config.with_updates(planning={"margin_m": 0.15}))
    assert not plan.ok and plan.plans["matched"] < plan.plans["replayed"]
    assert not plan.fixes["mismatches"] and not plan.detections["mismatches"]
    assert all(math.isfinite(mm.get("tier", 0)) for mm in plan.plans["mismatches"])


def test_corrupt_message_is_an_error_not_a_crash(mission: tuple[SimOutcome, Path], tmp_path: Path) -> None:
    _, path = mission
    bad = tmp_path / "corrupt.mcap"
    _rewrite(path, bad, lambda m, k: b"\xff\xff\x01" if m.topic == "/plan" and k == 0 else m.data)
    code, report = _run_cli(bad, tmp_path / "r.json")
    assert code == 1 and report["ok"] is False
    (err,) = report["errors"]
    assert err["topic"] == "/plan" and err["error"].startswith("DecodeError")
    assert report["fixes"]["matched"] == report["fixes"]["replayed"]


def test_crash_cut_file_replays_what_it_holds(mission: tuple[SimOutcome, Path], tmp_path: Path) -> None:
    _, path = mission
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    full = replay_file(path, load("configs/sim.toml"))
    half = replay_file(cut, load("configs/sim.toml"))
    assert half.complete is False and half.read_error
    assert half.ok and 1 <= half.fixes["replayed"] < full.fixes["replayed"]


def test_bad_files_exit_2_with_a_clear_message(mission: tuple[SimOutcome, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    _, path = mission
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not a recording at all\n" * 10)
    header_only = tmp_path / "header.mcap"
    header_only.write_bytes(path.read_bytes()[:20])
    cases = [(garbage, "is not an MCAP file"), (header_only, "holds no readable message"),
             (tmp_path / "missing.mcap", "cannot read")]
    for bad, message in cases:
        assert main(["replay", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("marted replay: ") and message in err, err
        with pytest.raises(ReplayError, match=message):
            replay_file(bad, load("configs/sim.toml"))
