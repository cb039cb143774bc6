"""Localization benchmark and the seeded accuracy campaign against the simulator.

The campaign scene follows issue 4: UTM-30LX noise model, a 1 m entrance gap in the left wall,
a pillar-like box near the right wall that the a priori map does not know, and 2 % dust. Poses
are drawn over the whole arena (the rover footprint clear of the walls and of the pillar) with
any heading; each pose is localized with a yaw hint off by up to +-30 deg, and poses in the
start zone also as an initial fix. ``tools/localization_campaign.py`` runs the long protocols;
the tests run seeded shorter ones through the same code.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marted.bench import BenchCase
from marted.config import Config
from marted.geometry import wrap_pi
from marted.localization import Fix, Localizer
from marted.messages import FloatArray

PILLAR = {"x_min_m": 5.10, "x_max_m": 5.40, "y_min_m": 0.06, "y_max_m": 0.36, "height_m": 1.0}
ENTRANCE_GAP = ("left", 3.0, 1.0)
# Body origin kept this far from walls and pillar: the rover's half diagonal (1.10 m x 0.70 m).
CLEARANCE_M = 0.66
HINT_ERROR_DEG = 30.0
# A fix farther than this from the truth picked the wrong candidate (the twins are metres apart).
WRONG_CANDIDATE_M = 0.2


def campaign_config(base: Config | None = None) -> Config:
    """The issue's scene on top of ``base`` (default config when None)."""
    return (base or Config()).with_updates(sim={
        "entrance_gap": ENTRANCE_GAP,
        "unmapped_boxes": (PILLAR,),
        "lidar": {"range_noise_m": 0.010, "dust_dropout": 0.02},
    })


def sample_poses(config: Config, n: int, rng: np.random.Generator,
                 start_zone: bool = False) -> FloatArray:
    """``n`` body poses (x_m, y_m, yaw_rad) with the rover clear of walls and unmapped boxes."""
    a = config.arena
    x_hi = a.start_zone_end_m if start_zone else a.length_m - CLEARANCE_M
    out = np.empty((n, 3))
    k = 0
    while k < n:
        x = rng.uniform(CLEARANCE_M, x_hi)
        y = rng.uniform(CLEARANCE_M, a.width_m - CLEARANCE_M)
        if any(math.hypot(max(b.x_min_m - x, 0.0, x - b.x_max_m), max(b.y_min_m - y, 0.0, y - b.y_max_m))
               < CLEARANCE_M for b in config.sim.unmapped_boxes):
            continue
        out[k] = (x, y, rng.uniform(-math.pi, math.pi))
        k += 1
    return out


@dataclass(frozen=True, slots=True)
class Trial:
    """One localization against ground truth (sensor pose errors)."""

    mode: str  # "hint" or "initial"
    ok: bool
    reason: str
    position_error_m: float
    yaw_error_deg: float
    candidates: int


class Scene:
    """Simulated scans of the campaign world, and their localization."""

    def __init__(self, config: Config) -> None:
        from marted.sim.world import World

        self.config = config
        self.world = World.flat(config)
        self.localizer = Localizer(config.rover, config.arena, config.localization)

    def sensor_truth(self, body: FloatArray) -> tuple[float, float, float]:
        f = self.config.rover.lidar_forward_m
        return (float(body[0] + f * math.cos(body[2])), float(body[1] + f * math.sin(body[2])), float(body[2]))

    def scan(self, body: FloatArray, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        from marted.sim.lidar_model import sensor_pose, simulate_scan, step_angles_rad

        R, p = sensor_pose(float(body[0]), float(body[1]), 0.0, 0.0, 0.0, float(body[2]), 0.0, 0.0,
                           self.config.rover)
        ranges, _codes = simulate_scan(self.world, R, p, rng, self.config.sim.lidar)
        return step_angles_rad(), ranges

    def trial(self, body: FloatArray, rng: np.random.Generator, mode: str) -> Trial:
        angles, ranges = self.scan(body, rng)
        xs, ys, yaws = self.sensor_truth(body)
        if mode == "initial":
            fix = self.localizer.fix(angles, ranges, initial=True)
        else:
            hint = yaws + math.radians(rng.uniform(-HINT_ERROR_DEG, HINT_ERROR_DEG))
            fix = self.localizer.fix(angles, ranges, yaw_hint_rad=hint)
        return _judge(fix, mode, xs, ys, yaws)


def _judge(fix: Fix, mode: str, xs: float, ys: float, yaws: float) -> Trial:
    if not fix.ok:
        return Trial(mode, False, fix.reason, math.inf, math.inf, len(fix.candidates))
    dyaw = wrap_pi(fix.yaw_rad - yaws)
    return Trial(mode, True, "", math.hypot(fix.x_m - xs, fix.y_m - ys), abs(math.degrees(dyaw)),
                 len(fix.candidates))


def run_campaign(config: Config, poses: int, scans_per_pose: int, seed: int,
                 start_zone_every: int = 5) -> list[Trial]:
    """Seeded campaign: every pose with a yaw hint; every ``start_zone_every``-th pose is drawn in
    the start zone instead and localized both ways (0: none)."""
    scene = Scene(config)
    rng = np.random.default_rng(seed)
    trials: list[Trial] = []
    for k in range(poses):
        in_start = start_zone_every > 0 and k % start_zone_every == 0
        body = sample_poses(config, 1, rng, start_zone=in_start)[0]
        for _ in range(scans_per_pose):
            trials.append(scene.trial(body, rng, "hint"))
            if in_start:
                trials.append(scene.trial(body, rng, "initial"))
    return trials


def summarize(trials: list[Trial]) -> dict[str, object]:
    """Percentiles of the errors over all trials, counts of failures and wrong candidates."""
    ok = [t for t in trials if t.ok]
    pos = np.array([t.position_error_m for t in ok]) * 1000.0
    yaw = np.array([t.yaw_error_deg for t in ok])
    wrong = sum(1 for t in ok if t.position_error_m > WRONG_CANDIDATE_M)
    reasons: dict[str, int] = {}
    for t in trials:
        if not t.ok:
            reasons[t.reason] = reasons.get(t.reason, 0) + 1

    def pct(v: FloatArray, q: float) -> float:
        return round(float(np.percentile(v, q)), 3) if v.size else math.nan

    return {
        "trials": len(trials),
        "fixes": len(ok),
        "failed": len(trials) - len(ok),
        "wrong_candidate": wrong,
        "position_mm": {"p50": pct(pos, 50), "p95": pct(pos, 95), "p99": pct(pos, 99), "p99.9": pct(pos, 99.9),
                        "max": pct(pos, 100)},
        "yaw_deg": {"p50": pct(yaw, 50), "p99": pct(yaw, 99), "max": pct(yaw, 100)},
        "within_25mm": round(float(np.mean(pos <= 25.0)), 4) if pos.size else math.nan,
        "within_75mm": round(float(np.mean(pos <= 75.0)), 4) if pos.size else math.nan,
        "failure_reasons": reasons,
    }


def _fix_1081() -> Callable[[], object]:
    config = campaign_config()
    scene = Scene(config)
    rng = np.random.default_rng(4)
    bodies = sample_poses(config, 16, rng)
    scans = [scene.scan(b, rng) for b in bodies]
    hints = [scene.sensor_truth(b)[2] + 0.3 for b in bodies]
    loc = scene.localizer
    for (angles, ranges), hint in zip(scans, hints, strict=True):
        loc.fix(angles, ranges, yaw_hint_rad=hint)  # JIT warm-up (cached on disk after the first run)
    state = {"k": 0}

    def run() -> object:
        k = state["k"] = (state["k"] + 1) % len(scans)
        angles, ranges = scans[k]
        return loc.fix(angles, ranges, yaw_hint_rad=hints[k])

    return run


CASES: list[BenchCase] = [
    BenchCase("localization.fix_1081", "ms", _fix_1081, repeats=400, goal=0.5,
              note="one 1081-point scan to a fix (lines, candidates, refinement), yaw hint; 16 poses in turn"),
]
