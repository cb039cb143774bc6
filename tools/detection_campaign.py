#!/usr/bin/env python3
"""The full obstacle-detection campaign (issue 5): thesis test table, empty terrain, layouts.

    .venv/bin/python tools/detection_campaign.py [--seeds 20] [--layouts 30] [--empty 20] [--json FILE]

Prints the thesis-test detection-rate table (section 4.3: sensor 0.35 m; rocks 85/115/150 mm,
crater 475 x 150 mm; 0.5/1.5/2.5 m) for the default and the thesis pipelines, the false
obstacles on obstacle-free undulating terrain, and the random full-arena layouts (every rock and
crater in view within 3 m, centre within 100 mm). For every crater the default pipeline misses
in the table it prints how far below the undisturbed ground any return in the crater lies: a
few millimetres means the crater was hidden behind its rim, not overlooked.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from marted.arena import ArenaMap
from marted.bench.cases_perception import (
    THESIS_CRATER,
    THESIS_DISTANCES_M,
    THESIS_ROCK_HEIGHTS_M,
    detected_tolerance_m,
    empty_scene,
    false_obstacles,
    format_table,
    in_view,
    layout_scene,
    marked,
    matches,
    scene_config,
    thesis_scene,
)
from marted.perception.detect import detect_sweep
from marted.perception.grid import arena_grid, mark_detection


def _hidden_depth_mm(scene: object, seed: int) -> float:
    """Deepest return inside the crater below the undisturbed terrain (mm, positive = below)."""
    from marted.sim.world import World

    base = World.generate(scene_config(), seed)
    t = scene.truth[0]  # type: ignore[attr-defined]
    cloud = scene.sweep.cloud()  # type: ignore[attr-defined]
    inside = np.hypot(cloud[:, 0] - t.x_m, cloud[:, 1] - t.y_m) < t.size_m / 2
    if not inside.any():
        return 0.0
    p = cloud[inside]
    return float(-(p[:, 2] - base.height_at(p[:, 0], p[:, 1])).min() * 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="terrain seeds per table cell")
    ap.add_argument("--layouts", type=int, default=30, help="random full-arena layouts")
    ap.add_argument("--empty", type=int, default=20, help="obstacle-free sweeps")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args()
    t0 = time.perf_counter()
    doc: dict[str, object] = {"seeds": args.seeds}

    cases = [("rock", h, f"rock {round(h * 1000)} mm") for h in THESIS_ROCK_HEIGHTS_M]
    cases.append(("crater", THESIS_CRATER[1], f"crater {round(THESIS_CRATER[0] * 1000)} mm"))
    tables: dict[str, dict[str, dict[float, float]]] = {"default": {}, "thesis": {}}
    rim_rocks = {"default": 0, "thesis": 0}
    hidden: list[tuple[float, int, float]] = []
    for kind, size, label in cases:
        hits = {m: {d: 0 for d in THESIS_DISTANCES_M} for m in tables}
        for d in THESIS_DISTANCES_M:
            for seed in range(args.seeds):
                scene = thesis_scene(kind, size, d, seed)
                t = scene.truth[0]
                for method in tables:
                    det = detect_sweep(scene.sweep, scene.config.perception, scene.region, method)
                    ok = matches(det, t, detected_tolerance_m(t))
                    hits[method][d] += ok
                    if kind == "crater":
                        rim_rocks[method] += sum(1 for o in det.rocks
                                                 if math.hypot(o.x_m - t.x_m, o.y_m - t.y_m) < t.size_m / 2 + 0.2)
                        if method == "default" and not ok:
                            hidden.append((d, seed, _hidden_depth_mm(scene, seed)))
        for method in tables:
            tables[method][label] = {d: hits[method][d] / args.seeds for d in THESIS_DISTANCES_M}
    for method, table in tables.items():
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
        false += len(detect_sweep(s.sweep, s.config.perception, s.region, "default").obstacles)
    print(f"\nobstacle-free undulating terrain: {false} false obstacles in {args.empty} sweeps")
    doc["empty_false_obstacles"] = false

    counts = {"rock": [0, 0], "crater": [0, 0]}
    errors: list[float] = []
    layout_false = 0
    for seed in range(args.layouts):
        s = layout_scene(seed)
        det = detect_sweep(s.sweep, s.config.perception, s.region, "default")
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
    for kind, (n, n_ok) in counts.items():
        print(f"layouts: {kind}s in view within 3 m marked, centre within 100 mm: {n_ok}/{n}")
    if errors:
        print(f"layouts: centre error median {1000 * float(np.median(errors)):.0f} mm, "
              f"max {1000 * max(errors):.0f} mm; false obstacles {layout_false}")
    doc["layouts"] = {"counts": counts, "false_obstacles": layout_false,
                      "centre_error_median_m": float(np.median(errors)) if errors else None}
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
