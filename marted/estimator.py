"""The rover's estimator core: attitude, pose, map and plans, synchronous, with no clock or I/O.

Every input comes in as a typed message with its own time stamp (IMU samples, wheel odometry,
scans, detections) and every answer is a function of those inputs and the config, so the daemon
and ``marted replay`` run the same code and get the same decisions. It composes the pure
algorithm packages: the AHRS (thesis eqs. 14-20), the pose tracker and the one-scan localizer
(thesis 3.2), sweep assembly, detection and map fusion (thesis 4.2) and the heading-aware A*
with its fallback tiers (thesis 5). The daemon's task steps feed it; the mission asks it.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from marted.arena import ArenaMap
from marted.attitude import ahrs, zeroing
from marted.config import Config
from marted.geometry import LIDAR_STEPS_PER_REV, wrap_pi
from marted.localization.deskew import BodyMotion
from marted.localization.matching import Fix, Localizer, PosePrior
from marted.localization.tracker import FixDecision, PoseTracker
from marted.messages import Attitude, FloatArray, ImuSample, LidarScan, OccupancyGrid, Pose2D, Waypoint, WheelOdometry
from marted.perception.detect import detect_sweep
from marted.perception.echo import EchoFilter
from marted.perception.grid import MapFusion, arena_grid
from marted.perception.result import Detection, Region, arena_region
from marted.perception.sweep import BodyPose, Sweep, assemble_sweep, pose_interpolator
from marted.planning.footprint import rotation_clear
from marted.planning.planner import PlanningError, PlanResult
from marted.planning.replan import Replanner
from marted.planning.tiers import TierMaps, build_tier_maps

HISTORY = 2000  # poses and attitudes kept for sweep assembly (>= 10 s at 62.5 Hz)
TRACK_HISTORY = 128  # tracked states at their own times, for fixes from scans taken on the move
# A scan newer than the last tracked state is met by extrapolating at most this far.
EXTRAPOLATE_MAX_S = 0.1
# Wheel speed older than this is not used to remove the centripetal acceleration of turns.
SPEED_FRESH_S = 0.2


def _lerp_track(track: Sequence[tuple[float, float, float, float]], t_s: float) -> tuple[float, float, float]:
    """(x, y, yaw) of a time-sorted track at ``t_s``: between its states, or on from its last
    two for at most ``EXTRAPOLATE_MAX_S``; the first state before the track."""
    k = bisect.bisect_right([e[0] for e in track], t_s)
    if k == 0 or len(track) == 1:
        return track[0][1:] if k == 0 else track[-1][1:]
    i, j = (k - 1, k) if k < len(track) else (len(track) - 2, len(track) - 1)
    (ta, xa, ya, wa), (tb, xb, yb, wb) = track[i], track[j]
    span = tb - ta
    f = 0.0 if span <= 0 else min((t_s - ta) / span, 1.0 + EXTRAPOLATE_MAX_S / span)
    return xa + f * (xb - xa), ya + f * (yb - ya), wrap_pi(wa + f * wrap_pi(wb - wa))


@dataclass(frozen=True)
class PlannedLeg:
    """A plan and the start it was planned from (a neighbouring cell when the rover's own failed)."""

    start: Waypoint
    result: PlanResult


class Estimator:
    """The estimates and the queries the mission makes of them."""

    def __init__(self, config: Config) -> None:
        self.config = config
        self.arena = ArenaMap.from_config(config.arena)
        self.ahrs_params = ahrs.AhrsParams.from_config(config.attitude, config.imu.data_interval_ms,
                                                     max_speed_m_s=config.rover.max_speed_m_s)
        self.ahrs_state: ahrs.AhrsState | None = None
        self.attitude: Attitude | None = None
        self.attitudes: deque[Attitude] = deque(maxlen=HISTORY)
        self.calibration: zeroing.Calibration | None = None
        self.imu_rejected = 0
        self.echo_filter = EchoFilter(config.lidar)  # surface echoes through dust (lidar.echo)
        self.localizer = Localizer(config.rover, config.arena, config.localization)
        self.tracker = PoseTracker(config.rover, config.localization)
        self.poses: deque[Pose2D] = deque(maxlen=HISTORY)
        self.track: deque[tuple[float, float, float, float]] = deque(maxlen=TRACK_HISTORY)
        self.odometry: WheelOdometry | None = None
        self.region: Region = arena_region(self.arena.length_m, self.arena.width_m,
                                           config.perception.onboard_wall_margin_m)
        self.base_grid = arena_grid(self.arena, config.perception.grid_resolution_m, config.arena.wall_thickness_m)
        self.grid: OccupancyGrid = self.base_grid
        self.fusion = MapFusion(self.base_grid)
        self.detections: list[Detection] = []
        self.replanner = Replanner(config.rover, config.planning)
        # Tier-1 maps of the current grid for turn and reverse checks (key: unknown blocked).
        self._turn_maps: dict[bool, tuple[OccupancyGrid, TierMaps]] = {}

    # ------------------------------------------------------------------ attitude
    def start_attitude(self, cal: zeroing.Calibration, last_device_t_ms: float) -> None:
        """(Re)start the AHRS from a calibration; the yaw so far is kept (gravity says nothing of it)."""
        yaw = self.attitude.yaw_rad if self.attitude is not None else 0.0
        self.calibration = cal
        self.ahrs_state = ahrs.initial_state(self.ahrs_params, cal.gravity_g, cal.gyro_bias_dps, cal.samples,
                                             cal.window_s, yaw, last_device_t_ms)

    def on_imu(self, sample: ImuSample) -> Attitude | None:
        """Integrate one sample (thesis eq. 20, with bias tracking and gravity correction)."""
        state = self.ahrs_state
        if state is None:
            return None
        odo = self.odometry
        speed = None if odo is None or sample.t_s - odo.t_s > SPEED_FRESH_S else 0.5 * (odo.left_m_s + odo.right_m_s)
        new = ahrs.update(state, sample, self.ahrs_params, speed)
        if new.rejected != state.rejected:
            self.imu_rejected += 1
        self.ahrs_state = new
        att = ahrs.to_attitude(new, sample.t_s, self.ahrs_params)
        self.attitude = att
        self.attitudes.append(att)
        return att

    @property
    def body_rate_rad_s(self) -> tuple[float, float, float] | None:
        return self.ahrs_state.rate_rad_s if self.ahrs_state is not None else None

    # ------------------------------------------------------------------ scans
    def surface_scan(self, scan: LidarScan) -> LidarScan:
        """The scan with each step's surface echo (dust echoes dropped, counted in ``echo_filter``)."""
        return self.echo_filter(scan)

    # ------------------------------------------------------------------ pose
    def on_odometry(self, odom: WheelOdometry) -> bool:
        """Dead reckoning: travel from the wheels, the turn from the AHRS (thesis eq. 20)."""
        if self.odometry is not None and odom.t_s <= self.odometry.t_s:
            return False
        self.odometry = odom
        self.tracker.on_odometry(odom, self.yaw_at(odom.t_s))
        state = self.tracker.state
        if state is not None:
            self.track.append((state.t_s, float(state.mean[0]), float(state.mean[1]), float(state.mean[2])))
        return True

    def yaw_at(self, t_s: float) -> float | None:
        """The AHRS yaw at ``t_s`` (between the attitudes around it; the latest for a later time).

        The turn of a wheel-odometry step is the AHRS yaw increment between the samples' own
        times: the latest attitude is up to a drive period newer than the odometry, which while
        turning at 45 deg/s is two degrees of heading put on the wrong step.
        """
        att = self.attitudes
        if not att:
            return None
        if t_s >= att[-1].t_s:
            return att[-1].yaw_rad
        k = bisect.bisect_right([a.t_s for a in att], t_s)
        if k == 0:
            return att[0].yaw_rad
        a, b = att[k - 1], att[k]
        f = 0.0 if b.t_s <= a.t_s else (t_s - a.t_s) / (b.t_s - a.t_s)
        return wrap_pi(a.yaw_rad + f * wrap_pi(b.yaw_rad - a.yaw_rad))

    def timing_cov(self, sweep_s: float) -> FloatArray:
        """Sensor-pose covariance from motion over the uncertainty of a scan's time against the
        track: the track is sampled once per odometry step and a scan not deskewed spreads over
        ``sweep_s`` (each uniform: variance T^2 / 12), at the current speed and turn rate (the
        sensor ``lidar_forward_m`` ahead of the body also moves with the turn)."""
        track = self.track
        step_s = track[-1][0] - track[-2][0] if len(track) >= 2 else 0.0
        var_t = (step_s * step_s + sweep_s * sweep_s) / 12.0
        odo, rate = self.odometry, self.body_rate_rad_s
        v = 0.0 if odo is None else 0.5 * (odo.left_m_s + odo.right_m_s)
        w = 0.0 if rate is None else float(rate[2])
        lever = self.config.rover.lidar_forward_m * w
        pos = (v * v + lever * lever) * var_t
        return np.diag([pos, pos, w * w * var_t])

    def body_at(self, t_s: float) -> tuple[float, float, float] | None:
        """The tracked body pose (x, y, yaw) at ``t_s``: interpolated between the tracked states
        around it, or extrapolated from the last two (at most ``EXTRAPOLATE_MAX_S``) for a scan
        newer than the last odometry. None before tracking starts."""
        state, track = self.tracker.state, self.track
        if state is None:
            return None
        if not track:
            return float(state.mean[0]), float(state.mean[1]), float(state.mean[2])
        return _lerp_track(track, t_s)

    def record_pose(self, t_s: float) -> Pose2D | None:
        """The tracked pose now, kept in the history sweeps are assembled from."""
        pose = self.tracker.pose()
        if pose is not None:
            self.poses.append(replace(pose, t_s=t_s))
        return pose

    def pose(self) -> Pose2D | None:
        return self.tracker.pose()

    def tracked_inputs(self, at: tuple[float, float, float] | None = None) -> tuple[float | None, PosePrior | None]:
        """The yaw hint and pose prior a tracked fix takes, read now (on the loop, not in a worker);
        ``at``: the body pose at the scan's time (:meth:`body_at`) for a scan taken on the move."""
        return self.tracker.yaw_hint_rad(at), self.tracker.sensor_prior(at)

    def localize(self, scan: LidarScan, *, initial: bool, yaw_hint_rad: float | None = None,
                 prior: PosePrior | None = None, motion: BodyMotion | None = None) -> Fix:
        """One-scan fix (thesis 3.2): the initial one breaks the start zone's symmetry; later ones
        take a yaw hint and a pose prior (``Fix.ok`` gates on the confidence against it too).
        With the body's ``motion`` during the scan (:meth:`scan_motion`) it is deskewed first."""
        if initial:
            return self.localizer.fix_scan(scan, initial=True, motion=motion)
        if prior is None:
            return self.localizer.fix_scan(scan, initial=False, yaw_hint_rad=yaw_hint_rad, motion=motion)
        return self.localizer.fix_tracked(scan, yaw_hint_rad, prior, motion)

    def scan_motion(self, scan: LidarScan) -> BodyMotion | None:
        """The body's motion over a scan: the wheels' mean speed (fresh within ``SPEED_FRESH_S``)
        and the AHRS yaw rate over the scan's own span (the last attitudes when the span is
        newer). None when either is unknown."""
        odo, att = self.odometry, self.attitudes
        if odo is None or abs(odo.t_s - scan.t_s) > SPEED_FRESH_S or len(att) < 2:
            return None
        t0 = scan.t_s
        t1 = t0 + scan.scan_period_s * len(scan.ranges_m) / LIDAR_STEPS_PER_REV
        if t1 > att[-1].t_s:
            t0, t1 = att[-2].t_s, att[-1].t_s
        y0, y1 = self.yaw_at(t0), self.yaw_at(t1)
        if y0 is None or y1 is None or t1 - t0 <= 1e-4:
            return None
        return BodyMotion(0.5 * (odo.left_m_s + odo.right_m_s), wrap_pi(y1 - y0) / (t1 - t0))

    def apply_fix(self, fix: Fix, t_s: float, *, initial: bool,
                  at: tuple[float, float, float] | None = None, sweep_s: float = 0.0) -> FixDecision:
        """Give a good fix to the tracker: it starts the track, or passes its consistency gate.

        ``at``: the tracked body pose at the scan's time (a scan taken on the move): the
        correction found there moves the track now, and the tracked history with it, so a
        later scan's pose is taken from the corrected track. Such a fix carries the motion over
        its timing uncertainty as well (:meth:`timing_cov`; ``sweep_s``: the scan's own
        duration not deskewed).
        """
        if initial or self.tracker.state is None:
            self.tracker.initialize(fix, t_s, self.attitude.yaw_rad if self.attitude is not None else None)
            self.track.clear()
            return FixDecision(True, True, 0.0, "initial fix")
        before = self.tracker.state.mean[:3].copy()
        if at is not None:
            fix = replace(fix, cov=fix.cov + self.timing_cov(sweep_s))
        decision = self.tracker.on_fix(fix, t_s, at)
        if decision.accepted:
            dx, dy, dyaw = (float(v) for v in self.tracker.state.mean[:3] - before)
            self.track = deque(((t, x + dx, y + dy, wrap_pi(w + dyaw)) for t, x, y, w in self.track),
                               maxlen=TRACK_HISTORY)
        return decision

    # ------------------------------------------------------------------ map
    def assemble(self, scans: Sequence[LidarScan]) -> tuple[Sweep, list[BodyPose]] | None:
        """Place the scans of a sweep with the body pose at each one's time stamp."""
        if not self.poses or not self.attitudes:
            return None
        pose_at = pose_interpolator(list(self.poses), list(self.attitudes))
        return assemble_sweep(scans, pose_at, self.config.rover), [pose_at(s.t_s) for s in scans]

    def detect(self, sweep: Sweep) -> Detection:
        """Obstacles of one sweep (thesis 4.2); raises PerceptionError when there is no ground."""
        return detect_sweep(sweep, self.config.perception, self.region)

    def add_detection(self, detection: Detection) -> OccupancyGrid:
        self.detections.append(detection)
        self.grid = self.fusion.add(detection)
        return self.grid

    # ------------------------------------------------------------------ plans
    def plan(self, start: Waypoint, goal_xy: tuple[float, float], goal_yaw_rad: float | None = None) -> PlannedLeg:
        """A path on the current grid (thesis 5, fallback tiers).

        The tracked pose is good to a few centimetres, so the rover may stand on either side of a
        cell edge: stopped against an inflated obstacle its own cell may have no move out where a
        neighbouring cell has. When the rover's cell fails, the cells next to it are tried, nearest
        first (the first leg then starts within one cell of the planned line, inside the margin).
        """
        result = self.replanner.plan(self.grid, start, goal_xy, goal_yaw_rad)  # PlanningError: off the grid
        if result.ok:
            return PlannedLeg(start, result)
        res = self.grid.resolution_m
        for dx, dy in sorted(((i, j) for i in (-1, 0, 1) for j in (-1, 0, 1) if i or j),
                             key=lambda d: math.hypot(*d)):
            near = Waypoint(start.x_m + dx * res, start.y_m + dy * res, start.yaw_rad)
            try:
                retry = self.replanner.plan(self.grid, near, goal_xy, goal_yaw_rad)
            except PlanningError:
                continue  # that cell is inside the obstacles or off the grid
            if retry.ok:
                return PlannedLeg(near, retry)
        return PlannedLeg(start, result)

    def can_turn_at(self, x_m: float, y_m: float, *, seen_only: bool = False) -> bool:
        """Whether the rover may turn in place here (tier-1 Turn Grid); with ``seen_only``
        unknown cells count as obstacles (the turn must sweep seen ground)."""
        free = self.tier1_maps(seen_only).turn_free
        r, c = self.grid.cell_of(x_m, y_m)
        return 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and bool(free[r, c])

    def can_rotate(self, x_m: float, y_m: float, yaw_from_rad: float, yaw_to_rad: float) -> bool:
        """Whether the footprint swept by a turn in place between the yaws stays off obstacles."""
        rover = self.config.rover
        return rotation_clear(self.grid, self.tier1_maps(False).obstacle, x_m, y_m, yaw_from_rad, yaw_to_rad,
                              rover.length_m, rover.width_m, self.config.planning.margin_m)

    def can_back_along(self, start_xy: tuple[float, float], end_xy: tuple[float, float],
                       step_m: float = 0.025, *, seen_only: bool = True) -> bool:
        """Whether a straight leg stays on Forward-free ground (tier 1); with ``seen_only`` unknown
        cells count as obstacles (backing up, the LIDAR looks the other way)."""
        free = self.tier1_maps(seen_only).forward_free
        (x0, y0), (x1, y1) = start_xy, end_xy
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / step_m))
        for k in range(n + 1):
            r, c = self.grid.cell_of(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n)
            if not (0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]):
                return False
        return True

    def known_along_m(self, points_xy: Sequence[tuple[float, float]], half_width_m: float, max_view_m: float,
                      x_band_m: tuple[float, float]) -> float:
        """How far along the polyline the map already knows the ground the rover would cover.

        A cell is known when a sweep saw it from at most ``max_view_m`` (the map keeps each
        cell's nearest view) or it is a fixed wall. Only cells with x inside ``x_band_m`` (the
        obstacle band) need to be known; the path's corridor is ``half_width_m`` to each side.
        Returns the length up to the first point whose corridor holds an unknown cell (the whole
        length when none does).
        """
        fusion, grid = self.fusion, self.grid
        res = grid.resolution_m
        rows, cols = grid.cells.shape
        cx = grid.origin_x_m + (np.arange(cols) + 0.5) * res
        unknown = ~((fusion.range_m <= max_view_m) | fusion.fixed)
        unknown &= ((cx >= x_band_m[0]) & (cx <= x_band_m[1]))[None, :]
        radius = max(1, math.ceil(half_width_m / res))
        yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
        blocked = ndimage.binary_dilation(unknown, structure=(xx * xx + yy * yy) * res * res <= half_width_m ** 2)
        done_m = 0.0
        for (x0, y0), (x1, y1) in itertools.pairwise(points_xy):
            length = math.hypot(x1 - x0, y1 - y0)
            n = max(1, math.ceil(length / (0.5 * res)))
            for k in range(n + 1):
                r, c = grid.cell_of(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n)
                if 0 <= r < rows and 0 <= c < cols and blocked[r, c]:
                    return done_m + length * k / n
            done_m += length
        return done_m

    def tier1_maps(self, seen_only: bool) -> TierMaps:
        cached = self._turn_maps.get(seen_only)
        if cached is None or cached[0] is not self.grid:
            planning = self.config.planning
            if seen_only:
                planning = planning.model_copy(update={"unknown_policy": "blocked"})
            cached = (self.grid, build_tier_maps(self.grid, 1, self.config.rover, planning))
            self._turn_maps[seen_only] = cached
        return cached[1]

    # ------------------------------------------------------------------ kernels
    def warm_up(self) -> None:
        """Load or compile every numba kernel the mission calls, so none compiles after READY."""
        from marted.localization.warm import warm_up as localization_warm_up
        from marted.perception.warm import warm_up as perception_warm_up
        from marted.planning.warm import warm_up as planning_warm_up

        c = self.config
        planning_warm_up()
        perception_warm_up(c.perception, c.rover.lidar_height_m)
        localization_warm_up(c.rover, c.arena, c.localization)
