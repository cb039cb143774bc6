#!/usr/bin/env python3
"""The attitude campaigns of issue 3 over 20 seeds (the tests run 3 of them).

1. thesis mode, still rover, 1044 noise model: when the roll/pitch error first passes 1.07 deg;
2. fused mode, 600 s drive with turns and bumps, one zeroing at the start: roll/pitch error
   RMS and max, and the SASS residual scan-plane tilt (p99, max) with the servo model; once
   with the IMU alone and once with the wheel-odometry forward speed as AHRS input (50 ms
   updates held, slip U(0, 0.05)), on the same drive and IMU samples.

Usage: ``.venv/bin/python tools/attitude_campaign.py [--seeds 20] [--json FILE]``. Exit code 0
when the speed-input variant (the daemon's) meets the goals; the IMU-only figures are reported
for the fallback without odometry.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--still-s", type=float, default=300.0, help="length of the thesis still run")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)

    from marted.attitude import drive_profile
    from marted.bench import attitude_campaign as campaign
    from marted.config import Config

    config = Config()
    limit = math.radians(1.07)
    t0 = time.perf_counter()
    thesis: list[float | None] = []
    for seed in range(args.seeds):
        profile = campaign.still_profile(args.still_s, config.imu.data_interval_ms / 1000.0)
        r = campaign.run_drive(seed, config, "thesis", profile=profile, with_sass=False)
        t = r.first_exceed_s(limit)
        # Report time since the end of the zeroing window (the AHRS start).
        thesis.append(None if t is None else round(t - float(r.t_s[0]), 2))
    passed = [t for t in thesis if t is not None]
    print(f"thesis mode, still rover, error > 1.07 deg after (s since zeroing): {thesis}")
    if passed:
        print(f"  passed in {len(passed)}/{len(thesis)} seeds; median {statistics.median(passed):.1f} s, "
              f"min {min(passed):.1f} s, max {max(passed):.1f} s")

    goals = {"roll_rms_deg": 0.1, "pitch_rms_deg": 0.1, "roll_max_deg": 0.3, "pitch_max_deg": 0.3,
             "scan_tilt_p99_deg": 0.5}
    header = (f"{'seed':>4} {'roll_rms':>9} {'pitch_rms':>9} {'roll_max':>9} {'pitch_max':>9} "
              f"{'tilt_p99':>9} {'tilt_max':>9} {'moving':>7}")
    rows: dict[str, list[dict[str, float]]] = {"imu_only": [], "with_speed": []}
    still_start_s = config.attitude.zeroing_window_s + config.sim.imu.zero_duration_ms / 1000.0
    for seed in range(args.seeds):
        profile = drive_profile.generate(seed, args.duration_s, config.imu.data_interval_ms / 1000.0, still_start_s)
        samples = campaign.simulate_samples(profile, config, seed + 7919)
        for variant, with_speed in (("imu_only", False), ("with_speed", True)):
            r = campaign.run_drive(seed, config, "fused", args.duration_s, with_sass=True, profile=profile,
                                   samples=samples, with_speed=with_speed)
            s = r.summary()
            s["seed"] = seed
            s["moving_fraction"] = r.moving_fraction
            rows[variant].append(s)
    worst: dict[str, dict[str, float]] = {}
    worst_seed: dict[str, dict[str, int]] = {}
    ok = True
    for variant, title in (("imu_only", "IMU only"), ("with_speed", "with odometry speed input")):
        print(f"\nfused mode, {args.duration_s:g} s drive, one zeroing at the start, {title}")
        print(header)
        for s in rows[variant]:
            print(f"{int(s['seed']):4d} {s['roll_rms_deg']:9.3f} {s['pitch_rms_deg']:9.3f} {s['roll_max_deg']:9.3f} "
                  f"{s['pitch_max_deg']:9.3f} {s['scan_tilt_p99_deg']:9.3f} {s['scan_tilt_max_deg']:9.3f} "
                  f"{s['moving_fraction']:7.2f}")
        keys = [k for k in rows[variant][0] if k.endswith("_deg")]
        worst[variant] = {k: max(row[k] for row in rows[variant]) for k in keys}
        worst_seed[variant] = {}
        for k in keys:
            worst_row = max(rows[variant], key=lambda row: row[k])
            worst_seed[variant][k] = int(worst_row["seed"])
        print("worst " + " ".join(f"{k}={v:.3f} (seed {worst_seed[variant][k]})" for k, v in worst[variant].items()))
        met = all(worst[variant][k] <= v for k, v in goals.items())
        print(f"goals {'met' if met else 'NOT met'} over {args.seeds} seeds ({title})")
        # The daemon runs with the speed input; the IMU-only figures are the fallback's.
        ok = ok and (met or variant == "imu_only")
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"thesis_exceed_s": thesis, "fused": rows, "worst": worst, "worst_seed": worst_seed,
                       "goals": goals, "ok": ok}, f,
                      indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
