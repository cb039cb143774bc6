"""One-shot CLI times: ``marted detect``, ``plan`` and ``localize`` in fresh processes against
the same operation warm, measured in the same run.

Each CLI loads its kernels (numba cache) before its clock starts and prints ``elapsed_ms``:
the operation itself (detect: the detection on the read cloud; plan: ``Planner.plan`` on the
read grid, the rover's inflation discs for its resolution computed before; localize: reading
the CSV and the fix). Not in it: interpreter start, imports and the kernel loading (seconds).
A fresh process pays what the warm-up does not cover: a kernel signature it did not load (a
read-only array, integer coordinates), first-touch allocations. Every round runs the CLI once
in a fresh process, then
the same call ``WARM_CALLS`` times in this (warm) process; the figures are the medians and
their ratio (issue 18 asks within 1.5x).

    .venv/bin/python -m marted.bench.oneshot [--runs 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

WARM_CALLS = 3


def _marted() -> list[str]:
    exe = Path(sys.executable).with_name("marted")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "marted.cli"]


def _detect_case(d: Path) -> tuple[list[str], Callable[[], float]]:
    from marted.bench.cases_perception import bench_cloud
    from marted.config import Config
    from marted.io.pcd import read_cloud
    from marted.perception.detect import detect
    from marted.perception.warm import warm_up

    cloud, _scene = bench_cloud()
    path = d / "cloud.npy"
    np.save(path, cloud)
    pc = Config().perception
    sensor = (0.0, 0.0, Config().rover.lidar_height_m)
    points = read_cloud(str(path)).points_m  # the array the CLI gets (read-only)
    warm_up(pc, sensor[2])

    def warm() -> float:
        t0 = time.perf_counter()
        detect(points, pc, sensor)
        return (time.perf_counter() - t0) * 1e3

    return ["detect", "--cloud", str(path)], warm


def _plan_case(d: Path) -> tuple[list[str], Callable[[], float]]:
    from marted.config import Config
    from marted.io.grid import read_grid, write_grid
    from marted.messages import Waypoint
    from marted.planning.layout import random_rmc_layout
    from marted.planning.planner import Planner
    from marted.planning.warm import warm_up

    path = d / "arena.yaml"
    write_grid(path, random_rmc_layout(0, 0.05).grid)
    config = Config()
    grid = read_grid(path)
    warm_up()

    def warm() -> float:
        planner = Planner(config.rover, config.planning)  # a fresh planner, as the CLI's
        t0 = time.perf_counter()
        planner.plan(grid, Waypoint(0.75, 1.2, 0.0), (6.0, 2.0), math.radians(90.0))
        return (time.perf_counter() - t0) * 1e3

    return ["plan", "--map", str(path), "--start", "0.75,1.2,0", "--goal", "6,2,90"], warm


def _localize_case(d: Path) -> tuple[list[str], Callable[[], float]]:
    from marted.bench.cases_localization import Scene, campaign_config
    from marted.config import Config
    from marted.io.scans import format_scan_csv, read_scan_csv
    from marted.localization.warm import warm_up

    scene = Scene(campaign_config())
    _angles, ranges = scene.scan(np.array([1.0, 2.0, math.pi / 2]), np.random.default_rng(21))
    path = d / "scan.csv"
    path.write_text(format_scan_csv(ranges))
    config = Config()
    localizer = warm_up(config.rover, config.arena, config.localization)

    def warm() -> float:
        t0 = time.perf_counter()
        scan = read_scan_csv(path)
        localizer.fix(scan.angles_rad, scan.ranges_m, initial=True)
        return (time.perf_counter() - t0) * 1e3

    return ["localize", "--initial", "--scan", str(path)], warm


CASES: dict[str, Callable[[Path], tuple[list[str], Callable[[], float]]]] = {
    "detect": _detect_case, "plan": _plan_case, "localize": _localize_case}


def _fresh(cmd: list[str]) -> float:
    out = subprocess.run(_marted() + cmd, capture_output=True, text=True, check=False)
    if out.returncode not in (0, 1):
        raise RuntimeError(f"marted {' '.join(cmd)} exited {out.returncode}: {out.stderr.strip()}")
    return float(json.loads(out.stdout.splitlines()[0])["elapsed_ms"])


def measure(name: str, runs: int, d: Path) -> dict[str, float]:
    """Medians of ``runs`` fresh processes and of the warm calls interleaved with them."""
    cmd, warm = CASES[name](d)
    warm()
    fresh_ms: list[float] = []
    warm_ms: list[float] = []
    for _ in range(runs):
        fresh_ms.append(_fresh(cmd))
        warm_ms.extend(warm() for _ in range(WARM_CALLS))
    f, w = float(np.median(fresh_ms)), float(np.median(warm_ms))
    return {"fresh_median_ms": f, "warm_median_ms": w, "ratio": f / w, "runs": runs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10, help="fresh processes per command (default 10)")
    ap.add_argument("--only", nargs="+", choices=sorted(CASES), default=sorted(CASES))
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    if args.runs < 1:
        print("oneshot: --runs must be at least 1", file=sys.stderr)
        return 2
    doc: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            doc[name] = r = measure(name, args.runs, Path(tmp))
            print(f"marted {name:9s} fresh median {r['fresh_median_ms']:8.2f} ms, warm median "
                  f"{r['warm_median_ms']:8.2f} ms: {r['ratio']:.2f}x over {args.runs} fresh processes", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
