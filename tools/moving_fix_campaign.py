"""Fix error on scans taken on the move (issue 20), with and without deskew.

    .venv/bin/python tools/moving_fix_campaign.py [--seeds 200:250] [--poses 5] [--independent 300] [--json FILE]

Mission simulator: each seed generates the world of ``configs/sim.toml`` (undulated floor, rocks,
craters); per area (start zone, obstacle field, mining area) ``--poses`` body poses at any
heading, clear of rocks and craters. For each motion case (a) 0.40 m/s straight, (b) 45 deg/s
in place, (c) 0.40 m/s and 20 deg/s, (d) still, the rig's physics drives the wheels for 0.75 s,
then one scan is rendered step by step from the rig's own poses (``SimRig.sensor_poses_at``,
stamp at step 0), the gimbal levelling the scan plane, with the UTM-30LX model. The fix
(``Localizer.fix_tracked``) takes a prior and yaw hint drawn about the true sensor pose with
the tracker's sigma floors (30 mm, 0.5 deg), as the daemon does, and the motion the daemon
knows: mean wheel speed (odometry, slip included), true yaw rate plus gyro noise. Errors are
against the true sensor pose at the stamp. The wheel limit is raised to 0.5 m/s so case (c)
carries 0.40 m/s forward while turning. ``--independent`` scans of
``tools/independent_scans.py`` get the same motion in 16-step blocks (0.3 ms, 0.1 mm apart).
Seeds 100-109 and 5900000-5900099 were looked at while building this; 200-249 and
6000000-6000299 (the defaults) are held out.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import independent_scans as gen

from marted.clock import ManualClock
from marted.config import Config, load
from marted.geometry import wrap_pi
from marted.localization import Fix, Localizer, PosePrior
from marted.localization.deskew import BodyMotion
from marted.localization.warm import warm_up
from marted.messages import LidarScan
from marted.sim.lidar_model import FRONT_STEP, N_STEPS, simulate_scan, step_times_s
from marted.sim.rig import SimRig
from marted.sim.world import World

ROOT = Path(__file__).resolve().parent.parent
CASES = {"a_straight_0.40": (0.40, 0.0), "b_turn_45dps": (0.0, 45.0), "c_drive_0.40_turn_20dps": (0.40, 20.0),
         "d_still": (0.0, 0.0)}
SETTLE_S = 0.75  # wheels at speed (0.8 m/s^2) and the body's turn rate settled
COMMAND_EVERY_S = 0.1  # inside the controllers' 250 ms deadman
PRIOR_SIGMA_M = 0.03
PRIOR_SIGMA_DEG = 0.5
GYRO_NOISE_DPS = 0.1
WRONG_M = 0.2
STEP_RAD = 2.0 * math.pi / 1440
BLOCK_STEPS = 16


def mission_config(seed: int) -> Config:
    return load(ROOT / "configs" / "sim.toml").with_updates(sim={"seed": seed}, rover={"max_speed_m_s": 0.5})


def area_poses(config: Config, world: World, rng: np.random.Generator,
               n: int) -> list[tuple[str, float, float, float]]:
    """``n`` body poses (area, x_m, y_m, yaw_rad) in each area, the footprint clear of the walls,
    and of rocks and craters (the planner drives around them)."""
    a = config.arena
    margin = 0.5 * math.hypot(config.rover.length_m, config.rover.width_m) + 0.1
    areas = {"start": (margin, a.start_zone_end_m), "obstacles": (a.start_zone_end_m, a.obstacle_zone_end_m),
             "mining": (a.obstacle_zone_end_m, a.length_m - margin)}
    hazards = [(h.x_m, h.y_m, 0.5 * h.diameter_m) for h in (*world.rocks, *world.craters)]
    out: list[tuple[str, float, float, float]] = []
    for name, (lo, hi) in areas.items():
        placed = 0
        while placed < n:
            x, y = float(rng.uniform(max(lo, margin), hi)), float(rng.uniform(margin, a.width_m - margin))
            yaw = float(rng.uniform(-math.pi, math.pi))
            if all(math.hypot(x - hx, y - hy) > r + margin for hx, hy, r in hazards):
                out.append((name, x, y, yaw))
                placed += 1
    return out


def moving_scan(config: Config, world: World, pose: tuple[float, float, float], speed_m_s: float,
                turn_dps: float, rng: np.random.Generator) -> tuple[LidarScan, tuple[float, float, float],
                                                                    BodyMotion, dict[str, float]] | None:
    """Drive the rig from ``pose`` for SETTLE_S, then one scan stamped there; None on a collision."""
    cfg = config.with_updates(sim={"start": {"x_m": pose[0], "y_m": pose[1], "yaw_deg": math.degrees(pose[2])}})
    clock = ManualClock(0.0)
    rig = SimRig.from_config(cfg, clock, world)
    half = 0.5 * math.radians(turn_dps) * cfg.rover.track_m
    t = 0.0
    while t < SETTLE_S - 1e-9:
        rig.command_drive(t, speed_m_s - half, speed_m_s + half)
        t += COMMAND_EVERY_S
    t_s = SETTLE_S
    times = step_times_s(t_s)
    # The gimbal holds the scan plane level against the body's attitude at the stamp (the mount
    # is Rx(roll) Ry(pitch) on the body's Rz Ry Rx); the servos cannot follow within a scan.
    _, _, _, roll, pitch, _ = rig.pose_at(t_s)
    R, p = rig.sensor_poses_at(times, -roll, -pitch)
    if rig.collisions:
        return None
    ranges, codes = simulate_scan(world, R, p, rng, cfg.sim.lidar)
    scan = LidarScan(t_s, round(t_s * 1000.0), 0, -FRONT_STEP * STEP_RAD, STEP_RAD, ranges, codes)
    R0, p0 = rig.sensor_pose_at(t_s)
    truth = (float(p0[0]), float(p0[1]), math.atan2(float(R0[1, 0]), float(R0[0, 0])))
    odo = rig.odometry(t_s)
    q = rig.poses_at(np.array([t_s - 0.01, t_s + 0.01]))
    omega = float(wrap_pi(float(q[1, 5] - q[0, 5]))) / 0.02
    gyro_rad_s = omega + math.radians(GYRO_NOISE_DPS) * rng.standard_normal()
    motion = BodyMotion(0.5 * (odo.left_m_s + odo.right_m_s), gyro_rad_s)
    moved = float(np.hypot(p[-1, 0] - p[0, 0], p[-1, 1] - p[0, 1]))
    return scan, truth, motion, {"speed_m_s": float(np.hypot(q[1, 0] - q[0, 0], q[1, 1] - q[0, 1])) / 0.02,
                                 "turn_dps": math.degrees(omega), "sensor_moved_mm": 1000.0 * moved}


def judge(fix: Fix, truth: tuple[float, float, float]) -> dict[str, Any]:
    if not fix.ok:
        return {"ok": False, "reason": fix.reason}
    return {"ok": True, "pos_m": math.hypot(fix.x_m - truth[0], fix.y_m - truth[1]),
            "yaw_deg": abs(math.degrees(wrap_pi(fix.yaw_rad - truth[2])))}


def tracked_fixes(loc: Localizer, scan: LidarScan, truth: tuple[float, float, float], motion: BodyMotion,
                  rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    """The fix with and without deskew, from one prior and hint drawn about the truth."""
    sigma_yaw = math.radians(PRIOR_SIGMA_DEG)
    px, py = truth[0] + PRIOR_SIGMA_M * rng.standard_normal(), truth[1] + PRIOR_SIGMA_M * rng.standard_normal()
    pyaw = truth[2] + sigma_yaw * rng.standard_normal()
    prior = PosePrior(px, py, pyaw, PRIOR_SIGMA_M, sigma_yaw)
    return {"deskewed": judge(loc.fix_tracked(scan, pyaw, prior, motion=motion), truth),
            "raw": judge(loc.fix_tracked(scan, pyaw, prior), truth)}


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["ok"]]
    pos = np.array([r["pos_m"] for r in ok]) * 1000.0
    yaw = np.array([r["yaw_deg"] for r in ok])

    def pct(v: np.ndarray, q: float) -> float:
        return round(float(np.percentile(v, q)), 3) if v.size else math.nan

    reasons: dict[str, int] = {}
    for r in rows:
        if not r["ok"]:
            key = r["reason"].split("(")[0].strip()
            reasons[key] = reasons.get(key, 0) + 1
    return {"fixes": len(rows), "refused": len(rows) - len(ok), "wrong": int(np.sum(pos > WRONG_M * 1000.0)),
            "position_mm": {"p50": pct(pos, 50), "p95": pct(pos, 95), "p99": pct(pos, 99), "max": pct(pos, 100)},
            "yaw_deg": {"p50": pct(yaw, 50), "p95": pct(yaw, 95), "p99": pct(yaw, 99), "max": pct(yaw, 100)},
            "refusals": reasons}


def mission_campaign(seeds: range, poses: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    results: dict[str, dict[str, list[dict[str, Any]]]] = {c: {"deskewed": [], "raw": []} for c in CASES}
    by_area: dict[str, dict[str, list[dict[str, Any]]]] = {}
    motions: dict[str, list[dict[str, float]]] = {c: [] for c in CASES}
    skipped = {c: 0 for c in CASES}
    loc = None
    for seed in seeds:
        config = mission_config(seed)
        if loc is None:
            loc = Localizer(config.rover, config.arena, config.localization)
        world = World.generate(config, seed)
        rng = np.random.default_rng(seed)
        for area, x, y, yaw in area_poses(config, world, rng, poses):
            for case, (v, w) in CASES.items():
                got = moving_scan(config, world, (x, y, yaw), v, w, rng)
                if got is None:
                    skipped[case] += 1
                    continue
                scan, truth, motion, seen = got
                motions[case].append(seen)
                for kind, r in tracked_fixes(loc, scan, truth, motion, rng).items():
                    results[case][kind].append(r)
                    by_area.setdefault(f"{case}/{area}", {"deskewed": [], "raw": []})[kind].append(r)
    for case in CASES:
        m = motions[case]
        out[case] = {
            "scans": len(m), "skipped_collision": skipped[case],
            "speed_m_s_mean": round(float(np.mean([s["speed_m_s"] for s in m])), 3) if m else math.nan,
            "turn_dps_mean": round(float(np.mean([s["turn_dps"] for s in m])), 2) if m else math.nan,
            "sensor_moved_mm_mean": round(float(np.mean([s["sensor_moved_mm"] for s in m])), 2) if m else math.nan,
            "deskewed": summarize(results[case]["deskewed"]), "raw": summarize(results[case]["raw"]),
        }
    out["by_area_p99_mm"] = {k: {kind: summarize(v[kind])["position_mm"]["p99"] for kind in v}
                             for k, v in sorted(by_area.items())}
    return out


def independent_moving(seed: int, speed_m_s: float, turn_dps: float, forward_m: float
                       ) -> tuple[np.ndarray, tuple[float, float, float], np.random.Generator]:
    """An independent-generator scan on the move: each 16-step block from the sensor's pose at
    the block's middle step, the body on an exact arc (stamp at step 0)."""
    rng = np.random.default_rng(seed)
    scene = gen.random_scene(rng)
    (bx, by), (_, _, yaw0) = gen.sample_pose(rng, forward_m)
    c0, s0 = math.cos(yaw0), math.sin(yaw0)
    gen.add_pillars(scene, rng, (bx, by), int(rng.integers(0, 3)))
    v, w = speed_m_s, math.radians(turn_dps)
    ranges = np.full(N_STEPS, np.nan)
    for k0 in range(0, N_STEPS, BLOCK_STEPS):
        k1 = min(N_STEPS, k0 + BLOCK_STEPS)
        tau = 0.5 * (k0 + k1 - 1) * 0.025 / 1440
        yaw = yaw0 + w * tau
        if abs(w) > 1e-12:
            x = bx + v / w * (math.sin(yaw) - math.sin(yaw0))
            y = by - v / w * (math.cos(yaw) - math.cos(yaw0))
        else:
            x, y = bx + v * tau * math.cos(yaw0), by + v * tau * math.sin(yaw0)
        r = gen.simulate(scene, x + forward_m * math.cos(yaw), y + forward_m * math.sin(yaw), yaw, rng)
        ranges[k0:k1] = r[k0:k1]
    truth = (bx + forward_m * c0, by + forward_m * s0, yaw0)
    return ranges, truth, rng


def independent_campaign(n: int, seed0: int) -> dict[str, Any]:
    config = Config()
    loc = Localizer(config.rover, config.arena, config.localization)
    f = config.rover.lidar_forward_m
    out: dict[str, Any] = {}
    for case, (v, w) in CASES.items():
        rows: dict[str, list[dict[str, Any]]] = {"deskewed": [], "raw": []}
        for seed in range(seed0, seed0 + n):
            ranges, truth, rng = independent_moving(seed, v, w, f)
            codes = np.where(np.isfinite(ranges), 0, 1).astype(np.uint8)
            scan = LidarScan(0.0, 0, 0, -FRONT_STEP * STEP_RAD, STEP_RAD, ranges, codes)
            motion = BodyMotion(v, math.radians(w))
            for kind, r in tracked_fixes(loc, scan, truth, motion, rng).items():
                rows[kind].append(r)
        out[case] = {kind: summarize(rows[kind]) for kind in rows}
    return out


def _seeds(text: str) -> range:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be FIRST:END (got {text!r})") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"seeds need 0 <= FIRST < END (got {text!r})")
    return range(a, b)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=_seeds, default=_seeds("200:250"), help="world seeds FIRST:END")
    parser.add_argument("--poses", type=int, default=5, help="poses per area and seed")
    parser.add_argument("--independent", type=int, default=300, help="independent-generator scans per case (0: none)")
    parser.add_argument("--independent-seed", type=int, default=6000000)
    parser.add_argument("--json", metavar="FILE", help="also write the document here")
    args = parser.parse_args(argv)
    if args.poses < 1 or args.independent < 0:
        parser.error("--poses must be >= 1 and --independent >= 0")
    base = Config()
    warm_up(base.rover, base.arena, base.localization)
    t0 = time.perf_counter()
    doc: dict[str, Any] = {"seeds": f"{args.seeds.start}:{args.seeds.stop}", "poses_per_area": args.poses,
                           "mission_sim": mission_campaign(args.seeds, args.poses)}
    if args.independent:
        doc["independent"] = {"seeds": f"{args.independent_seed}:{args.independent_seed + args.independent}",
                              **independent_campaign(args.independent, args.independent_seed)}
    doc["elapsed_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
