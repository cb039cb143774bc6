"""``marted zero-gyro``: check stillness, zero the gyro, calibrate gravity, save it atomically.

The procedure is :func:`marted.zeroing.run_zeroing` (the daemon's too), retried as the
config's ``mission.zeroing_attempts`` / ``mission.zeroing_retry_s`` say; exit 3 when the rover
never kept still.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from marted.commands import add_config_argument, config_from_args

NAME = "zero-gyro"
HELP = "zero the IMU gyro on a still rover, report roll/pitch/gravity, write the calibration file"
EXIT_MOVING = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser, required=True)
    parser.add_argument("--no-write", action="store_true", help="report only; keep the calibration file")


async def zero_and_save(config: Any, write: bool = True, rig: Any = None) -> dict[str, Any]:
    """Open the IMU named by the config, run the zeroing, write the calibration; the report."""
    import asyncio

    from marted.clock import LoopClock
    from marted.config import state_path
    from marted.hal import open_imu
    from marted.io.calibration import write_calibration
    from marted.zeroing import ImuZeroingIo, run_zeroing

    clock = LoopClock(asyncio.get_running_loop())
    # Only the IMU is built: zeroing needs no LIDAR, servo or CAN (nor the DBC file).
    families = None
    if rig is not None:
        from marted.sim.backends import factories

        families = {"sim": factories(rig)}
    imu = open_imu(config, clock, families)
    await imu.start()
    try:
        cal = await run_zeroing(ImuZeroingIo(imu, clock), config.attitude,
                                attempts=config.mission.zeroing_attempts, retry_s=config.mission.zeroing_retry_s)
    finally:
        await imu.stop()
    doc = cal.to_json()
    report = {
        "roll_deg": round(math.degrees(cal.roll_rad), 4),
        "pitch_deg": round(math.degrees(cal.pitch_rad), 4),
        "gravity_g": [round(v, 6) for v in cal.gravity_g],
        "gravity_norm_g": round(cal.gravity_norm_g, 6),
        "gyro_bias_dps": [round(v, 5) for v in cal.gyro_bias_dps],
        "samples": cal.samples,
        "window_s": round(cal.window_s, 3),
        "accel_max_dev_g": round(doc["accel_max_dev_g"], 6),
        "gyro_max_dev_dps": round(doc["gyro_max_dev_dps"], 4),
        "calibration": None,
    }
    if write:
        report["calibration"] = str(write_calibration(state_path(config, config.attitude.calibration_path), cal))
    return report


def run(args: argparse.Namespace) -> int:
    from marted import clock
    from marted.attitude.zeroing import RoverMoving

    config = config_from_args(args)
    try:
        report = clock.run(zero_and_save(config, write=not args.no_write), virtual=config.backends.imu == "sim")
    except RoverMoving as err:
        print(f"marted zero-gyro: {err}", file=sys.stderr)
        return EXIT_MOVING
    except OSError as err:
        print(f"marted zero-gyro: cannot write the calibration: {err}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0
