"""Localization campaign on scans from an independent generator (issue 18).

    .venv/bin/python tools/localization_independent.py [--seeds 5000000:5010000] [--json FILE] [--trials FILE]

Every seed draws one scene (tools/independent_scans.py: wall gaps with structure behind, walls
with one end missing, pillars, people outside, dust, mixed pixels, range-proportional noise) and
one rover pose anywhere in the arena at any heading, and localizes the scan twice: with a yaw
hint (AHRS-like, off by up to +-15 deg) and with a position prior (the tracker's pose, off by a
draw from its own sigma). Reported: wrong fixes accepted (> 0.25 m or > 5 deg off), refusals per
mode, position p95 and yaw p99 of the accepted fixes, and the fix time. Seeds 0-7999 and
800000-809999 were used for tuning; 700000-701999 and 5000000-5009999 are held out (never looked
at while tuning).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import independent_scans as gen

from marted.config import Config
from marted.localization import Fix, PosePrior
from marted.localization.warm import warm_up

WRONG_M = 0.25
WRONG_DEG = 5.0
HINT_ERROR_DEG = 15.0


@dataclass(frozen=True)
class Trial:
    seed: int
    mode: str
    ok: bool
    reason: str
    confidence: float
    position_error_m: float
    yaw_error_deg: float
    elapsed_ms: float

    @property
    def wrong(self) -> bool:
        return self.ok and (self.position_error_m > WRONG_M or self.yaw_error_deg > WRONG_DEG)


def scan_for_seed(seed: int, lidar_forward_m: float = 0.35) -> tuple[gen.Scene, tuple[float, float, float],
                                                                       np.ndarray, np.random.Generator]:
    """The scene, sensor pose and ranges of one seed (and the generator, for the trial draws)."""
    rng = np.random.default_rng(seed)
    scene = gen.random_scene(rng)
    body, sensor = gen.sample_pose(rng, lidar_forward_m)
    gen.add_pillars(scene, rng, body, int(rng.integers(0, 3)))
    ranges = gen.simulate(scene, *sensor, rng)
    return scene, sensor, ranges, rng


def _judge(seed: int, mode: str, fix: object, truth: tuple[float, float, float], elapsed_ms: float) -> Trial:
    assert isinstance(fix, Fix)
    if not fix.ok:
        return Trial(seed, mode, False, fix.reason, fix.confidence, math.inf, math.inf, elapsed_ms)
    dyaw = (fix.yaw_rad - truth[2] + math.pi) % (2 * math.pi) - math.pi
    return Trial(seed, mode, True, "", fix.confidence, math.hypot(fix.x_m - truth[0], fix.y_m - truth[1]),
                 abs(math.degrees(dyaw)), elapsed_ms)


def run(seeds: range, config: Config | None = None) -> list[Trial]:
    cfg = config or Config()
    loc = warm_up(cfg.rover, cfg.arena, cfg.localization)
    trials: list[Trial] = []
    for seed in seeds:
        _scene, truth, ranges, rng = scan_for_seed(seed, cfg.rover.lidar_forward_m)
        hint = truth[2] + math.radians(rng.uniform(-HINT_ERROR_DEG, HINT_ERROR_DEG))
        t0 = time.perf_counter()
        fix = loc.fix(gen.ANGLES_RAD, ranges, yaw_hint_rad=hint)
        trials.append(_judge(seed, "hint", fix, truth, (time.perf_counter() - t0) * 1e3))
        sigma_m = float(rng.uniform(0.05, 0.3))
        sigma_yaw = math.radians(3.0)
        prior = PosePrior(truth[0] + rng.normal(0.0, sigma_m), truth[1] + rng.normal(0.0, sigma_m),
                          truth[2] + rng.normal(0.0, sigma_yaw), sigma_m, sigma_yaw)
        t0 = time.perf_counter()
        fix = loc.fix(gen.ANGLES_RAD, ranges, prior=prior)
        trials.append(_judge(seed, "prior", fix, truth, (time.perf_counter() - t0) * 1e3))
    return trials


def summarize(trials: list[Trial]) -> dict[str, object]:
    def pct(v: list[float], q: float) -> float:
        return round(float(np.percentile(v, q)), 4) if v else math.nan

    ok = [t for t in trials if t.ok and not t.wrong]
    out: dict[str, object] = {
        "trials": len(trials),
        "wrong_fixes_accepted": sum(t.wrong for t in trials),
        "wrong_seeds": sorted({(t.seed, t.mode) for t in trials if t.wrong}),
    }
    for mode in ("hint", "prior"):
        ts = [t for t in trials if t.mode == mode]
        refused = [t for t in ts if not t.ok]
        out[f"refusals_{mode}"] = len(refused)
        out[f"refusal_rate_{mode}_pct"] = round(100.0 * len(refused) / max(len(ts), 1), 3)
        out[f"refused_seeds_{mode}"] = [(t.seed, t.reason[:60]) for t in refused][:20]
    out["position_mm"] = {"p50": pct([1e3 * t.position_error_m for t in ok], 50),
                          "p95": pct([1e3 * t.position_error_m for t in ok], 95),
                          "p99": pct([1e3 * t.position_error_m for t in ok], 99)}
    out["yaw_deg"] = {"p50": pct([t.yaw_error_deg for t in ok], 50), "p99": pct([t.yaw_error_deg for t in ok], 99)}
    conf = [t.confidence for t in ok]
    out["confidence_of_right_fixes"] = {"min": pct(conf, 0), "p1": pct(conf, 1), "p5": pct(conf, 5)}
    out["fix_ms"] = {"p50": pct([t.elapsed_ms for t in trials], 50), "p99": pct([t.elapsed_ms for t in trials], 99)}
    pos, yaw = out["position_mm"], out["yaw_deg"]
    assert isinstance(pos, dict) and isinstance(yaw, dict)
    out["goals_met"] = bool(out["wrong_fixes_accepted"] == 0 and float(out["refusal_rate_hint_pct"]) <= 0.5
                            and out["refusals_prior"] == 0 and pos["p95"] <= 3.0 and yaw["p99"] <= 0.1)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="5000000:5010000",
                        help="FIRST:END (end excluded); tuning 0:8000 and 800000:810000, held out "
                             "700000:702000 and 5000000:5010000 (default)")
    parser.add_argument("--json", metavar="FILE", help="also write the document here")
    parser.add_argument("--trials", metavar="FILE", help="also write every trial here, one JSON line each")
    args = parser.parse_args(argv)
    first, end = (int(v) for v in args.seeds.split(":"))
    trials = run(range(first, end))
    if args.trials:
        Path(args.trials).write_text("".join(json.dumps(dataclasses.asdict(t)) + "\n" for t in trials),
                                     encoding="utf-8")
    s = summarize(trials)
    doc = {"seeds": args.seeds, **s}
    text = json.dumps(doc, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0 if s["goals_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
