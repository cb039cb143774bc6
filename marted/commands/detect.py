"""``marted detect``: rocks and craters in a point cloud file, as JSON (and optionally a grid).

The cloud (PCD or .npy N x 3) is in metres, z up, ground near z = 0 under the sensor, the
sensor above the origin at ``rover.lidar_height_m`` unless the PCD ``VIEWPOINT`` says where it
was. With ``--pose X,Y,YAW_DEG`` the cloud is placed in the arena frame at that sensor pose:
wall returns are then ignored and the grid is the whole arena with its walls pre-marked;
without it the grid covers the cloud's own extent.
"""

from __future__ import annotations

import argparse
import json
import math

from marted.commands import add_config_argument, check_output_file, config_from_args

NAME = "detect"
HELP = "detect rocks and craters in a point cloud (PCD or .npy); prints JSON, optionally writes a grid"


def _pose(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW_DEG numbers, got {text!r}") from err
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,YAW_DEG, got {text!r}")
    return values[0], values[1], values[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cloud", metavar="FILE", required=True,
                        help="PCD (ascii, binary or binary_compressed) or .npy N x 3, metres, z up")
    parser.add_argument("--method", choices=("default", "thesis"),
                        help="pipeline (default: perception.method of the config)")
    parser.add_argument("--grid-out", metavar="PATH.yaml",
                        help="write the occupancy grid (ROS map_server YAML + PGM, see marted.io.grid)")
    parser.add_argument("--pose", metavar="X,Y,YAW_DEG", type=_pose,
                        help="sensor x, y (m) and heading (deg) in the arena frame: detect in the arena")
    add_config_argument(parser)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from marted.arena import ArenaMap
    from marted.bench.peers.thesis_detector import detect_by_method
    from marted.clock import MonotonicClock
    from marted.io.pcd import read_cloud
    from marted.perception.grid import arena_grid, cloud_grid, mark_detection
    from marted.perception.result import arena_region
    from marted.perception.warm import warm_up

    if args.grid_out:
        check_output_file(args.grid_out, "--grid-out")
    config = config_from_args(args)
    pc = config.perception
    method = args.method or pc.method
    cloud = read_cloud(args.cloud)
    points = cloud.points_m
    sensor = cloud.viewpoint_xyz_m or (0.0, 0.0, config.rover.lidar_height_m)
    region = None
    if args.pose is not None:
        x, y, yaw_deg = args.pose
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        t = np.array([x, y, 0.0])
        points = points @ R.T + t
        sx, sy, sz = R @ np.array(sensor) + t
        sensor = (float(sx), float(sy), float(sz))
        region = arena_region(config.arena.length_m, config.arena.width_m, pc.wall_margin_m)

    warm_up(pc, sensor[2])  # so elapsed_ms times the detection, not loading compiled kernels
    if method == "thesis":
        from marted.bench.peers.thesis_detector import warm_up as warm_up_thesis

        warm_up_thesis(pc, sensor[2])
    clock = MonotonicClock()
    t0 = clock.now_s()
    detection = detect_by_method(method, points, pc, sensor, region)
    elapsed_ms = (clock.now_s() - t0) * 1e3

    out: dict[str, object] = {"cloud": args.cloud, **detection.to_json(), "elapsed_ms": round(elapsed_ms, 3)}
    if args.grid_out:
        from marted.io.grid import write_grid

        if args.pose is not None:
            base = arena_grid(ArenaMap.from_config(config.arena), pc.grid_resolution_m,
                              config.arena.wall_thickness_m)
        else:
            finite = points[np.isfinite(points).all(axis=1)]
            near = finite[np.hypot(finite[:, 0] - sensor[0], finite[:, 1] - sensor[1]) <= pc.max_range_m]
            base = cloud_grid(near[:, :2], pc.grid_resolution_m)
        grid = mark_detection(base, detection)
        write_grid(args.grid_out, grid)
        out["grid"] = args.grid_out
    print(json.dumps(out))
    return 0
