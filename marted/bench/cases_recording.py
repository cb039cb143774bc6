"""Recording overhead per message type and per second of mission traffic; operator telemetry.

The recorder writes to a temporary directory on the same filesystem as ``/tmp`` with the default
config (zstd chunks of 256 kB, flush every 500 ms). ``recording.mission_second`` writes the
traffic of one second of a run: 62.5 IMU samples (16 ms), 40 scans (25 ms), 10 gimbal states,
20 drive commands and odometry readings, 40 poses and transforms, one state change and log
line; its median over 1000 ms is the recorder's share of one core. Telemetry bytes per minute
at the default rate are fixed by the frame layout: the note states them, and
``tests/protocol/test_operator_link.py`` counts them on the wire.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from marted.bench import BenchCase
from marted.clock import ManualClock
from marted.config import Config
from marted.io.recorder import Recorder
from marted.messages import (
    DriveCommand,
    GimbalState,
    ImuSample,
    LidarScan,
    OccupancyGrid,
    PointCloud,
    Pose2D,
    WheelOdometry,
)
from marted.operator import protocol as op

_rng = np.random.default_rng(9)


def _recorder() -> tuple[Recorder, ManualClock]:
    clock = ManualClock(1.0)
    rec = Recorder(Config(), clock, out_dir=Path(tempfile.mkdtemp(prefix="marted-bench-rec-")))
    rec.open()
    return rec, clock


def _scan(t_s: float) -> LidarScan:
    ranges = 3.0 + _rng.normal(0.0, 0.01, 1081)
    return LidarScan(t_s=t_s, device_t_ms=0, first_step=0, angle_min_rad=-3 * math.pi / 4,
                     angle_increment_rad=2 * math.pi / 1440, ranges_m=ranges, codes=np.zeros(1081, np.uint8))


def _one(kind: str) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        rec, clock = _recorder()
        imu = ImuSample(t_s=1.0, device_t_ms=16.0, accel_g=(0.01, 0.0, -1.0), gyro_dps=(0.1, -0.1, 0.05))
        scan = _scan(1.0)
        cloud = PointCloud(t_s=1.0, points_m=_rng.uniform(0, 4, (20_000, 3)))
        cells = _rng.integers(0, 4, (76, 148)).astype(np.uint8)
        grid = OccupancyGrid(origin_x_m=0.0, origin_y_m=0.0, resolution_m=0.05, cells=cells)
        calls: dict[str, Callable[[], None]] = {
            "imu": lambda: rec.imu(imu),
            "scan": lambda: rec.scan(scan),
            "cloud": lambda: rec.cloud(cloud),
            "grid": lambda: rec.grid(grid),
        }
        call = calls[kind]

        def step() -> None:
            clock.advance(0.001)
            call()

        return step

    return setup


def _mission_second() -> Callable[[], object]:
    r, clock = _recorder()
    scans = [_scan(1.0) for _ in range(40)]

    def second() -> None:
        t0 = clock.now_s()
        for i in range(1000):  # 1 ms steps; each device at its own period
            t = t0 + i * 1e-3
            clock.set(t)
            if i % 16 == 0:
                r.imu(ImuSample(t_s=t, device_t_ms=t * 1e3, accel_g=(0.01, 0.0, -1.0),
                                gyro_dps=(0.1, -0.1, 0.05)))
            if i % 25 == 0:
                r.scan(scans[i // 25])
                r.pose(Pose2D(t_s=t, x_m=1.0, y_m=2.0, yaw_rad=0.3))
                r.transform(t, "arena", "base_link", (1.0, 2.0, 0.0), (0.01, 0.02, 0.3))
            if i % 50 == 0:
                r.drive(DriveCommand(t_s=t, left_m_s=0.2, right_m_s=0.2))
                r.odometry(WheelOdometry(t_s=t, left_m=1.0, right_m=1.0, left_m_s=0.2,
                                         right_m_s=0.2))
            if i % 100 == 0:
                r.gimbal(GimbalState(t_s=t, roll_rad=0.01, pitch_rad=0.02))
        r.state(t0, "drive", "3 legs")
        r.log(t0, "info", "marted.mission", "leg 2 of 3")
        clock.set(t0 + 1.0)

    return second


def _telemetry_encode() -> Callable[[], object]:
    key = bytes(32)
    t = op.Telemetry(mission_s=123.4, state="drive", x_m=3.2, y_m=1.9, yaw_rad=0.4, progress=0.5, loads=1)
    session = op.Session(0x5EED)
    return lambda: op.encode_telemetry(key, session.id, session.next_tx(), t)


_default = Config().operator
_frame_wire = op.FRAME_BYTES[op.Kind.TELEMETRY] + op.WIRE_OVERHEAD_BYTES
TELEMETRY_BYTES_PER_MIN = 60_000 // _default.telemetry_period_ms * _frame_wire

CASES = [
    BenchCase("recording.imu", "us", _one("imu"), repeats=2000, note="one ImuSample to MCAP (JSON)"),
    BenchCase("recording.scan", "us", _one("scan"), repeats=400, note="one 1081-step LaserScan (protobuf)"),
    BenchCase("recording.cloud_20k", "ms", _one("cloud"), repeats=50, note="20 000-point PointCloud"),
    BenchCase("recording.grid", "us", _one("grid"), repeats=200, note="148 x 76 Grid"),
    BenchCase("recording.mission_second", "ms", _mission_second, repeats=10, goal=50.0,
              note="1 s of run traffic; goal: under 5 % of one core"),
    BenchCase("operator.telemetry_encode", "us", _telemetry_encode, repeats=2000,
              note=f"{TELEMETRY_BYTES_PER_MIN} B/min on the wire at {_default.telemetry_period_ms} ms "
                   f"(budget {_default.budget_bytes_per_min})"),
]
