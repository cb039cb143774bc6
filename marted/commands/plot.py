"""``marted plot FILE.mcap --out DIR``: figures of a recorded run (matplotlib; PNG, SVG, PDF).

* ``map``: the arena (walls, zones, bin), the last occupancy grid, the obstacles, every plan
  (older ones faint), the pose track, localization fixes and, for sim runs, the true track.
* ``attitude_error`` (sim runs: needs ``/attitude`` and ``/truth``): AHRS roll and pitch
  minus the simulator's truth, interpolated to the AHRS times, in degrees.
* ``localization``: against truth (sim runs), the localizer's error (``/fix/lidar`` against
  ``/truth/lidar``, the LIDAR's true position at the scan: what ``summary.json`` reports as
  ``*_localization_error_m``),
  the body fix's error (``/fix`` against the body's true pose) and its heading error; without
  truth, the fixes' x and y over time.

Prints a JSON summary: the files written and the error statistics drawn.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marted.commands import add_config_argument, check_output_dir, config_from_args
from marted.geometry import wrap_pi_array

NAME = "plot"
HELP = "draw figures of a recorded run: map with obstacles and paths, attitude error, localization fixes"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE.mcap", help="recording(s) of one run, in order")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for the figures")
    parser.add_argument("--format", nargs="+", choices=("png", "svg", "pdf"), default=["png"], metavar="FMT",
                        help="figure formats: png, svg, pdf (default png; several allowed)")
    add_config_argument(parser)


@dataclass
class Run:
    """The series a figure needs, times in seconds of log time."""

    poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    fixes: list[tuple[float, float, float, float]] = field(default_factory=list)  # body poses
    lidar_fixes: list[tuple[float, float, float, float]] = field(default_factory=list)
    truth: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    lidar_truth: dict[float, tuple[float, float]] = field(default_factory=dict)  # scan time -> x, y
    attitude: list[tuple[float, float, float]] = field(default_factory=list)
    plans: list[list[tuple[float, float]]] = field(default_factory=list)
    obstacles: list[Any] = field(default_factory=list)
    grid: Any = None


def load_run(paths: list[str]) -> Run:
    from foxglove_schemas_protobuf.Grid_pb2 import Grid
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from marted.io import foxglove as fx
    from marted.io.recording import read_recording

    run = Run()
    for path in paths:
        for m in read_recording(path).messages:
            t_s = m.log_time_ns * 1e-9
            if m.schema_name == "foxglove.PoseInFrame":
                pose = fx.pose2d_from(PoseInFrame.FromString(m.data))
                # A fix is stamped with its scan's time, logged once it is computed.
                row = (pose.t_s if pose.t_s > 0 else t_s, pose.x_m, pose.y_m, pose.yaw_rad)
                if m.topic == "/pose":
                    run.poses.append((t_s, *row[1:]))
                else:
                    (run.lidar_fixes if m.topic == "/fix/lidar" else run.fixes).append(row)
            elif m.topic == "/truth":
                d = m.decode()
                run.truth.append((t_s, _num(d["x_m"]), _num(d["y_m"]), _num(d["yaw_rad"]), _num(d["roll_rad"]),
                                  _num(d["pitch_rad"])))
            elif m.topic == "/truth/lidar":
                d = m.decode()
                run.lidar_truth[round(_num(d["t_s"]), 6)] = (_num(d["x_m"]), _num(d["y_m"]))
            elif m.topic == "/attitude":
                d = m.decode()
                run.attitude.append((t_s, _num(d["roll_rad"]), _num(d["pitch_rad"])))
            elif m.topic == "/obstacles":
                run.obstacles = fx.obstacles_from(SceneUpdate.FromString(m.data))
            elif m.schema_name == "foxglove.SceneUpdate" and m.topic.startswith("/plan"):
                wps = fx.waypoints_from(SceneUpdate.FromString(m.data))
                if wps:
                    run.plans.append([(w.x_m, w.y_m) for w in wps])
            elif m.topic == "/grid":
                run.grid = fx.occupancy_grid_from(Grid.FromString(m.data))
    return run


def _num(v: Any) -> float:
    return float(v) if v is not None else math.nan


def _rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def attitude_error_deg(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, roll error, pitch error): AHRS minus truth interpolated to the AHRS times."""
    att = np.array(run.attitude, dtype=np.float64).reshape(-1, 3)
    tru = np.array(run.truth, dtype=np.float64).reshape(-1, 6)
    inside = (att[:, 0] >= tru[0, 0]) & (att[:, 0] <= tru[-1, 0])
    att = att[inside]
    roll = np.interp(att[:, 0], tru[:, 0], tru[:, 4])
    pitch = np.interp(att[:, 0], tru[:, 0], tru[:, 5])
    return att[:, 0], np.degrees(wrap_pi_array(att[:, 1] - roll)), np.degrees(wrap_pi_array(att[:, 2] - pitch))


def fix_error(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, position error m, heading error deg) of each fix against truth at its time."""
    fixes = np.array(run.fixes, dtype=np.float64).reshape(-1, 4)
    tru = np.array(run.truth, dtype=np.float64).reshape(-1, 6)
    x = np.interp(fixes[:, 0], tru[:, 0], tru[:, 1])
    y = np.interp(fixes[:, 0], tru[:, 0], tru[:, 2])
    yaw = np.interp(fixes[:, 0], tru[:, 0], np.unwrap(tru[:, 3]))
    return fixes[:, 0], np.hypot(fixes[:, 1] - x, fixes[:, 2] - y), np.degrees(wrap_pi_array(fixes[:, 3] - yaw))


def lidar_fix_error(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(t, position error m) of each ``/fix/lidar`` against ``/truth/lidar`` at its scan time (the sim's score)."""
    rows = [(t, math.hypot(x - run.lidar_truth[round(t, 6)][0], y - run.lidar_truth[round(t, 6)][1]))
            for t, x, y, _ in run.lidar_fixes if round(t, 6) in run.lidar_truth]
    a = np.array(rows, dtype=np.float64).reshape(-1, 2)
    return a[:, 0], a[:, 1]


# ---------------------------------------------------------------------------------------------
# Drawing
# ---------------------------------------------------------------------------------------------


def plot_map(run: Run, config: Any, stem: Path, formats: list[str]) -> list[Path]:
    from matplotlib.patches import Circle, Rectangle

    from marted.figures import new_figure, save
    from marted.messages import Cell

    a = config.arena
    fig = new_figure(11.0, 5.2)
    ax = fig.add_subplot()
    if run.grid is not None:
        g = run.grid
        rgba = np.zeros((*g.cells.shape, 4))
        for cls, color in ((Cell.CONVEX, (0.35, 0.35, 0.4, 0.8)), (Cell.CONCAVE, (0.67, 0.43, 0.24, 0.8)),
                           (Cell.UNKNOWN, (0.85, 0.85, 0.85, 0.6))):
            rgba[g.cells == cls] = color
        ax.imshow(rgba, origin="lower", interpolation="nearest", extent=(
            g.origin_x_m, g.origin_x_m + g.cells.shape[1] * g.resolution_m,
            g.origin_y_m, g.origin_y_m + g.cells.shape[0] * g.resolution_m), zorder=0)
        ax.plot([], [], "s", color=(0.35, 0.35, 0.4), label="grid: convex")
        ax.plot([], [], "s", color=(0.67, 0.43, 0.24), label="grid: concave")
    ax.add_patch(Rectangle((0.0, 0.0), a.length_m, a.width_m, fill=False, lw=2.5, color="black", zorder=3))
    for xz in (a.start_zone_end_m, a.obstacle_zone_end_m):
        ax.axvline(xz, color="0.6", lw=1, ls="--", zorder=1)
    b = a.bin
    ax.add_patch(Rectangle((b.x_min_m, b.y_min_m), b.x_max_m - b.x_min_m, b.y_max_m - b.y_min_m, fill=False,
                           lw=2, color="navy", label="bin", zorder=3))
    kinds = set()
    for o in run.obstacles:
        ax.add_patch(Circle((o.x_m, o.y_m), o.size_m / 2, fill=False, lw=2, zorder=4,
                            color="dimgray" if o.kind == "rock" else "sienna",
                            label=None if o.kind in kinds else f"detected {o.kind}"))
        kinds.add(o.kind)
    for i, plan in enumerate(run.plans):
        last = i == len(run.plans) - 1
        xy = np.array(plan)
        ax.plot(xy[:, 0], xy[:, 1], color="green" if last else "palegreen", lw=2.5 if last else 1, zorder=5,
                label="last plan" if last else ("earlier plans" if i == 0 else None))
    if len(run.truth) > 1:
        tr = np.array(run.truth)
        ax.plot(tr[:, 1], tr[:, 2], color="black", lw=1, label="true track", zorder=6)
    if len(run.poses) > 1:
        po = np.array(run.poses)
        ax.plot(po[:, 1], po[:, 2], color="royalblue", lw=1.8, label="pose track", zorder=6)
    if run.fixes:
        fi = np.array(run.fixes)
        ax.plot(fi[:, 1], fi[:, 2], "x", color="crimson", ms=7, mew=2, label="localization fix (body)", zorder=7)
    ax.set_xlim(-0.8, a.length_m + 0.3)
    ax.set_ylim(-0.3, a.width_m + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("arena map: obstacles, plans, tracks")
    ax.grid(True, color="0.9", lw=0.5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    return save(fig, stem, formats)


def plot_series(series: list[tuple[str, np.ndarray, np.ndarray, str]], title: str, ylabel: str,
                stem: Path, formats: list[str], ylabel2: str | None = None) -> list[Path]:
    """Time series on one axis, or ``label2``'s on a second one below (shared time)."""
    from marted.figures import new_figure, save

    fig = new_figure(9.0, 4.2 if ylabel2 is None else 6.0)
    axes = [fig.add_subplot(2 if ylabel2 else 1, 1, 1)]
    if ylabel2 is not None:
        axes.append(fig.add_subplot(2, 1, 2, sharex=axes[0]))
    for k, (label, t, y, color) in enumerate(series):
        ax = axes[1] if ylabel2 is not None and k == len(series) - 1 else axes[0]
        ax.plot(t, y, color=color, lw=1.5, marker="o" if len(t) < 200 else None, ms=3, label=label)
    for ax, lab in zip(axes, [ylabel, ylabel2], strict=False):
        ax.axhline(0.0, color="0.8", lw=0.8)
        ax.set_ylabel(lab)
        ax.grid(True, color="0.9", lw=0.5)
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title)
    return save(fig, stem, formats)


def run(args: argparse.Namespace) -> int:
    from marted.figures import FiguresUnavailable

    config = config_from_args(args)
    out = check_output_dir(args.out)
    data = load_run(list(args.files))
    formats = list(dict.fromkeys(args.format))
    written: list[Path] = []
    summary: dict[str, object] = {"poses": len(data.poses), "fixes": len(data.fixes), "plans": len(data.plans),
                                  "obstacles": len(data.obstacles), "truth": len(data.truth)}
    try:
        written += plot_map(data, config, out / "map", formats)
        if data.attitude and len(data.truth) > 1:
            t, roll_err, pitch_err = attitude_error_deg(data)
            if t.size:
                written += plot_series(
                    [("roll error", t, roll_err, "tab:red"), ("pitch error", t, pitch_err, "tab:blue")],
                    f"attitude error (AHRS - truth): RMS roll {_rms(roll_err):.3f} deg, "
                    f"pitch {_rms(pitch_err):.3f} deg",
                    "error (deg)", out / "attitude_error", formats)
                summary["attitude_rms_deg"] = {"roll": round(_rms(roll_err), 4), "pitch": round(_rms(pitch_err), 4)}
        if data.fixes and len(data.truth) > 1:
            t, pos_err, yaw_err = fix_error(data)
            tl, lidar_err = lidar_fix_error(data)
            series = [("body fix (/fix) vs body truth", t, pos_err * 1000.0, "tab:orange")]
            title = f"localization: body fix RMS {_rms(pos_err) * 1000:.1f} mm"
            if tl.size:
                series.insert(0, ("localizer (/fix/lidar) vs LIDAR truth", tl, lidar_err * 1000.0, "tab:red"))
                title = (f"localization: localizer RMS {_rms(lidar_err) * 1000:.1f} mm, max "
                         f"{float(lidar_err.max()) * 1000:.1f} mm; body fix RMS {_rms(pos_err) * 1000:.1f} mm")
                summary["localization_error_m"] = {"rms": round(_rms(lidar_err), 5),
                                                   "max": round(float(lidar_err.max()), 5)}
            series.append(("body fix heading error", t, yaw_err, "tab:blue"))
            written += plot_series(series, title, "position error (mm)", out / "localization", formats,
                                   ylabel2="heading error (deg)")
            summary["fix_rms"] = {"position_m": round(_rms(pos_err), 5), "heading_deg": round(_rms(yaw_err), 3)}
        elif data.fixes:
            fixes = np.array(data.fixes).reshape(-1, 4)
            written += plot_series([("x", fixes[:, 0], fixes[:, 1], "tab:red"),
                                    ("y", fixes[:, 0], fixes[:, 2], "tab:blue")],
                                   "localization fixes (body)", "position (m)", out / "localization", formats)
    except FiguresUnavailable as err:
        print(f"marted plot: {err}", file=sys.stderr)
        return 1
    summary["files"] = [str(p) for p in written]
    print(json.dumps(summary))
    return 0
