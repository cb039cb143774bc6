#!/usr/bin/env python3
"""The full obstacle-detection campaign (issue 5): thesis test table, empty terrain, layouts.

    .venv/bin/python tools/detection_campaign.py [--seeds 20] [--layouts 30] [--empty 20]
        [--mission 40] [--json FILE]

Prints the thesis-test detection-rate table (section 4.3: sensor 0.35 m; rocks 85/115/150 mm,
crater 475 x 150 mm; 0.5/1.5/2.5 m) for the default and the thesis pipelines, the false
obstacles on obstacle-free undulating terrain, and the random full-arena layouts (every rock and
crater in view within 3 m, centre within 100 mm). For every crater the default pipeline misses
in the table it prints how far below the undisturbed ground any return in the crater lies: a
few millimetres means the crater was hidden behind its rim, not overlooked. The mission scenes
(:func:`marted.bench.perception_scenes.mission_scene`) are sweeps as the daemon takes them in a
mission: whole generated worlds, the rover pitched and rolled on the terrain anywhere in the
start and obstacle zones, the gimbal reaching the sweep offsets as the daemon sends them (one
per scan) and the servo deadband and slew let it; they count false obstacles and false CONCAVE
cells in the grid. Sweeps captured from full simulated
missions are scored by tests/unit/perception/test_perception_daemon_sweeps.py.
Everything runs with the shipped default configuration (``Config()``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from marted.arena import ArenaMap
from marted.bench.peers.thesis_detector import detect_sweep_by_method
from marted.bench.perception_scenes import (
    THESIS_CRATER,
    THESIS_DISTANCES_M,
    THESIS_ROCK_HEIGHTS_M,
    Scene,
    Truth,
    detected_tolerance_m,
    empty_scene,
    false_obstacles,
    format_table,
    in_view,
    layout_scene,
    marked,
    matches,
    mission_false,
    mission_scene,
    scene_config,
    thesis_scene,
)
from marted.perception.detect import detect_sweep
from marted.perception.grid import arena_grid, mark_detection


def _hidden_depth_mm(scene: Scene, seed: int, truth: Truth | None = None) -> tuple[float, int]:
    """Deepest return inside a crater below the undisturbed terrain (mm, positive = below; the
    same seed without obstacles has the same undulations), and how many returns lie inside."""
    from marted.sim.world import World

    base = World.generate(scene_config(), seed)
    t = truth or scene.truth[0]
    cloud = scene.sweep.cloud()
    inside = np.hypot(cloud[:, 0] - t.x_m, cloud[:, 1] - t.y_m) < t.size_m / 2
    if not inside.any():
        return 0.0, 0
    p = cloud[inside]
    return float(-(p[:, 2] - base.height_at(p[:, 0], p[:, 1])).min() * 1000), int(inside.sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="terrain seeds per table cell")
    ap.add_argument("--layouts", type=int, default=30, help="random full-arena layouts")
    ap.add_argument("--first-layout", type=int, default=0, help="seed of the first layout")
    ap.add_argument("--empty", type=int, default=20, help="obstacle-free sweeps")
    ap.add_argument("--mission", type=int, default=40, help="mission sweeps (whole worlds, random poses)")
    ap.add_argument("--first-mission", type=int, default=0, help="world seed of the first mission sweep")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()
    t0 = time.perf_counter()
    doc: dict[str, object] = {"seeds": args.seeds}

    cases = [("rock", h, f"rock {round(h * 1000)} mm") for h in THESIS_ROCK_HEIGHTS_M]
    cases.append(("crater", THESIS_CRATER[1], f"crater {round(THESIS_CRATER[0] * 1000)} mm"))
    tables: dict[str, dict[str, dict[float, float]]] = {"default": {}, "thesis": {}}
    rim_rocks = {"default": 0, "thesis": 0}
    hidden: list[tuple[float, int, float]] = []
    for kind, size, label in cases if args.seeds > 0 else []:
        hits = {m: {d: 0 for d in THESIS_DISTANCES_M} for m in tables}
        for d in THESIS_DISTANCES_M:
            for seed in range(args.seeds):
                scene = thesis_scene(kind, size, d, seed)
                t = scene.truth[0]
                for method in tables:
                    det = detect_sweep_by_method(method, scene.sweep, scene.config.perception, scene.region)
                    ok = matches(det, t, detected_tolerance_m(t))
                    hits[method][d] += ok
                    if kind == "crater":
                        rim_rocks[method] += sum(1 for o in det.rocks
                                                 if math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) < t.size_m / 2 + 0.2)
                        if method == "default" and not ok:
                            hidden.append((d, seed, _hidden_depth_mm(scene, seed)[0]))
        for method in tables:
            tables[method][label] = {d: hits[method][d] / args.seeds for d in THESIS_DISTANCES_M}
    for method, table in tables.items() if args.seeds > 0 else []:
        print(format_table(f"{method} pipeline: detection rate, {args.seeds} terrain seeds per cell", table))
        print(f"  rocks reported on crater rims: {rim_rocks[method]}")
        print()
    for d, seed, depth in hidden:
        print(f"  missed crater at {d} m, seed {seed}: deepest return {depth:.1f} mm below undisturbed ground")
    doc["thesis_table"] = {m: {k: {str(d): v for d, v in row.items()} for k, row in t.items()}
                           for m, t in tables.items()}
    doc["rim_rocks"] = rim_rocks

    false = 0
    for seed in range(args.empty):
        s = empty_scene(500 + seed)
        false += len(detect_sweep(s.sweep, s.config.perception, s.region).obstacles)
    print(f"\nobstacle-free undulating terrain: {false} false obstacles in {args.empty} sweeps")
    doc["empty_false_obstacles"] = false

    counts = {"rock": [0, 0], "crater": [0, 0]}
    errors: list[float] = []
    layout_false = 0
    layout_missed: list[str] = []
    for seed in range(args.first_layout, args.first_layout + args.layouts):
        s = layout_scene(seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
        layout_false += false_obstacles(det, s.truth)
        for t in s.truth:
            if not in_view(s, t):
                continue
            counts[t.kind][0] += 1
            if matches(det, t) and marked(grid, t):
                counts[t.kind][1] += 1
                errors.append(min(math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) for o in det.obstacles
                                  if o.kind == t.kind))
            else:
                sx, sy, _ = s.sweep.sensor_xyz_m()
                r_m = math.hypot(t.x_m - sx, t.y_m - sy)
                what = f"layout {seed}: missed {t.kind} {1000 * t.size_m:.0f} mm at {r_m:.2f} m"
                if t.kind == "crater":
                    depth, n = _hidden_depth_mm(s, seed, t)
                    what += (f", {1000 * t.height_m:.0f} mm deep: {n} returns inside, the deepest "
                             f"{depth:.1f} mm below the undisturbed ground")
                layout_missed.append(what)
    for kind, (n, n_ok) in counts.items():
        print(f"layouts: {kind}s in view within 3 m marked, centre within 100 mm: {n_ok}/{n}")
    for line in layout_missed:
        print(f"  {line}")
    if errors:
        print(f"layouts: centre error median {1000 * float(np.median(errors)):.0f} mm, "
              f"max {1000 * max(errors):.0f} mm; false obstacles {layout_false}")
    doc["layouts"] = {"counts": counts, "false_obstacles": layout_false, "missed": layout_missed,
                      "centre_error_median_m": float(np.median(errors)) if errors else None}

    m_false = m_cells = m_blob = m_marked = m_view = 0
    for seed in range(args.first_mission, args.first_mission + args.mission):
        s = mission_scene(seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
        f = mission_false(s, det, grid)
        m_false += f.obstacles
        m_cells += f.concave_cells
        m_blob = max(m_blob, f.largest_concave_blob)
        for t in s.truth:
            if in_view(s, t):
                m_view += 1
                m_marked += matches(det, t) and marked(grid, t)
        if f.obstacles or f.concave_cells:
            print(f"  mission seed {seed}: {f.obstacles} false obstacles, {f.concave_cells} false concave cells "
                  f"(largest blob {f.largest_concave_blob})")
    print(f"mission sweeps: {m_false} false obstacles, {m_cells} false concave cells (largest blob {m_blob} "
          f"cells) in {args.mission} sweeps; in view within 3 m marked, centre within 100 mm: {m_marked}/{m_view}")
    doc["mission"] = {"sweeps": args.mission, "first_seed": args.first_mission, "false_obstacles": m_false,
                      "false_concave_cells": m_cells, "largest_false_concave_blob": m_blob,
                      "marked_in_view": [m_marked, m_view]}
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
