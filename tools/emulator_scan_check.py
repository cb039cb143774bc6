"""Scans through the emulators against what the simulator cast: their time stamps and gimbal angles.

Runs one ``marted sim --through-emulators`` mission in virtual time and matches every scan the
daemon publishes (after the real client and the daemon's gimbal stamping) to the scan the SCIP
emulator's source cast, by its distances: the stamp's error is the published ``t_s`` minus the
cast's time, the gimbal's the stamped angles minus the servo angles the cast used. ``--load N``
runs N busy processes beside it (a shared machine, a campaign's other workers); the truth
path's hash tells runs that drove alike, ``wall_s`` what the run cost.

    python tools/emulator_scan_check.py --seed 8 --duration-s 60 --load 2
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _burn(stop_at: float) -> None:
    while time.monotonic() < stop_at:
        pass


def check(seed: int, duration_s: float, config_path: str, grace_s: float = 0.0005) -> dict[str, Any]:
    from marted import clock, topics
    from marted.config import load
    from marted.drivers.hokuyo.scan_source import SimScanSource
    from marted.estimator import Estimator
    from marted.simrun import run_mission

    config = load(config_path).with_updates(sim={"seed": seed}, mission={"duration_s": duration_s})
    Estimator(config).warm_up()
    cast: dict[bytes, tuple[float, float, float]] = {}
    original = SimScanSource.scan_at

    def logged(self: SimScanSource, t_s: float) -> Any:
        record = original(self, t_s)
        roll, pitch = self._rig.servos.angles_at(t_s)
        first, last = config.lidar.first_step, config.lidar.last_step
        cast[record.distances_mm[first:last + 1].tobytes()] = (t_s, roll, pitch)
        return record

    published: list[tuple[float, float, float, bytes]] = []

    async def hook(daemon: Any, rig: Any) -> None:
        def on_scan(scan: Any) -> None:
            mm = np.where(scan.valid, np.rint(scan.ranges_m * 1000.0), scan.codes).astype(np.uint32)
            published.append((scan.t_s, scan.gimbal_roll_rad, scan.gimbal_pitch_rad, mm.tobytes()))
        daemon.bus.subscribe(topics.SCAN, on_scan)

    SimScanSource.scan_at = logged  # type: ignore[method-assign]
    wall0 = time.perf_counter()
    try:
        outcome = clock.run(run_mission(config, through_emulators=True, hook=hook), virtual=True,
                            real_io_grace_s=grace_s)
    finally:
        SimScanSource.scan_at = original  # type: ignore[method-assign]
    dt_ms, roll_mrad, pitch_mrad = [], [], []
    unmatched = 0
    for t_s, roll, pitch, key in published:
        truth = cast.get(key)
        if truth is None:
            unmatched += 1
            continue
        dt_ms.append((t_s - truth[0]) * 1000.0)
        roll_mrad.append((roll - truth[1]) * 1000.0)
        pitch_mrad.append((pitch - truth[2]) * 1000.0)

    def stats(v: list[float]) -> dict[str, float]:
        a = np.abs(np.asarray(v)) if v else np.zeros(1)
        return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
                "max": round(float(a.max()), 3)}

    s = outcome.summary
    path = hashlib.sha256(np.asarray(outcome.driven_xy).tobytes()).hexdigest()[:12]
    return {"seed": seed, "success": s["success"], "cycles": s["cycles"], "ended": s["ended"][:80],
            "wall_s": round(time.perf_counter() - wall0, 1), "truth_path": path,
            "scans": len(published), "unmatched": unmatched, "stamp_error_ms": stats(dt_ms),
            "gimbal_roll_error_mrad": stats(roll_mrad), "gimbal_pitch_error_mrad": stats(pitch_mrad)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=8)
    parser.add_argument("--duration-s", type=float, default=60.0)
    parser.add_argument("--config", default="configs/sim.toml")
    parser.add_argument("--load", type=int, default=0, help="busy processes beside the mission")
    parser.add_argument("--grace-ms", type=float, default=0.5,
                        help="real time the loop waits for real I/O before each virtual jump (marted sim: 0.5)")
    args = parser.parse_args()
    if not 0 <= args.load <= 16 or args.duration_s <= 0 or not 0 <= args.grace_ms <= 100:
        print("emulator_scan_check: --load must be 0..16, --duration-s positive, --grace-ms 0..100",
              file=sys.stderr)
        return 2
    burners = [multiprocessing.Process(target=_burn, args=(time.monotonic() + 3600.0,), daemon=True)
               for _ in range(args.load)]
    for p in burners:
        p.start()
    try:
        print(json.dumps(check(args.seed, args.duration_s, args.config, args.grace_ms * 1e-3)))
    finally:
        for p in burners:
            p.terminate()
    return 0


if __name__ == "__main__":
    sys.exit(main())
