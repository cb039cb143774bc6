"""``marted sim``: full simulated missions (the main job), one or a seeded campaign."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from marted.campaign import MAX_TIMEOUT_S
from marted.commands import (
    MAX_SEED,
    add_config_argument,
    add_engine_arguments,
    check_output_dir,
    check_range,
    config_from_args,
    run_on_engine,
)
from marted.config import Config

NAME = "sim"
HELP = "run full RMC missions on the simulator in virtual time (the daemon's own code)"
# Virtual time standing still this long in wall time fails the mission (see marted.clock.run).
STALL_WALL_S = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(parser)
    parser.add_argument("--seed", type=int, default=None, help="world and noise seed (default: the config's sim.seed)")
    parser.add_argument("--runs", type=int, default=1, metavar="K", help="run K missions with seeds seed..seed+K-1")
    parser.add_argument("--out", default="run/sim", metavar="DIR", help="where summary.json, map.png and grid.yaml go")
    parser.add_argument("--realtime", action="store_true", help="run on the wall clock instead of virtual time")
    parser.add_argument("--live", action="store_true",
                        help="serve the Foxglove live view ([live] host/port; needs --realtime)")
    parser.add_argument("--through-emulators", action="store_true",
                        help="real drivers against the SCIP 2.0 emulator and the CAN controller node")
    parser.add_argument("--duration-s", type=float, default=None, help="mission length (default: mission.duration_s)")
    parser.add_argument("--quiet", action="store_true", help="only the summary (no state lines)")
    parser.add_argument("--no-record", action="store_true", help="do not write the MCAP flight recording")
    parser.add_argument("--format", nargs="+", choices=("png", "svg", "pdf"), default=["png"], metavar="FMT",
                        help="map figure formats: png, svg, pdf (default png)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="campaign missions run side by side in N processes (default 1)")
    add_engine_arguments(parser)


def _mission(config: Config, run_dir: Path, through_emulators: bool, realtime: bool, record: bool,
             formats: tuple[str, ...] = ("png",)) -> dict[str, Any]:
    """One mission with its outputs written; the summary (a process-pool job of a campaign)."""
    from marted import clock
    from marted.estimator import Estimator
    from marted.simrun import run_mission, write_outputs

    # Kernels first, outside the watched virtual time: compiling on a cold cache of a busy
    # machine takes longer than the stall limit (the daemon's own warm-up then finds them loaded).
    Estimator(config).warm_up()
    _warm_simulator(config)

    # The CAN driver's reader thread needs a moment of real time to hand frames over.
    grace_s = 0.0005 if through_emulators else 0.0
    wall0 = time.perf_counter()
    try:
        outcome = clock.run(run_mission(config, through_emulators=through_emulators,
                                        record_dir=run_dir / "recording" if record else None),
                            virtual=not realtime, real_io_grace_s=grace_s,
                            stall_wall_s=None if realtime else STALL_WALL_S)
    except clock.VirtualTimeStalled as err:
        return _stalled_summary(config, through_emulators, err, time.perf_counter() - wall0)
    write_outputs(outcome, run_dir, formats)
    summary: dict[str, Any] = outcome.summary
    return summary


def _warm_simulator(config: Config) -> None:
    """Cast one moving scan, with echoes, in the mission's world on a throwaway rig and noise
    stream: the ray-casting kernels load (or compile, on a cold cache) before virtual time is
    watched, not inside the first scan period of the mission."""
    import numpy as np

    from marted.clock import ManualClock
    from marted.sim.lidar_model import simulate_echo_scan, simulate_scan
    from marted.sim.rig import SimRig

    rig = SimRig.from_config(config, ManualClock(0.0))
    first, last = config.lidar.first_step, config.lidar.last_step
    R, p = rig.scan_sensor_poses(0.0, first, last, (0.0, 0.0))
    simulate_scan(rig.world, R, p, np.random.default_rng(0), config.sim.lidar, first, last)
    simulate_echo_scan(rig.world, R, p, np.random.default_rng(0), config.sim.lidar, first, last)


def _stalled_summary(config: Config, through_emulators: bool, err: Exception, wall_s: float) -> dict[str, Any]:
    """A mission whose virtual time stopped: failed, with the reason, never a hang."""
    import structlog

    structlog.get_logger("marted.sim").error("mission_stalled", seed=config.sim.seed, reason=str(err))
    print(f"marted sim: seed {config.sim.seed}: {err}", file=sys.stderr, flush=True)
    return {"success": False, "cycles": 0, "regolith_kg": 0.0, "collisions": 0, "collision_events": [],
            "ended": f"stalled: {err}", "max_localization_error_m": math.nan, "seed": config.sim.seed,
            "through_emulators": through_emulators, "wall_s": round(wall_s, 2)}


def run(args: argparse.Namespace) -> int:
    from marted import logsetup

    check_range(args.seed, "--seed", 0, MAX_SEED)
    check_range(args.runs, "--runs", 1, 100_000)
    check_range(args.jobs, "--jobs", 1, 256)
    check_range(args.duration_s, "--duration-s", 0.001, 86_400.0)
    check_range(args.timeout_s, "--timeout-s", 0.001, MAX_TIMEOUT_S)
    base = config_from_args(args)
    if args.seed is None:
        check_range(base.sim.seed, "sim.seed of the config", 0, MAX_SEED)
    check_output_dir(args.out)
    live = args.live or base.live.enabled
    if live and (not args.realtime or args.runs > 1):
        # Virtual time runs a mission in seconds: nothing a viewer could follow.
        msg = "--live" if args.live else "[live] enabled"
        if args.live:
            print(f"marted sim: {msg} needs --realtime and a single run", file=sys.stderr)
            return 2
        print(f"marted sim: {msg} ignored: the live view needs --realtime and a single run", file=sys.stderr)
        live = False
    level = "warning" if args.quiet or args.runs > 1 else base.logging.level
    logsetup.configure(level, base.logging.format)
    seed0 = base.sim.seed if args.seed is None else args.seed
    out = Path(args.out)
    jobs = []
    for k in range(args.runs):
        seed = seed0 + k
        updates: dict[str, dict[str, object]] = {"sim": {"seed": seed}, "live": {"enabled": live}}
        if args.duration_s is not None:
            updates["mission"] = {"duration_s": args.duration_s}
        run_dir = out if args.runs == 1 else out / f"seed{seed:04d}"
        # Campaigns skip the recording unless asked: 200 missions of MCAP is a lot of disk.
        record = not args.no_record and args.runs == 1
        jobs.append((base.with_updates(**updates), run_dir, args.through_emulators, args.realtime, record,
                     tuple(dict.fromkeys(args.format))))
    if args.runs > 1:
        from marted.campaign import MissionSpec, summarize

        specs = [MissionSpec(f"seed{job[0].sim.seed:04d}", job[0], job[1], through_emulators=args.through_emulators,
                             realtime=args.realtime) for job in jobs]
        results = run_on_engine("sim", args, specs, out, level)
        if results is None:
            return 2
        campaign = summarize(results)
        (out / "campaign.json").write_text(json.dumps(campaign, indent=2) + "\n", encoding="utf-8")
        print(json.dumps(campaign))
        return 0 if campaign["failures"] == 0 else 1
    s = _mission(*jobs[0])
    print(json.dumps({k: v for k, v in s.items() if k not in ("collision_events",)}))
    if s["ended"] == "interrupted":
        return 130  # the shell's convention for a run ended by SIGINT
    return 0 if s["success"] else 1
