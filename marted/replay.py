"""Replay a flight recording through the daemon's own estimator core and report every difference.

The daemon's decisions are deterministic functions of what it recorded, so a replay with the
same config reproduces them to rounding; a difference means the code, the config or the file
changed. Messages are taken in log-time order on a :class:`~marted.clock.ManualClock`, and each
decision goes back through :class:`~marted.estimator.Estimator`: **fixes** (``/fix/lidar``, thesis
3.2) from the ``/scan`` at the fix's time, the first one as the initial (start zone) fix and the
later ones with the yaw of the last ``/pose`` as hint; **detections** (``/obstacles``, thesis
4.2) from the sweep rebuilt with the exact scans, body poses and gimbal angles ``/sweep`` holds,
its cloud checked byte for byte against ``/cloud`` and the merged grid against ``/grid``;
**plans** (``/plan``, thesis 5) from the start and goal yaw in the plan's metadata on the grid in
force. Failed plans are not recorded, so a planner that failed in between is not reproduced.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from marted.clock import ManualClock
from marted.config import Config
from marted.errors import BadInput, MartedError
from marted.estimator import Estimator
from marted.io import foxglove as fx
from marted.io.recording import RecordedMessage, Recording, read_recording
from marted.localization.deskew import BodyMotion
from marted.messages import LidarScan, Obstacle, OccupancyGrid, PointCloud, Waypoint
from marted.perception.result import PerceptionError
from marted.perception.sweep import FRONT_STEP, STEP_RAD, BodyPose, assemble_sweep
from marted.planning.planner import PlanningError

# The channels a replay reads; every other one is skipped without decoding.
TOPICS = frozenset({"/scan", "/pose", "/fix/motion", "/fix/lidar", "/cloud", "/sweep", "/obstacles", "/grid", "/plan"})


class ReplayError(BadInput):
    """The file cannot be replayed (not MCAP, unreadable, or nothing in it)."""


@dataclass(frozen=True, slots=True)
class Tolerances:
    """How far a replayed output may be from the recorded one (the algorithms are deterministic)."""

    xy_m: float = 1e-6
    yaw_rad: float = 1e-6
    size_m: float = 1e-6


@dataclass
class Section:
    """Counts and worst differences of one kind of decision."""

    replayed: int = 0
    matched: int = 0
    max_dxy_m: float = 0.0
    max_dyaw_deg: float = 0.0
    max_dsize_m: float = 0.0
    skipped: int = 0
    mismatches: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self, *, sizes: bool = False) -> dict[str, Any]:
        out: dict[str, Any] = {"replayed": self.replayed, "matched": self.matched,
                               "max_dxy_m": self.max_dxy_m, "max_dyaw_deg": self.max_dyaw_deg}
        if sizes:
            out["max_dsize_m"] = self.max_dsize_m
        out["skipped"] = self.skipped
        out["mismatches"] = list(self.mismatches)
        return out


@dataclass(frozen=True, slots=True)
class ReplayReport:
    fixes: dict[str, Any]
    detections: dict[str, Any]
    plans: dict[str, Any]
    complete: bool  # False: the file ends early (crash) and was replayed up to its last whole chunk
    read_error: str
    errors: tuple[dict[str, Any], ...]  # messages that could not be decoded
    messages: int
    duration_s: float

    @property
    def ok(self) -> bool:
        return not self.errors and all(
            not s["mismatches"] and s["matched"] == s["replayed"] and not s["skipped"]
            for s in (self.fixes, self.detections, self.plans))

    def to_json(self) -> dict[str, Any]:
        return {"fixes": self.fixes, "detections": self.detections, "plans": self.plans, "ok": self.ok,
                "complete": self.complete, "read_error": self.read_error, "errors": list(self.errors),
                "messages": self.messages, "duration_s": round(self.duration_s, 3)}


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def scan_from(msg: Any) -> LidarScan:
    """A recorded LaserScan as the :class:`LidarScan` the daemon had (step geometry restored).

    The file stores the first and last angle; the increment is snapped back to a whole number
    of UTM steps so every beam angle is bit for bit the driver's.
    """
    scan = fx.lidar_scan_from(msg)
    inc = scan.angle_increment_rad
    cluster = round(inc / STEP_RAD)
    if cluster >= 1 and abs(inc - cluster * STEP_RAD) <= 1e-12:
        first = scan.angle_min_rad / STEP_RAD + FRONT_STEP - 0.5 * (cluster - 1)
        scan = replace(scan, angle_increment_rad=cluster * STEP_RAD, first_step=round(first))
    return scan


def _meta(msg: Any) -> dict[str, str]:
    return {kv.key: kv.value for e in msg.entities for kv in e.metadata}


def _opt_float(text: str | None) -> float | None:
    if text is None or text == "None":
        return None
    return float(text)


def _obstacle_json(o: Obstacle) -> dict[str, Any]:
    return {"kind": o.kind, "x_m": o.x_m, "y_m": o.y_m, "size_m": o.size_m, "height_m": o.height_m,
            "points": o.points}


class _Replay:
    def __init__(self, config: Config, tol: Tolerances) -> None:
        self.config = config
        self.tol = tol
        self.clock = ManualClock()
        # The daemon's own estimator core: the same localizer, detector, map fusion and planner.
        self.core = Estimator(config)
        self.base_grid = self.core.base_grid
        self.replayed_grid: OccupancyGrid = self.base_grid
        self.grid: OccupancyGrid = self.base_grid  # in force for planning
        self.scans: dict[int, LidarScan] = {}
        self.motions: dict[int, BodyMotion] = {}  # by scan time: the motion each moving fix was deskewed with
        self.last_pose_yaw: float | None = None
        self.cloud: tuple[int, bytes] | None = None
        self.detection: tuple[int, Any] | None = None  # (log time, Detection or error text)
        self.fixes, self.detections, self.plans = Section(), Section(), Section()
        self.grids_replayed = self.grids_matched = self.clouds_matched = 0
        self.errors: list[dict[str, Any]] = []

    # ---------------------------------------------------------------- dispatch
    def run(self, messages: Iterable[RecordedMessage]) -> None:
        ordered = sorted((m for m in messages if m.topic in TOPICS), key=lambda m: m.log_time_ns)
        for m in ordered:
            self.clock.set(max(self.clock.now_s(), m.log_time_ns / 1e9))
            try:
                msg = m.decode()
                getattr(self, "on_" + m.topic.strip("/").replace("/", "_"))(m, msg)
            except (DecodeError, ValueError, TypeError, KeyError, IndexError) as err:
                # A corrupt message spoils one check, not the replay.
                self.errors.append({"t_s": self.clock.now_s(), "topic": m.topic,
                                    "error": f"{type(err).__name__}: {err}"})

    @property
    def now_s(self) -> float:
        return round(self.clock.now_s(), 6)

    # ---------------------------------------------------------------- inputs
    def on_scan(self, m: RecordedMessage, msg: Any) -> None:
        self.scans[fx.time_ns(fx.seconds(msg.timestamp))] = scan_from(msg)

    def on_fix_motion(self, m: RecordedMessage, doc: dict[str, Any]) -> None:
        self.motions[fx.time_ns(float(doc["t_s"]))] = BodyMotion(float(doc["speed_m_s"]), float(doc["yaw_rate_rad_s"]),
                                                                 float(doc["lateral_m_s"]))

    def on_pose(self, m: RecordedMessage, msg: Any) -> None:
        self.last_pose_yaw = fx.pose2d_from(msg).yaw_rad

    def on_cloud(self, m: RecordedMessage, msg: Any) -> None:
        self.cloud = (m.log_time_ns, bytes(msg.data))

    def on_grid(self, m: RecordedMessage, msg: Any) -> None:
        recorded = fx.occupancy_grid_from(msg)
        if self.detection is not None and self.detection[0] == m.log_time_ns and not isinstance(
                self.detection[1], str):
            self.grids_replayed += 1
            if _same_grid(self.replayed_grid, recorded):
                self.grids_matched += 1
                self.grid = self.replayed_grid
                return
            self.detections.mismatches.append({"t_s": self.now_s, "what": "grid",
                                               "detail": "the grid marked with the replayed detection differs"})
        self.replayed_grid = self.grid = recorded

    # ---------------------------------------------------------------- localization
    def on_fix_lidar(self, m: RecordedMessage, msg: Any) -> None:
        rec = fx.pose2d_from(msg)
        s = self.fixes
        s.replayed += 1
        scan = self.scans.get(fx.time_ns(rec.t_s))
        if scan is None:
            s.mismatches.append({"t_s": self.now_s, "what": "no /scan at the fix's time"})
            return
        initial = self.last_pose_yaw is None
        hint = None if initial else self.last_pose_yaw
        motion = self.motions.pop(fx.time_ns(rec.t_s), None)  # a fix on the move: deskewed as it was
        fix = self.core.localize(scan, initial=initial, yaw_hint_rad=hint, motion=motion)
        base = {"t_s": self.now_s, "initial": initial,
                "recorded": {"x_m": rec.x_m, "y_m": rec.y_m, "yaw_rad": rec.yaw_rad}}
        if not fix.ok:
            s.mismatches.append({**base, "what": "replayed fix failed", "reason": fix.reason})
            return
        dxy = math.hypot(fix.x_m - rec.x_m, fix.y_m - rec.y_m)
        dyaw = abs(_wrap(fix.yaw_rad - rec.yaw_rad))
        s.max_dxy_m = max(s.max_dxy_m, dxy)
        s.max_dyaw_deg = max(s.max_dyaw_deg, math.degrees(dyaw))
        if dxy <= self.tol.xy_m and dyaw <= self.tol.yaw_rad:
            s.matched += 1
        else:
            s.mismatches.append({**base, "what": "fix differs", "dxy_m": dxy, "dyaw_deg": math.degrees(dyaw),
                                 "replayed": {"x_m": fix.x_m, "y_m": fix.y_m, "yaw_rad": fix.yaw_rad}})

    # ---------------------------------------------------------------- detection
    def on_sweep(self, m: RecordedMessage, doc: dict[str, Any]) -> None:
        times = [float(t) for t in doc["scan_t_s"]]
        scans: list[LidarScan] = []
        bodies: dict[float, BodyPose] = {}
        for k, t in enumerate(times):
            scan = self.scans.get(fx.time_ns(t))
            if scan is None:
                self.detection = (m.log_time_ns, f"the sweep's scan at t = {t:.6f} s is not in /scan")
                return
            scans.append(replace(scan, t_s=t, gimbal_roll_rad=float(doc["gimbal_roll_rad"][k]),
                                 gimbal_pitch_rad=float(doc["gimbal_pitch_rad"][k])))
            bodies[t] = BodyPose(*(float(doc[f][k]) for f in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad",
                                                                "yaw_rad")))
        try:
            sweep = assemble_sweep(scans, bodies.__getitem__, self.config.rover)
            if self.cloud is not None and self.cloud[0] == m.log_time_ns:
                # The daemon recorded the cloud of the very sweep it detected on.
                cloud = fx.point_cloud(PointCloud(scans[-1].t_s, sweep.cloud())).data
                if cloud == self.cloud[1]:
                    self.clouds_matched += 1
                else:
                    self.detections.mismatches.append({"t_s": self.now_s, "what": "cloud",
                                                       "detail": "the rebuilt sweep's cloud differs from /cloud"})
            self.detection = (m.log_time_ns, self.core.detect(sweep))
        except PerceptionError as err:
            self.detection = (m.log_time_ns, f"replayed detection failed: {err}")

    def on_obstacles(self, m: RecordedMessage, msg: Any) -> None:
        recorded = fx.obstacles_from(msg)
        s = self.detections
        pending, self.detection = self.detection, None
        if pending is None or pending[0] != m.log_time_ns:
            s.skipped += 1  # a recording without /sweep: the sweep cannot be rebuilt exactly
            return
        s.replayed += 1
        self.detection = pending  # the /grid of this sweep follows at the same time
        base: dict[str, Any] = {"t_s": self.now_s}
        if isinstance(pending[1], str):
            s.mismatches.append({**base, "what": pending[1]})
            return
        detection = pending[1]
        self.replayed_grid = self.core.add_detection(detection)
        replayed = list(detection.obstacles)
        problems: list[str] = []
        if len(replayed) != len(recorded):
            problems.append(f"{len(replayed)} obstacles replayed, {len(recorded)} recorded")
        for i, (a, b) in enumerate(zip(replayed, recorded, strict=False)):
            dxy = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            dsize = max(abs(a.size_m - b.size_m), abs(a.height_m - b.height_m))
            s.max_dxy_m = max(s.max_dxy_m, dxy)
            s.max_dsize_m = max(s.max_dsize_m, dsize)
            if a.kind != b.kind:
                problems.append(f"obstacle {i}: {a.kind} replayed, {b.kind} recorded")
            if dxy > self.tol.xy_m or dsize > self.tol.size_m:
                problems.append(f"obstacle {i}: centre off by {dxy:.3g} m, size/height by {dsize:.3g} m")
            if a.points != b.points:
                problems.append(f"obstacle {i}: {a.points} points replayed, {b.points} recorded")
        if problems:
            s.mismatches.append({**base, "what": "obstacles differ", "problems": problems,
                                 "replayed": [_obstacle_json(o) for o in replayed],
                                 "recorded": [_obstacle_json(o) for o in recorded]})
        else:
            s.matched += 1

    # ---------------------------------------------------------------- planning
    def on_plan(self, m: RecordedMessage, msg: Any) -> None:
        recorded = fx.waypoints_from(msg)
        s = self.plans
        s.replayed += 1
        base: dict[str, Any] = {"t_s": self.now_s}
        if len(recorded) < 2:
            s.mismatches.append({**base, "what": f"a recorded plan has {len(recorded)} waypoints"})
            return
        meta = _meta(msg)
        if "start_yaw_rad" in meta:
            start = Waypoint(float(meta["start_x_m"]), float(meta["start_y_m"]), float(meta["start_yaw_rad"]))
            goal_yaw = _opt_float(meta.get("goal_yaw_rad"))
        else:
            # An older recording without the request: the start yaw from the last pose.
            if self.last_pose_yaw is None:
                s.skipped += 1
                s.replayed -= 1
                return
            start = Waypoint(recorded[0].x_m, recorded[0].y_m, self.last_pose_yaw)
            goal_yaw = recorded[-1].yaw_rad
        goal_xy = (recorded[-1].x_m, recorded[-1].y_m)
        try:
            self.core.grid = self.grid
            result = self.core.plan(start, goal_xy, goal_yaw).result
        except PlanningError as err:
            s.mismatches.append({**base, "what": f"replayed plan raised: {err}"})
            return
        if not result.ok:
            s.mismatches.append({**base, "what": "no path on replay", "reason": result.reason})
            return
        replayed = list(result.waypoints)
        problems: list[str] = []
        if len(replayed) != len(recorded):
            problems.append(f"{len(replayed)} waypoints replayed, {len(recorded)} recorded")
        for i, (a, b) in enumerate(zip(replayed, recorded, strict=False)):
            dxy = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            dyaw = abs(_wrap(a.yaw_rad - b.yaw_rad))
            s.max_dxy_m = max(s.max_dxy_m, dxy)
            s.max_dyaw_deg = max(s.max_dyaw_deg, math.degrees(dyaw))
            if dxy > self.tol.xy_m or dyaw > self.tol.yaw_rad:
                problems.append(f"waypoint {i} off by {dxy:.3g} m, {math.degrees(dyaw):.3g} deg")
        if problems:
            s.mismatches.append({**base, "what": "plan differs", "problems": problems, "tier": result.tier,
                                 "replayed": [[w.x_m, w.y_m, w.yaw_rad] for w in replayed],
                                 "recorded": [[w.x_m, w.y_m, w.yaw_rad] for w in recorded]})
        else:
            s.matched += 1


def _same_grid(a: OccupancyGrid, b: OccupancyGrid) -> bool:
    if a.cells.shape != b.cells.shape or not np.array_equal(a.cells, b.cells):
        return False
    if (a.origin_x_m, a.origin_y_m, a.resolution_m) != (b.origin_x_m, b.origin_y_m, b.resolution_m):
        return False
    if a.depth_m is None or b.depth_m is None:
        return a.depth_m is None and b.depth_m is None
    # The file holds depths as float32.
    return bool(np.array_equal(a.depth_m.astype(np.float32), b.depth_m.astype(np.float32), equal_nan=True))


def replay(recording: Recording, config: Config, tolerances: Tolerances | None = None) -> ReplayReport:
    """Redo the recorded fixes, detections and plans with ``config``; every difference is reported."""
    if not recording.messages:
        detail = f" ({recording.error})" if recording.error else ""
        raise ReplayError(f"the recording holds no readable message{detail}")
    r = _Replay(config, tolerances or Tolerances())
    r.run(recording.messages)
    det = r.detections.to_json(sizes=True)
    det["clouds_matched"] = r.clouds_matched
    det["grids_replayed"] = r.grids_replayed
    det["grids_matched"] = r.grids_matched
    t = [m.log_time_ns for m in recording.messages]
    return ReplayReport(fixes=r.fixes.to_json(), detections=det, plans=r.plans.to_json(),
                        complete=recording.complete, read_error=recording.error, errors=tuple(r.errors),
                        messages=len(recording.messages), duration_s=(max(t) - min(t)) / 1e9)


def replay_file(path: str | Path, config: Config, tolerances: Tolerances | None = None) -> ReplayReport:
    """:func:`replay` of one MCAP file; raises :class:`ReplayError` for a file that is not one."""
    try:
        recording = read_recording(path)
    except MartedError as err:
        raise ReplayError(str(err)) from err
    try:
        return replay(recording, config, tolerances)
    except ReplayError as err:
        raise ReplayError(f"{path}: {err}") from err


def format_table(report: ReplayReport) -> str:
    """The report as a plain-text table (the command prints it)."""
    rows = [("fixes", report.fixes), ("detections", report.detections), ("plans", report.plans)]
    lines = [f"{'decision':<11}{'replayed':>9}{'matched':>9}{'skipped':>9}{'max dxy m':>12}{'max dyaw deg':>14}"]
    for name, s in rows:
        lines.append(f"{name:<11}{s['replayed']:>9}{s['matched']:>9}{s['skipped']:>9}"
                     f"{s['max_dxy_m']:>12.3g}{s['max_dyaw_deg']:>14.3g}")
    d = report.detections
    lines.append(f"clouds rebuilt byte-identical: {d['clouds_matched']}/{d['replayed']}, "
                 f"grids identical: {d['grids_matched']}/{d['grids_replayed']}")
    if not report.complete:
        lines.append(f"file ends early (replayed up to its last whole chunk): {report.read_error}")
    for name, s in rows:
        for mm in s["mismatches"]:
            extra = "; ".join(mm.get("problems", [])) or mm.get("reason", "")
            lines.append(f"MISMATCH {name} at t = {mm['t_s']:.3f} s: {mm['what']}{': ' + extra if extra else ''}")
    for e in report.errors:
        lines.append(f"ERROR {e['topic']} at t = {e['t_s']:.3f} s: {e['error']}")
    lines.append("OK: every replayed decision matches the recording" if report.ok
                 else "DIFFERENT: the replay does not reproduce the recording")
    return "\n".join(lines)
