"""``marted plan``: plan a path on a grid file and print it as JSON."""

from __future__ import annotations

import argparse
import json
import math

from marted.commands import add_config_argument, config_from_args

NAME = "plan"
HELP = "plan a path on an occupancy grid (ROS map YAML) and print it as JSON"


def _pose(text: str, with_yaw: bool | None) -> tuple[float, float, float | None]:
    """``X,Y[,YAW_DEG]``; ``with_yaw`` True requires the yaw, None allows it, False forbids it."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3) or (with_yaw and len(parts) != 3):
        want = "X,Y,YAW_DEG" if with_yaw else "X,Y[,YAW_DEG]"
        raise argparse.ArgumentTypeError(f"expected {want} in metres and degrees, got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"not a number in {text!r}") from err
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"coordinates must be finite, got {text!r}")
    return values[0], values[1], (math.radians(values[2]) if len(values) == 3 else None)


def _start(text: str) -> tuple[float, float, float | None]:
    return _pose(text, True)


def _goal(text: str) -> tuple[float, float, float | None]:
    return _pose(text, None)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", required=True, metavar="GRID.yaml", help="occupancy grid (ROS map_server YAML)")
    parser.add_argument("--start", required=True, type=_start, metavar="X,Y,YAW_DEG",
                        help="start pose in the map frame (metres, degrees)")
    parser.add_argument("--goal", required=True, type=_goal, metavar="X,Y[,YAW_DEG]",
                        help="goal position, optionally with the yaw to arrive at")
    add_config_argument(parser)


def run(args: argparse.Namespace) -> int:
    import time

    from marted.io.grid import read_grid
    from marted.messages import Waypoint
    from marted.planning.inflate import cached_spans
    from marted.planning.planner import Planner
    from marted.planning.tiers import TIERS, tier_radii
    from marted.planning.warm import warm_up

    config = config_from_args(args)
    grid = read_grid(args.map)
    warm_up()
    # The rover's inflation discs at the map's resolution are configuration, computed once and
    # held by a daemon for every plan: elapsed_ms times the plan on this map, not them.
    for tier in TIERS:
        for radius_m in tier_radii(tier, config.rover, config.planning):
            cached_spans(radius_m, grid.resolution_m)
    sx, sy, syaw = args.start
    gx, gy, gyaw = args.goal
    assert syaw is not None  # argparse type _start requires it
    planner = Planner(config.rover, config.planning)
    # The one place the CLI reads the host clock: to report how long the plan took.
    t0 = time.perf_counter()
    result = planner.plan(grid, Waypoint(sx, sy, syaw), (gx, gy), gyaw)
    elapsed_ms = (time.perf_counter() - t0) * 1e3
    doc = {
        "ok": result.ok,
        "tier": result.tier,
        "waypoints": [{"x_m": round(w.x_m, 4), "y_m": round(w.y_m, 4),
                       "yaw_deg": round(math.degrees(w.yaw_rad), 3)} for w in result.waypoints],
        "length_m": round(result.length_m, 4),
        "turns": result.turns,
        "cost": round(result.cost, 4) if result.ok else None,
        "expansions": result.expansions,
        "elapsed_ms": round(elapsed_ms, 3),
        "reason": result.reason,
    }
    print(json.dumps(doc))
    return 0 if result.ok else 1
