#!/usr/bin/env python3
"""Detection campaign on independent clouds (tools/independent_clouds.py): shuffled N x 3.

    .venv/bin/python tools/independent_campaign.py --first-seed 0 --seeds 10 [--ordered] [--json FILE]

Per seed and ground (gentle, rough): one scene of 2-4 rocks and craters 2.5-3.5 m ahead and one
without obstacles. Every rock (85-150 mm) and crater (100-150 mm deep) within 3 m of the sensor
must be found (a detection of its kind centred within its radius, 100 mm at least); a detection
further than its radius + 0.15 m from every obstacle is false. Seeds 0-9, 20-29, 100-119 and
200-219 tuned the detector; 300-339 are held out. ``--ordered`` also runs the same sweeps in
scan order.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from independent_clouds import SENSOR_HEIGHT_M, STEP_RAD, Obstacle, campaign_scene, render

from marted.config import Config
from marted.perception.detect import detect, detect_sweep
from marted.perception.sweep import Sweep

# kind, size (rock footprint, crater diameter), height or depth, distance ahead
SINGLE = [("rock", 0.17, 0.085, 1.5), ("rock", 0.17, 0.085, 2.5), ("rock", 0.23, 0.115, 2.5),
          ("crater", 0.475, 0.15, 1.5), ("crater", 0.475, 0.15, 2.5)]


def _sweep(pitches: np.ndarray, ranges: np.ndarray) -> Sweep:
    R = np.empty((pitches.size, 3, 3))
    for k, p in enumerate(pitches):
        c, s = math.cos(p), math.sin(p)
        R[k] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    pos = np.tile([0.0, 0.0, SENSOR_HEIGHT_M], (pitches.size, 1))
    return Sweep(R, pos, (np.arange(ranges.shape[1]) - 540) * STEP_RAD, ranges)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--ordered", action="store_true", help="also detect on the ordered sweeps")
    ap.add_argument("--single", action="store_true",
                    help="also the thesis test on gentle ground: 85 mm rocks at 1.5 and 2.5 m, 115 mm at 2.5 m, "
                         "475 x 150 mm craters at 1.5 and 2.5 m, one per cloud")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    pc = Config().perception
    sensor = (0.0, 0.0, SENSOR_HEIGHT_M)
    modes = ["cloud", "ordered"] if args.ordered else ["cloud"]
    found = {(m, tag): [0, 0] for m in modes for tag in ("layouts", "single")}
    false = {m: 0 for m in modes}
    lines: list[str] = []
    times: list[float] = []
    t0 = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        scenes: list[tuple[str, int, str, bool, list[Obstacle], np.ndarray, np.ndarray, np.ndarray]] = []
        for ground in ("gentle", "rough"):
            for empty in (False, True):
                truth = campaign_scene(seed, ground, empty)
                cloud, pitches, ranges = render(truth, ground, seed + (50_000 if empty else 0))
                scenes.append(("layouts", seed, ground, empty, truth, cloud, pitches, ranges))
        if args.single:
            # The thesis test on gentle ground: one obstacle straight ahead at 1.5 or 2.5 m.
            for k, (kind, size, h, d) in enumerate(SINGLE):
                truth = [Obstacle(kind, d, 0.0, size, h)]
                cloud, pitches, ranges = render(truth, "gentle", 70_000 + 10 * seed + k)
                scenes.append(("single", seed, "gentle", False, truth, cloud, pitches, ranges))
        for tag, seed, ground, empty, truth, cloud, pitches, ranges in scenes:
            for mode in modes:
                a = time.perf_counter()
                if mode == "cloud":
                    det = detect(cloud, pc, sensor)
                else:
                    det = detect_sweep(_sweep(pitches, ranges), pc)
                if mode == "cloud":
                    times.append(1e3 * (time.perf_counter() - a))
                for t in truth:
                    if math.hypot(t.x_m, t.y_m) > 3.0:
                        continue
                    tol = max(0.1, t.size_m / 2)
                    ok = any(o.kind == t.kind and math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= tol
                             for o in det.obstacles)
                    found[mode, tag][0] += 1
                    found[mode, tag][1] += ok
                    if not ok:
                        lines.append(f"  {mode} {tag} seed {seed} {ground}: missed {t.kind} {1000 * t.size_m:.0f} mm, "
                                     f"{1000 * t.height_m:.0f} mm at {math.hypot(t.x_m, t.y_m):.2f} m")
                for o in det.obstacles:
                    if not any(math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) <= t.size_m / 2 + 0.15 for t in truth):
                        false[mode] += 1
                        lines.append(f"  {mode} seed {seed} {ground}{' empty' if empty else ''}: false {o.kind} "
                                     f"at {o.x_m:.2f}, {o.y_m:.2f}")
    for line in lines:
        print(line)
    seeds = f"seeds {args.first_seed}-{args.first_seed + args.seeds - 1}"
    for m in modes:
        single = found[m, "single"]
        extra = f"; thesis test {single[1]}/{single[0]}" if single[0] else ""
        print(f"{m} ({seeds}): layouts {found[m, 'layouts'][1]}/{found[m, 'layouts'][0]} found within 3 m{extra}, "
              f"{false[m]} false obstacles")
    print(f"detect on the shuffled clouds: median {float(np.median(times)):.1f} ms ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        doc = {"found": {f"{m} {t}": v for (m, t), v in found.items()}, "false": false, "missed": lines}
        Path(args.json).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
