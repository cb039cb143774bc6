#!/usr/bin/env python3
"""Digging dust campaign (issue 17, dust): seeded missions with dust and surface echoes, with dust
and the first echo only, and without dust.

    .venv/bin/python tools/dust_campaign.py [--first-seed 0] [--seeds 20] [--jobs 2]
        [--variants surface first none] [--density-per-m 1.5] [--duration-s S] [--truth]
        [--out DIR] [--json FILE]

Every variant runs ``configs/sim-dust.toml`` (the NE stream: every echo with its intensity) on
the same seeds; ``none`` turns the dust off, ``first`` sets ``lidar.echo = "first"``. Per mission:
success, cycles, collisions, the largest fix error against the truth, the dust echoes simulated
and those the daemon saw and rejected, and false obstacles: detected obstacles (merged within
0.2 m over the mission's sweeps) farther than 0.15 m from the edge of every true rock and
crater; "in dust" are those within 2 m (about 3 plume sigmas) of a puff's drifting centre, "not
w/o dust" those the same seed without dust (when it ran) does not have.
With ``--truth`` every scan's echo choice is also scored against the simulator's truth (dust
echoes taken as surface, surface steps left without a return). Results are kept per mission
under ``--out`` (a rerun skips missions already done).

``--sweeps`` runs single sweeps instead of missions: per seed a layout world (3 rocks, 2 craters),
the rover at the end of the start zone, a 20 s dig's dust 1-2 m ahead of the LIDAR, then the
daemon's multi-echo sweep with the surface-echo filter, detected twice: with the steps whose
echoes were all dust as occluded (not seen), and as lost beams (what the detector did before);
the same sweep without dust is the reference. Counts false obstacles not in the dustless sweep
and the obstacles within 3 m in view found (as tools/detection_campaign.py counts them).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "sim-dust.toml"
VARIANTS = ("surface", "first", "none")
CLEARANCE_M = 0.15
MERGE_M = 0.2
DUST_REACH_M = 2.0
STALL_WALL_S = 120.0


def variant_config(variant: str, seed: int, density_per_m: float, duration_s: float | None = None) -> Any:
    from marted.config import load

    base = load(CONFIG)
    if duration_s is not None:
        base = base.with_updates(mission={"duration_s": duration_s})
    return base.with_updates(sim={"seed": seed, "dust": {"enabled": variant != "none", "density_per_m": density_per_m}},
                             lidar={"echo": "first" if variant == "first" else "surface"},
                             paths={"state_dir": str(REPO / "run" / "state")},
                             can={"dbc_path": str(REPO / "configs" / "marted_drive.dbc")})


def _false_obstacles(outcome: Any, puff_paths: list[tuple[float, float, float, float, float]]) -> dict[str, Any]:
    world = outcome.rig.world
    truth = [(r.x_m, r.y_m, r.diameter_m / 2.0) for r in world.rocks]
    truth += [(c.x_m, c.y_m, c.diameter_m / 2.0 * 1.3) for c in world.craters]  # a rim reaches 1.3 radii
    merged: list[tuple[str, float, float]] = []
    for det in outcome.daemon.core.detections:
        for o in det.obstacles:
            if any(math.hypot(o.x_m - x, o.y_m - y) <= r + CLEARANCE_M for x, y, r in truth):
                continue
            if not any(k == o.kind and math.hypot(o.x_m - x, o.y_m - y) <= MERGE_M for k, x, y in merged):
                merged.append((o.kind, o.x_m, o.y_m))

    def in_dust(x: float, y: float) -> bool:
        for x0, y0, vx, vy, life_s in puff_paths:
            # Nearest point of the puff's straight drift path over its airborne life.
            v2 = vx * vx + vy * vy
            a = 0.0 if v2 == 0 else max(0.0, min(life_s, ((x - x0) * vx + (y - y0) * vy) / v2))
            if math.hypot(x - x0 - a * vx, y - y0 - a * vy) <= DUST_REACH_M:
                return True
        return False

    return {"false_obstacles": len(merged), "false_in_dust": sum(in_dust(x, y) for _, x, y in merged),
            "false_at": [[k, round(x, 2), round(y, 2)] for k, x, y in merged]}


class _EchoTruth:
    """Scores the daemon's echo choice against the simulator's truth of which echo is dust: the
    simulated scans' truth is kept by scan time and looked up when the scan reaches the filter.
    The hooks go in once per worker process and feed whichever scorer is current."""

    current: _EchoTruth | None = None
    _installed = False

    def __init__(self) -> None:
        self.by_t: dict[float, Any] = {}
        self.counts = {"dust_taken_as_surface": 0, "dust_echoes_filtered": 0, "surface_steps_dropped": 0,
                       "surface_steps_filtered": 0}
        _EchoTruth.current = self
        if not _EchoTruth._installed:
            _EchoTruth._install()

    @staticmethod
    def _install() -> None:
        import numpy as np

        from marted.perception import echo
        from marted.sim import lidar_model

        _EchoTruth._installed = True
        simulate, call = lidar_model.simulate_echo_scan, echo.EchoFilter.__call__

        def simulate_and_keep(*args: Any, **kwargs: Any) -> Any:
            e = simulate(*args, **kwargs)
            if _EchoTruth.current is not None:
                _EchoTruth.current.by_t[round(float(kwargs.get("t_s", 0.0)), 6)] = e.echo_is_dust
            return e

        def call_and_score(filt: Any, scan: Any) -> Any:
            me = _EchoTruth.current
            truth = me.by_t.pop(round(scan.t_s, 6), None) if me is not None else None
            _, choice = echo.surface_scan(scan, filt.params)
            if me is not None and truth is not None and choice is not None and scan.echo_ranges_m is not None:
                present = np.isfinite(scan.echo_ranges_m)
                kept = np.zeros_like(present)
                if filt.mode == "first":
                    kept[:, 0] = present[:, 0]
                else:
                    rows = np.flatnonzero(choice.chosen >= 0)
                    kept[rows, choice.chosen[rows]] = True
                c = me.counts
                c["dust_taken_as_surface"] += int((kept & truth).sum())
                c["dust_echoes_filtered"] += int((present & truth).sum())
                # Steps with a surface echo that end up with none.
                had = (present & ~truth).any(axis=1)
                c["surface_steps_dropped"] += int((had & ~(kept & ~truth).any(axis=1)).sum())
                c["surface_steps_filtered"] += int(had.sum())
            return call(filt, scan)

        setattr(lidar_model, "simulate_echo_scan", simulate_and_keep)  # noqa: B010 (a measuring hook)
        setattr(echo.EchoFilter, "__call__", call_and_score)  # noqa: B010


def run_one(variant: str, seed: int, density_per_m: float, duration_s: float | None = None,
            truth: bool = False) -> dict[str, Any]:
    """One mission, scored (runs in a worker process)."""
    from marted import clock, logsetup
    from marted.sim import dust as dust_mod
    from marted.simrun import run_mission

    logsetup.configure("error", "console")
    scorer = _EchoTruth() if truth else None
    config = variant_config(variant, seed, density_per_m, duration_s)
    wall0 = time.perf_counter()
    try:
        outcome = clock.run(run_mission(config), virtual=True, stall_wall_s=STALL_WALL_S)
    except Exception as err:  # one mission's failure is a result, not the campaign's end
        return {"variant": variant, "seed": seed, "success": False, "error": f"{type(err).__name__}: {err}",
                "wall_s": round(time.perf_counter() - wall0, 1)}
    s = outcome.summary
    field = dust_mod.field_of(outcome.rig)
    paths: list[tuple[float, float, float, float, float]] = []
    simulated = occluded = 0
    if field is not None:
        life_s = 3.0 * field.cfg.settling_s
        paths = [(c[0], c[1], float(field.drift_m_s[0]), float(field.drift_m_s[1]), life_s)
                 for c in field.emitted()]
        simulated, occluded = field.dust_echoes, field.occluded
    out = {"variant": variant, "seed": seed, "success": bool(s["success"]), "cycles": s["cycles"],
           "collisions": s["collisions"], "max_fix_error_m": s["max_localization_error_m"],
           "fixes": s["fixes"], "fixes_rejected": s["fixes_rejected"], "sweeps": s["sweeps"],
           "dust_echoes_simulated": simulated, "surface_echoes_occluded": occluded,
           "dust_echoes_seen": s["dust_echoes_seen"], "dust_echoes_rejected": s["dust_echoes_rejected"],
           "ended": s["ended"], "wall_s": round(time.perf_counter() - wall0, 1)}
    out.update(_false_obstacles(outcome, paths))
    if scorer is not None:
        out.update(scorer.counts)
    return out


def _new_false(results: list[dict[str, Any]]) -> None:
    """Per mission with dust: its false obstacles that the same seed without dust does not have
    (same kind within MERGE_M), as ``false_not_without_dust`` (None when that seed did not run)."""
    clean = {r["seed"]: r.get("false_at", []) for r in results if r["variant"] == "none"}
    for r in results:
        if r["variant"] == "none" or r["seed"] not in clean:
            r["false_not_without_dust"] = None
            continue
        r["false_not_without_dust"] = sum(
            not any(k == k0 and math.hypot(x - x0, y - y0) <= MERGE_M for k0, x0, y0 in clean[r["seed"]])
            for k, x, y in r.get("false_at", []))


def _table(results: list[dict[str, Any]], variants: list[str]) -> str:
    _new_false(results)
    lines = [f"{'variant':8} {'missions':>8} {'success':>8} {'cycles':>7} {'collis.':>7} {'max fix mm':>10} "
             f"{'false obst.':>11} {'in dust':>7} {'not w/o dust':>12} {'dust sim.':>9} {'seen':>8} {'rejected':>8}"]
    for v in variants:
        rs = [r for r in results if r["variant"] == v]
        ok = [r for r in rs if "error" not in r]
        fix = [r["max_fix_error_m"] for r in ok if isinstance(r["max_fix_error_m"], float)
               and math.isfinite(r["max_fix_error_m"])]
        def total(key: str, rows: list[dict[str, Any]] = rs) -> int:
            return sum(int(r.get(key) or 0) for r in rows)

        compared = [r for r in rs if r.get("false_not_without_dust") is not None]
        # "-": no mission of this variant has its seed run without dust to compare with.
        new_false = str(total("false_not_without_dust", compared)) if compared else "-"
        lines.append(f"{v:8} {len(rs):8d} {total('success'):8d} {total('cycles'):7d} {total('collisions'):7d} "
                     f"{1000 * max(fix, default=math.nan):10.1f} {total('false_obstacles'):11d} "
                     f"{total('false_in_dust'):7d} {new_false:>12} "
                     f"{total('dust_echoes_simulated'):9d} "
                     f"{total('dust_echoes_seen'):8d} {total('dust_echoes_rejected'):8d}")
    return "\n".join(lines)


def sweep_trial(seed: int, density_per_m: float) -> dict[str, Any]:
    """One dusty sweep (see the module docstring), detected with and without the occlusion."""
    import numpy as np

    from marted.bench.perception_scenes import Scene, Truth, in_view, matches, scene_config, sweep_pitches
    from marted.config import Config
    from marted.messages import LidarScan, RangeCode
    from marted.perception.detect import detect_sweep
    from marted.perception.echo import EchoParams, surface_scan
    from marted.perception.result import arena_region
    from marted.perception.sweep import FRONT_STEP, STEP_RAD, Sweep, dust_stopped
    from marted.sim.dust import DustField
    from marted.sim.lidar_model import sensor_pose, simulate_echo_scan
    from marted.sim.world import World

    cfg = scene_config(Config(), rocks=3, craters=2).with_updates(
        sim={"dust": {"enabled": True, "density_per_m": density_per_m}})
    rng = np.random.default_rng(seed)
    x, y, yaw = float(rng.uniform(0.7, 1.1)), float(rng.uniform(1.0, 2.8)), float(rng.uniform(-0.35, 0.35))
    world = World.generate(cfg, seed)
    sx, sy = x + cfg.rover.lidar_forward_m * math.cos(yaw), y + cfg.rover.lidar_forward_m * math.sin(yaw)
    d, b = float(rng.uniform(1.0, 2.0)), yaw + float(rng.uniform(-0.4, 0.4))
    dx, dy = sx + d * math.cos(b), sy + d * math.sin(b)
    field = DustField(cfg.sim.dust, seed, forward_m=0.0)
    dig_s = 20.0
    for t in np.arange(0.0, dig_s, cfg.sim.dust.emit_interval_s):
        field.note(float(t), dx, dy, 0.0, float(world.height_at(dx, dy)), True)
    t_sweep = dig_s + float(rng.uniform(0.0, 5.0))
    z = float(world.height_at(x, y))
    params = EchoParams.from_config(cfg.lidar)
    scans: dict[str, list[tuple[Any, Any, Any, Any]]] = {"dust": [], "clean": []}
    for g in sweep_pitches(cfg):
        R, pos = sensor_pose(x, y, z, 0.0, 0.0, yaw, 0.0, float(g), cfg.rover)
        for key, dust in (("dust", field), ("clean", None)):
            e = simulate_echo_scan(world, R, pos, np.random.default_rng([seed, len(scans[key])]), cfg.sim.lidar,
                                   dust=dust, t_s=t_sweep, aux_rng=np.random.default_rng([seed, 7, len(scans[key])]))
            raw = LidarScan(t_sweep, 0, 0, -FRONT_STEP * STEP_RAD, STEP_RAD, e.ranges_m, e.codes,
                            intensities=e.intensities, echo_ranges_m=e.echo_ranges_m,
                            echo_intensities=e.echo_intensities)
            surf, _ = surface_scan(raw, params)
            valid = surf.codes == RangeCode.VALID
            scans[key].append((R, pos, np.where(valid, surf.ranges_m, np.nan), ~valid & dust_stopped(surf)))

    def sweep_of(key: str, occluded: bool) -> Sweep:
        rows = scans[key]
        angles = (np.arange(rows[0][2].shape[0]) - FRONT_STEP) * STEP_RAD
        return Sweep(np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows]), angles,
                     np.stack([r[2] for r in rows]), np.stack([r[3] for r in rows]) if occluded else None)

    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.wall_margin_m)
    truth = tuple([Truth("rock", r.x_m, r.y_m, r.diameter_m, r.height_m) for r in world.rocks]
                  + [Truth("crater", c.x_m, c.y_m, c.diameter_m, c.depth_m) for c in world.craters])
    edges = [(r.x_m, r.y_m, r.diameter_m / 2.0) for r in world.rocks]
    edges += [(c.x_m, c.y_m, c.diameter_m / 2.0 * 1.3) for c in world.craters]  # a rim reaches 1.3 radii
    clean = detect_sweep(sweep_of("clean", False), cfg.perception, region)

    def false_of(det: Any) -> list[tuple[str, float, float]]:
        return [(o.kind, o.x_m, o.y_m) for o in det.obstacles
                if not any(math.hypot(o.x_m - ex, o.y_m - ey) <= er + CLEARANCE_M for ex, ey, er in edges)]

    clean_false = false_of(clean)
    clean_scene = Scene(cfg, sweep_of("clean", False), truth, region)
    out: dict[str, Any] = {"seed": seed, "dust_steps": int(sum(int(r[3].sum()) for r in scans["dust"])),
                           "clean_false": len(clean_false),
                           "clean_found": sum(matches(clean, t) for t in truth if in_view(clean_scene, t))}
    for mode, occluded in (("occluded", True), ("lost", False)):
        sweep = sweep_of("dust", occluded)
        det = detect_sweep(sweep, cfg.perception, region)
        new = [f for f in false_of(det) if not any(f[0] == k and math.hypot(f[1] - fx, f[2] - fy) <= MERGE_M
                                                   for k, fx, fy in clean_false)]
        scene = Scene(cfg, sweep, truth, region)
        seen = [t for t in truth if in_view(scene, t)]
        out[mode] = {"false_from_dust": len(new), "false_at": [[k, round(a, 2), round(c, 2)] for k, a, c in new],
                     "found": sum(matches(det, t) for t in seen), "in_view": len(seen)}
    return out


def sweeps_main(first_seed: int, seeds: int, density_per_m: float, json_path: str | None) -> int:
    rows = []
    for seed in range(first_seed, first_seed + seeds):
        r = sweep_trial(seed, density_per_m)
        rows.append(r)
        print(f"seed {seed}: {r['dust_steps']} steps stopped by dust; occluded: {r['occluded']['false_from_dust']} "
              f"false, {r['occluded']['found']}/{r['occluded']['in_view']} found; as lost beams: "
              f"{r['lost']['false_from_dust']} false {r['lost']['false_at']}, {r['lost']['found']}/"
              f"{r['lost']['in_view']} found; without dust {r['clean_found']} found", flush=True)
    for mode, name in (("occluded", "dust steps occluded"), ("lost", "dust steps as lost beams")):
        print(f"{name}: {sum(r[mode]['false_from_dust'] for r in rows)} false obstacles from dust in "
              f"{len(rows)} sweeps (seeds {first_seed}-{first_seed + seeds - 1}, {density_per_m:g} /m), "
              f"{sum(r[mode]['found'] for r in rows)}/{sum(r[mode]['in_view'] for r in rows)} obstacles in view found "
              f"(without dust {sum(r['clean_found'] for r in rows)})")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--seeds", type=int, default=20, help="missions per variant (seeds first..first+N-1)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--density-per-m", type=float, default=1.5, help="sim.dust.density_per_m")
    p.add_argument("--duration-s", type=float, default=None, help="mission length (default: mission.duration_s)")
    p.add_argument("--truth", action="store_true",
                   help="also score every echo choice against the simulator's truth (dust taken as surface)")
    p.add_argument("--out", default="run/dust_campaign", metavar="DIR")
    p.add_argument("--json", metavar="FILE", help="also write every mission's result here")
    p.add_argument("--sweeps", action="store_true", help="single dusty sweeps instead of missions (see above)")
    args = p.parse_args(argv)
    problems = []
    if not 0 <= args.first_seed <= 2**62:
        problems.append(f"--first-seed must be within 0..2^62 (got {args.first_seed})")
    if not 1 <= args.seeds <= 10_000:
        problems.append(f"--seeds must be within 1..10000 (got {args.seeds})")
    if not 1 <= args.jobs <= 64:
        problems.append(f"--jobs must be within 1..64 (got {args.jobs})")
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and 1 <= args.duration_s <= 86_400):
        problems.append(f"--duration-s must be within 1..86400 (got {args.duration_s})")
    if not (math.isfinite(args.density_per_m) and 0 <= args.density_per_m <= 20):
        problems.append(f"--density-per-m must be within 0..20 (got {args.density_per_m})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        problems.append(f"--out {out}: exists and is not a directory")
    if problems:
        print(f"dust_campaign: {problems[0]}", file=sys.stderr)
        return 2
    if args.sweeps:
        return sweeps_main(args.first_seed, args.seeds, args.density_per_m, args.json)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results: list[dict[str, Any]] = []
    todo = []
    tag = (f"d{args.density_per_m:g}" + (f"-t{args.duration_s:g}" if args.duration_s is not None else "")
           + ("-truth" if args.truth else ""))
    for seed in seeds:  # seed by seed: a campaign cut short still compares the variants
        for v in args.variants:
            f = out / f"{v}-{tag}-seed{seed:04d}.json"
            if f.is_file():
                results.append(json.loads(f.read_text(encoding="utf-8")))
            else:
                todo.append((v, seed, f))
    t0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_one, v, seed, args.density_per_m, args.duration_s, args.truth): f
                   for v, seed, f in todo}
        for k, fut in enumerate(as_completed(futures), 1):
            r = fut.result()
            futures[fut].write_text(json.dumps(r) + "\n", encoding="utf-8")
            results.append(r)
            print(f"[{k}/{len(todo)} {time.monotonic() - t0:.0f} s] {r['variant']} seed {r['seed']}: "
                  f"success {r['success']} cycles {r.get('cycles')} false {r.get('false_obstacles')} "
                  f"fix {r.get('max_fix_error_m')} {r.get('error', '')}", flush=True)
    results.sort(key=lambda r: (VARIANTS.index(r["variant"]), r["seed"]))
    length = f"{args.duration_s:g} s" if args.duration_s is not None else "full-length"
    print(f"seeds {seeds.start}..{seeds.stop - 1}, {length} missions, dust density {args.density_per_m:g} /m")
    print(_table(results, args.variants))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
