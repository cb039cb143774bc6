#!/usr/bin/env python3
"""Digging dust through the emulators: the same seeded dust missions on the plain simulator and
through the SCIP emulator and the real LIDAR client (``marted sim --through-emulators``).

    .venv/bin/python tools/dust_emulated.py [--first-seed 0] [--seeds 6] [--jobs 2]
        [--modes plain emulated] [--duration-s S] [--json FILE]

Each mission runs ``configs/sim-dust.toml`` as it is (NE stream, surface echoes, density
1.5 /m) and is scored as ``tools/dust_campaign.py`` scores it: success, cycles, collisions, the
largest fix error, dust echoes simulated (the emulator's head measures every 25 ms scan, sent
or not, so it simulates more) and those the daemon saw and rejected, and false obstacles
(detections farther than 0.15 m from every true rock and crater, merged within 0.2 m).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from types import SimpleNamespace
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(REPO))

MODES = ("plain", "emulated")


def run_one(mode: str, seed: int, duration_s: float | None) -> dict[str, Any]:
    from dust_campaign import _false_obstacles

    from marted import clock, logsetup
    from marted.config import load
    from marted.estimator import Estimator
    from marted.sim import dust as dust_mod
    from marted.simrun import run_mission

    logsetup.configure("error", "console")
    config = load(REPO / "configs" / "sim-dust.toml").with_updates(
        sim={"seed": seed}, paths={"state_dir": str(REPO / "run" / "state")},
        can={"dbc_path": str(REPO / "configs" / "marted_drive.dbc")})
    if duration_s is not None:
        config = config.with_updates(mission={"duration_s": duration_s})
    Estimator(config).warm_up()
    emulated = mode == "emulated"
    wall0 = time.perf_counter()
    try:
        outcome = clock.run(run_mission(config, through_emulators=emulated), virtual=True,
                            real_io_grace_s=0.0005 if emulated else 0.0, stall_wall_s=120.0)
    except Exception as err:  # one mission's failure is a result, not the run's end
        return {"mode": mode, "seed": seed, "success": False, "error": f"{type(err).__name__}: {err}"}
    s = outcome.summary
    field = dust_mod.field_of(outcome.rig)
    paths: list[tuple[float, float, float, float, float]] = []
    if field is not None:
        life_s = 3.0 * field.cfg.settling_s
        paths = [(c[0], c[1], float(field.drift_m_s[0]), float(field.drift_m_s[1]), life_s) for c in field.emitted()]
    out = {"mode": mode, "seed": seed, "success": bool(s["success"]), "cycles": s["cycles"],
           "collisions": s["collisions"], "max_fix_error_m": s["max_localization_error_m"],
           "dust_echoes_simulated": field.dust_echoes if field is not None else 0,
           "dust_echoes_seen": s["dust_echoes_seen"], "dust_echoes_rejected": s["dust_echoes_rejected"],
           "ended": s["ended"][:90], "wall_s": round(time.perf_counter() - wall0, 1)}
    # The scoring reads outcome.daemon.detections and outcome.rig: the detections are the estimator's.
    scored = SimpleNamespace(daemon=SimpleNamespace(detections=outcome.daemon.core.detections), rig=outcome.rig)
    out.update(_false_obstacles(scored, paths))
    return out


def _table(results: list[dict[str, Any]], modes: list[str]) -> str:
    head = (f"{'mode':9} {'seeds':>5} {'success':>7} {'cycles':>6} {'collis.':>7} {'max fix mm':>10} "
            f"{'false obst.':>11} {'dust sim.':>9} {'seen':>8} {'rejected':>8}")
    lines = [head]
    for m in modes:
        rs = [r for r in results if r["mode"] == m]
        fix = [r["max_fix_error_m"] for r in rs if isinstance(r.get("max_fix_error_m"), float)
               and math.isfinite(r["max_fix_error_m"])]

        def total(key: str, rows: list[dict[str, Any]] = rs) -> int:
            return sum(int(r.get(key) or 0) for r in rows)

        lines.append(f"{m:9} {len(rs):5d} {total('success'):7d} {total('cycles'):6d} {total('collisions'):7d} "
                     f"{1000 * max(fix, default=math.nan):10.1f} {total('false_obstacles'):11d} "
                     f"{total('dust_echoes_simulated'):9d} {total('dust_echoes_seen'):8d} "
                     f"{total('dust_echoes_rejected'):8d}")
    per_seed = sorted({r["seed"] for r in results})
    lines.append("cycles per seed: " + "  ".join(
        f"{s}:" + "/".join(str(next((r.get("cycles", "x") for r in results if r["seed"] == s and r["mode"] == m),
                                    "-")) for m in modes) for s in per_seed))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--seeds", type=int, default=6)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1 or args.first_seed < 0 or (args.duration_s is not None
                                                                   and not args.duration_s > 0):
        print("dust_emulated: --seeds and --jobs need >= 1, --first-seed >= 0, --duration-s > 0",
              file=sys.stderr)
        return 2
    jobs = [(m, s) for m in args.modes for s in range(args.first_seed, args.first_seed + args.seeds)]
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(run_one, m, s, args.duration_s) for m, s in jobs]
        for f in as_completed(futures):
            r = f.result()
            results.append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "false_at"}), flush=True)
    results.sort(key=lambda r: (r["mode"], r["seed"]))
    print(_table(results, args.modes))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
