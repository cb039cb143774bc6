"""Flight recording: written with the recorder, read back with the mcap library."""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud as PointCloudMsg
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from marted.clock import ManualClock
from marted.config import Config
from marted.io import foxglove as fx
from marted.io.recorder import Recorder
from marted.io.recording import read_recording
from marted.io.recording_schemas import RecorderError
from marted.messages import (
    Attitude,
    Cell,
    DriveCommand,
    GimbalState,
    ImuSample,
    LidarScan,
    Obstacle,
    OccupancyGrid,
    PointCloud,
    Pose2D,
    RangeCode,
    Waypoint,
    WheelOdometry,
)

EXPECTED = {
    "/imu": "marted.ImuSample", "/gimbal": "marted.GimbalState", "/attitude": "marted.Attitude",
    "/scan": "foxglove.LaserScan", "/pose": "foxglove.PoseInFrame", "/localization/fix": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform", "/cloud": "foxglove.PointCloud", "/grid": "foxglove.Grid",
    "/plan": "foxglove.SceneUpdate", "/obstacles": "foxglove.SceneUpdate", "/drive": "marted.DriveCommand",
    "/odometry": "marted.WheelOdometry", "/state": "marted.State", "/log": "foxglove.Log",
    "/truth": "marted.Truth",
}


def _scan(t_s: float) -> LidarScan:
    n = 1081
    ranges = np.linspace(0.5, 7.0, n)
    codes = np.zeros(n, dtype=np.uint8)
    codes[::97] = RangeCode.NO_OBJECT
    codes[5] = RangeCode.TOO_NEAR
    ranges[codes != 0] = np.nan
    return LidarScan(t_s=t_s, device_t_ms=1234, first_step=0, angle_min_rad=-3 * math.pi / 4,
                     angle_increment_rad=2 * math.pi / 1440, ranges_m=ranges, codes=codes)


def _grid(t_s: float) -> OccupancyGrid:
    cells = np.zeros((8, 12), dtype=np.uint8)
    cells[2, 3] = Cell.CONVEX
    cells[5, 7] = Cell.CONCAVE
    cells[0, :] = Cell.UNKNOWN
    depth = np.full((8, 12), np.nan)
    depth[5, 7] = 0.12
    return OccupancyGrid(origin_x_m=0.5, origin_y_m=-0.25, resolution_m=0.05, cells=cells, depth_m=depth, t_s=t_s)


def _write_everything(rec: Recorder, clock: ManualClock) -> None:
    rec.imu(ImuSample(t_s=clock.now_s(), device_t_ms=16.0, accel_g=(0.01, -0.02, -1.0), gyro_dps=(0.1, 0.2, 0.3)))
    rec.gimbal(GimbalState(t_s=clock.now_s(), roll_rad=0.01, pitch_rad=-0.02))
    rec.attitude(Attitude(t_s=clock.now_s(), roll_rad=0.02, pitch_rad=-0.01, yaw_rad=1.5))
    clock.advance(0.01)
    rec.scan(_scan(clock.now_s()))
    rec.pose(Pose2D(t_s=clock.now_s(), x_m=1.2, y_m=2.3, yaw_rad=0.7))
    rec.pose(Pose2D(t_s=clock.now_s(), x_m=1.25, y_m=2.28, yaw_rad=0.69), channel="/localization/fix")
    rec.transform(clock.now_s(), "arena", "base_link", (1.2, 2.3, 0.0), (0.02, -0.01, 0.7))
    rec.cloud(PointCloud(t_s=clock.now_s(), points_m=np.array([[1.0, 2.0, 0.1], [3.0, 1.0, -0.05]])))
    rec.grid(_grid(clock.now_s()))
    rec.plan(clock.now_s(), [Waypoint(1.0, 1.0, 0.0), Waypoint(2.0, 1.5, 0.4), Waypoint(5.0, 2.0, 0.0)])
    rec.obstacles(clock.now_s(), [Obstacle("rock", 2.5, 1.0, 0.25, 0.15, 40), Obstacle("crater", 3.5, 2.5, 0.4, 0.1)])
    rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=0.2, right_m_s=0.25))
    rec.odometry(WheelOdometry(t_s=clock.now_s(), left_m=1.0, right_m=1.1, left_m_s=0.2, right_m_s=0.25,
                               faults=("left_rear_overcurrent",)))
    rec.state(clock.now_s(), "TRAVERSE_OUT", "plan 3 waypoints")
    rec.log(clock.now_s(), "warning", "marted.mission", "pose jump 0.3 m")
    rec.truth(clock.now_s(), 1.21, 2.31, 0.71, 0.021, -0.011)


def test_every_channel_with_exact_schema_names_reads_back(tmp_path: Path) -> None:
    clock = ManualClock(100.0)
    with Recorder(Config(), clock, out_dir=tmp_path) as rec:
        _write_everything(rec, clock)
        path = rec.path
    assert path is not None and path.parent == tmp_path

    # The plain mcap library (seeking reader, summary present) sees every channel.
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert by_topic == EXPECTED
        encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
        assert all(encodings[t] == ("json" if EXPECTED[t].startswith("marted.") else "protobuf") for t in EXPECTED)
        decoded = {ch.topic: msg for _, ch, _, msg in reader.iter_decoded_messages(topics=["/scan", "/log"])}
    assert isinstance(decoded["/log"], Log) or decoded["/log"].DESCRIPTOR.full_name == "foxglove.Log"

    rec_back = read_recording(path)
    assert rec_back.complete
    assert rec_back.topics == EXPECTED
    msgs = {m.topic: m for m in rec_back.messages}
    assert msgs["/imu"].log_time_ns == 100_000_000_000
    assert msgs["/scan"].log_time_ns == 100_010_000_000

    scan = LaserScan.FromString(msgs["/scan"].data)
    assert scan.frame_id == "lidar" and len(scan.ranges) == 1081
    back = fx.lidar_scan_from(scan)
    orig = _scan(100.01)
    assert np.array_equal(back.codes, orig.codes)
    assert np.allclose(back.ranges_m[orig.valid], orig.ranges_m[orig.valid])
    assert np.all(np.isnan(back.ranges_m[~orig.valid]))
    assert back.angle_increment_rad == pytest.approx(orig.angle_increment_rad, rel=1e-12)

    pose = fx.pose2d_from(PoseInFrame.FromString(msgs["/pose"].data))
    assert (pose.x_m, pose.y_m, pose.yaw_rad) == pytest.approx((1.2, 2.3, 0.7))
    tf = FrameTransform.FromString(msgs["/tf"].data)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("arena", "base_link")
    assert fx.rpy(tf.rotation) == pytest.approx((0.02, -0.01, 0.7), abs=1e-12)
    pts = fx.points_from(PointCloudMsg.FromString(msgs["/cloud"].data))
    assert np.allclose(pts, [[1.0, 2.0, 0.1], [3.0, 1.0, -0.05]], atol=1e-6)
    g = fx.occupancy_grid_from(Grid.FromString(msgs["/grid"].data))
    orig_g = _grid(0.0)
    assert np.array_equal(g.cells, orig_g.cells) and (g.origin_x_m, g.origin_y_m) == (0.5, -0.25)
    assert g.depth_m is not None and g.depth_m[5, 7] == pytest.approx(0.12) and np.isnan(g.depth_m[0, 0])
    wps = fx.waypoints_from(SceneUpdate.FromString(msgs["/plan"].data))
    assert [c for w in wps for c in (w.x_m, w.y_m, w.yaw_rad)] == pytest.approx([1, 1, 0, 2, 1.5, 0.4, 5, 2, 0])
    obs = fx.obstacles_from(SceneUpdate.FromString(msgs["/obstacles"].data))
    assert [(o.kind, o.x_m, o.size_m, o.height_m, o.points) for o in obs] == [
        ("rock", 2.5, 0.25, 0.15, 40), ("crater", 3.5, 0.4, 0.1, 0)]
    log = Log.FromString(msgs["/log"].data)
    assert (log.level, log.name, log.message) == (Log.WARNING, "marted.mission", "pose jump 0.3 m")
    assert msgs["/odometry"].decode()["faults"] == ["left_rear_overcurrent"]
    assert msgs["/truth"].decode() == {"t_s": 100.01, "x_m": 1.21, "y_m": 2.31, "yaw_rad": 0.71,
                                       "roll_rad": 0.021, "pitch_rad": -0.011}


def test_non_finite_numbers_become_null_and_stay_valid_json(tmp_path: Path) -> None:
    clock = ManualClock(1.0)
    with Recorder(Config(), clock, out_dir=tmp_path) as rec:
        rec.drive(DriveCommand(t_s=1.0, left_m_s=float("nan"), right_m_s=float("inf")))
        rec.pose(Pose2D(t_s=1.0, x_m=float("nan"), y_m=0.0, yaw_rad=0.0))
        path = rec.path
    assert path is not None
    r = read_recording(path)
    assert r.topic("/drive")[0].decode() == {"t_s": 1.0, "left_m_s": None, "right_m_s": None}
    assert math.isnan(PoseInFrame.FromString(r.topic("/pose")[0].data).pose.position.x)


def test_open_file_is_readable_up_to_the_last_flush(tmp_path: Path) -> None:
    """Without close (a crash): everything older than flush_ms reads back."""
    config = Config().with_updates(recording={"flush_ms": 200})
    clock = ManualClock(0.0)
    rec = Recorder(config, clock, out_dir=tmp_path)
    rec.open()
    for i in range(100):  # 1 s at 100 Hz
        rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=i * 0.001, right_m_s=0.0))
        clock.advance(0.01)
    assert rec.path is not None
    partial = read_recording(rec.path)
    assert not partial.complete
    last_t_s = partial.topic("/drive")[-1].log_time_ns * 1e-9
    assert 0.99 - 0.2 <= last_t_s <= 0.99
    clock.advance(0.5)
    rec.tick()  # idle flush: the remaining messages reach the file without another write
    assert read_recording(rec.path).topic("/drive")[-1].log_time_ns == pytest.approx(0.99e9)
    rec.close()
    assert read_recording(rec.path or Path(rec.stats().files[-1])).complete


def test_files_rotate_by_age_and_size(tmp_path: Path) -> None:
    config = Config().with_updates(recording={"rotate_s": 2.0, "rotate_mb": 0.05, "flush_ms": 10})
    rng = np.random.default_rng(3)
    clock = ManualClock(0.0)
    with Recorder(config, clock, out_dir=tmp_path) as rec:
        for _ in range(50):  # 5 s of drive commands: rotates on age
            rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=0.1, right_m_s=0.1))
            clock.advance(0.1)
        age_files = len(rec.stats().files)
        clock2_start = clock.now_s()
        for _ in range(20):  # 20 noisy scans (about 10 kB each compressed) in 0.2 s: rotates on size
            s = _scan(clock.now_s())
            rec.scan(LidarScan(t_s=s.t_s, device_t_ms=0, first_step=0, angle_min_rad=s.angle_min_rad,
                               angle_increment_rad=s.angle_increment_rad,
                               ranges_m=s.ranges_m + rng.normal(0, 0.01, s.ranges_m.shape), codes=s.codes))
            clock.advance(0.01)
        assert clock.now_s() - clock2_start < 2.0
        stats = rec.stats()
    assert age_files == 3
    assert len(stats.files) > age_files + 1
    total = sum(len(read_recording(f).messages) for f in stats.files)
    assert total == 70 == stats.messages
    assert all(read_recording(f).complete for f in stats.files)
    assert sorted(os.listdir(tmp_path)) == sorted(Path(f).name for f in stats.files)


def test_channel_filter_and_disabled_recording(tmp_path: Path) -> None:
    clock = ManualClock(0.0)
    config = Config().with_updates(recording={"channels": ["/pose", "/state"]})
    with Recorder(config, clock, out_dir=tmp_path) as rec:
        _write_everything(rec, clock)
        path = rec.path
    assert path is not None
    assert read_recording(path).topics == {"/pose": "foxglove.PoseInFrame", "/state": "marted.State"}
    off = tmp_path / "off"
    with Recorder(Config().with_updates(recording={"enabled": False}), clock, out_dir=off) as rec:
        _write_everything(rec, clock)
        assert rec.path is None
    assert not off.exists()


def test_sinks_see_every_message_even_without_a_file(tmp_path: Path) -> None:
    seen: list[tuple[str, str, int]] = []

    class Sink:
        def message(self, topic: str, schema: object, log_time_ns: int, data: bytes) -> None:
            seen.append((topic, schema.name, log_time_ns))  # type: ignore[attr-defined]

    clock = ManualClock(2.0)
    rec = Recorder(Config().with_updates(recording={"enabled": False}), clock, out_dir=tmp_path)
    rec.add_sink(Sink())
    rec.open()
    _write_everything(rec, clock)
    rec.close()
    assert {t: s for t, s, _ in seen} == EXPECTED
    assert seen[0][2] == 2_000_000_000


def test_log_lines_reach_the_log_channel(tmp_path: Path) -> None:
    clock = ManualClock(5.0)
    logger = logging.getLogger("marted.test_recorder")
    logger.setLevel(logging.INFO)
    with Recorder(Config(), clock, out_dir=tmp_path) as rec:
        rec.attach_structlog()
        logger.warning("gyro drift %.3f dps", 0.012)
        logger.debug("below the logger level: not recorded")
        path = rec.path
    logger.error("after close: not recorded")
    assert path is not None
    logs = [Log.FromString(m.data) for m in read_recording(path).topic("/log")]
    assert [(lg.level, lg.name, lg.message) for lg in logs] == [
        (Log.WARNING, "marted.test_recorder", "gyro drift 0.012 dps")]
    assert fx.seconds(logs[0].timestamp) == 5.0


def test_write_errors_never_reach_the_caller(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    clock = ManualClock(0.0)
    rec = Recorder(Config(), clock, out_dir=tmp_path / "rec")
    rec.open()
    path = rec.path
    assert path is not None
    # The file's descriptor goes bad under the recorder (as a yanked USB stick would).
    os.close(rec._file.fileno())  # type: ignore[union-attr]
    with caplog.at_level(logging.ERROR):
        for _ in range(60):
            rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=0.0, right_m_s=0.0))
            clock.advance(0.1)
    stats = rec.stats()
    rec.close()
    assert stats.dropped >= 1 and "Bad file descriptor" in stats.last_error
    assert any("recording stopped" in r.message for r in caplog.records)
    # After the retry interval a new file was started and took the later messages.
    assert len(stats.files) == 2
    assert len(read_recording(stats.files[1]).topic("/drive")) >= 5


def test_bad_files_raise_clear_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecorderError, match=r"junk.mcap is not an MCAP file"):
        read_recording(junk)
    with pytest.raises(RecorderError, match=r"cannot read .*missing.mcap"):
        read_recording(tmp_path / "missing.mcap")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecorderError, match=r"cannot record to .*file/sub"):
        Recorder(Config(), ManualClock(), out_dir=blocker / "sub").open()


CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from marted.clock import MonotonicClock
    from marted.config import Config
    from marted.io.recorder import Recorder
    from marted.messages import DriveCommand
    clock = MonotonicClock()
    rec = Recorder(Config(), clock, out_dir=Path(sys.argv[1]))
    rec.open()
    print(rec.path, flush=True)
    i = 0
    while True:
        rec.drive(DriveCommand(t_s=float(i), left_m_s=0.0, right_m_s=0.0))
        print(i, clock.now_s(), flush=True)  # after the write: this message is in the recorder
        i += 1
        time.sleep(0.01)
""")


def test_kill_9_mid_run_leaves_a_readable_file(tmp_path: Path) -> None:
    """A real recording process killed with SIGKILL loses at most flush_ms (500 ms default)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        path = Path(proc.stdout.readline().strip())
        last, last_t_s = -1, 0.0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5:
            i, t = proc.stdout.readline().split()
            last, last_t_s = int(i), float(t)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        for line in proc.stdout:  # lines already written before the kill
            i, t = line.split()
            last, last_t_s = int(i), float(t)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    r = read_recording(path)
    assert not r.complete
    drives = [m.decode()["t_s"] for m in r.topic("/drive")]
    assert drives == [float(i) for i in range(len(drives))]  # nothing garbled, in order
    # Lost: what the child had handed to the recorder after the last message that reads back.
    lost_s = last_t_s - r.topic("/drive")[-1].log_time_ns * 1e-9
    assert last > 100
    assert 0.0 <= lost_s <= Config().recording.flush_ms / 1000.0 + 0.1, (
        f"lost {last - drives[-1]} messages, {lost_s:.3f} s")


def test_a_failing_sink_loses_nothing_in_the_file(tmp_path: Path) -> None:
    class Broken:
        def message(self, topic: str, schema: object, log_time_ns: int, data: bytes) -> None:
            raise ConnectionError("viewer went away")

    clock = ManualClock(0.0)
    with Recorder(Config(), clock, out_dir=tmp_path) as rec:
        rec.add_sink(Broken())
        for i in range(5):
            rec.state(float(i), "drive")
        stats = rec.stats()
        path = rec.path
    assert stats.sink_errors == 5 and stats.messages == 5
    assert path is not None and len(read_recording(path).topic("/state")) == 5


def test_every_file_carries_the_metadata_records(tmp_path: Path) -> None:
    import json

    import marted

    clock = ManualClock(1.0)
    config = Config().with_updates(sim={"seed": 42}, recording={"rotate_s": 1.0})
    rec = Recorder(config, clock, out_dir=tmp_path)
    with rec:
        rec.metadata("world", {"seed": "42", "world_json": "{}"})
        rec.imu(ImuSample(t_s=1.0, device_t_ms=0, accel_g=(0.0, 0.0, -1.0), gyro_dps=(0.0, 0.0, 0.0)))
        clock.advance(1.5)  # rotates
        rec.imu(ImuSample(t_s=2.5, device_t_ms=1500, accel_g=(0.0, 0.0, -1.0), gyro_dps=(0.0, 0.0, 0.0)))
    files = rec.stats().files
    assert len(files) == 2
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_header().library == f"marted {marted.__version__}"
            records = {m.name: m.metadata for m in reader.iter_metadata()}
        assert set(records) == {"marted", "world"}
        assert records["marted"]["version"] == marted.__version__ and records["marted"]["seed"] == "42"
        assert Config.model_validate_json(records["marted"]["config_json"]) == config
        assert json.loads(records["marted"]["backends"])["imu"] == config.backends.imu
        assert records["world"]["seed"] == "42"


def test_angles_come_in_degrees_beside_radians(tmp_path: Path) -> None:
    clock = ManualClock(1.0)
    with Recorder(Config(), clock, out_dir=tmp_path) as rec:
        rec.attitude(Attitude(t_s=1.0, roll_rad=math.radians(2.0), pitch_rad=math.radians(-3.0), yaw_rad=math.pi))
        rec.gimbal(GimbalState(t_s=1.0, roll_rad=math.radians(1.5), pitch_rad=0.1, target_roll_rad=0.0,
                               target_pitch_rad=0.1))
        path = rec.path
    assert path is not None
    recording = read_recording(path)
    att = recording.topic("/attitude")[0].decode()
    assert (att["roll_deg"], att["pitch_deg"], att["yaw_deg"]) == pytest.approx((2.0, -3.0, 180.0))
    gim = recording.topic("/gimbal")[0].decode()
    assert gim["roll_deg"] == pytest.approx(1.5) and gim["target_pitch_deg"] == pytest.approx(math.degrees(0.1))
