"""``marted localize``: landmark localization of recorded 2D scans against the arena map."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from marted.commands import add_config_argument, config_from_args

NAME = "localize"
HELP = "localize the LIDAR from 2D scans (CSV) against the arena walls; one JSON line per file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scan", metavar="FILE", nargs="+", required=True,
                        help="CSV: one column of 1081 ranges in metres (UTM-30LX step order, <= 0 or "
                             "empty: no return) or two columns angle_deg,range_m")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--initial", action="store_true",
                      help="initial fix: the rover stands in the start zone (breaks the arena's symmetry)")
    mode.add_argument("--yaw-hint", metavar="DEG", type=float,
                      help="AHRS yaw in the arena frame (deg): the candidate nearest to it is taken")
    parser.add_argument("--prior", metavar="X,Y,YAW[,SIGMA_M]", type=_prior,
                        help="where the LIDAR is believed to be (e.g. the tracker's pose): x and y in "
                             "metres, YAW in degrees in the arena frame (like --yaw-hint), SIGMA_M its "
                             f"position sigma in metres (default {DEFAULT_PRIOR_SIGMA_M:g}); candidates "
                             "outside its gate are rejected and it settles ambiguity; with none inside, "
                             "its YAW alone breaks the arena's symmetry")
    add_config_argument(parser)


DEFAULT_PRIOR_SIGMA_M = 0.3


def _prior(text: str) -> tuple[float, float, float, float]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not numbers: {text!r} (X,Y,YAW[,SIGMA_M])") from None
    if len(values) not in (3, 4) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"needs 3 or 4 finite numbers X,Y,YAW[,SIGMA_M], got {text!r}")
    sigma = values[3] if len(values) == 4 else DEFAULT_PRIOR_SIGMA_M
    if sigma <= 0.0:
        raise argparse.ArgumentTypeError(f"SIGMA_M must be positive, got {sigma:g}")
    return values[0], values[1], values[2], sigma


def _num(v: float, digits: int) -> float | None:
    return round(v, digits) if math.isfinite(v) else None


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from marted.io.scans import ScanFileError, read_scan_csv
    from marted.localization import Fix, PosePrior
    from marted.localization.warm import warm_up

    config = config_from_args(args)
    # Loads every kernel first, so elapsed_ms times the localization, not numba's start.
    localizer = warm_up(config.rover, config.arena, config.localization)
    hint = None if args.yaw_hint is None else math.radians(args.yaw_hint)
    prior = None
    if args.prior is not None:
        px, py, pyaw, psigma = args.prior
        prior = PosePrior(px, py, math.radians(pyaw), psigma)
    any_ok = False
    bad_files = 0
    for path in args.scan:
        out: dict[str, Any] = {"file": path}
        t0 = time.perf_counter()
        try:
            scan = read_scan_csv(path)
        except ScanFileError as err:
            fix = Fix.failed(str(err))
            bad_files += 1
            print(f"marted localize: {err}", file=sys.stderr)
        else:
            fix = localizer.fix(scan.angles_rad, scan.ranges_m, initial=args.initial, yaw_hint_rad=hint,
                                prior=prior)
        elapsed_ms = (time.perf_counter() - t0) * 1000.0
        sd = np.sqrt(np.abs(np.diag(fix.cov)))
        out.update({
            "ok": fix.ok,
            "confidence": round(fix.confidence, 4),
            "x_m": _num(fix.x_m, 4),
            "y_m": _num(fix.y_m, 4),
            "yaw_deg": _num(math.degrees(fix.yaw_rad), 3),
            "sigma_x_m": _num(float(sd[0]), 5),
            "sigma_y_m": _num(float(sd[1]), 5),
            "sigma_yaw_deg": _num(math.degrees(float(sd[2])), 4),
            "cov_xy_m2": _num(float(fix.cov[0, 1]), 9),
            "candidates": [{"x_m": round(c.x_m, 4), "y_m": round(c.y_m, 4),
                            "yaw_deg": round(math.degrees(c.yaw_rad), 3), "score": round(c.score, 4),
                            "inliers": c.inliers, "evidence": _num(c.evidence, 1)} for c in fix.candidates],
            "valid_points": fix.valid_points,
            "lines": fix.lines,
            "elapsed_ms": round(elapsed_ms, 3),
            "reason": fix.reason or None,
        })
        any_ok = any_ok or fix.ok
        print(json.dumps(out), flush=True)
    if bad_files:
        return 2
    return 0 if any_ok else 1
