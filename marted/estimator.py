"""The rover's estimator core: attitude, pose, map and plans, synchronous, with no clock or I/O.

Every input comes in as a typed message with its own time stamp (IMU samples, wheel odometry,
scans, detections) and every answer is a function of those inputs and the config, so the daemon
and ``marted replay`` run the same code and get the same decisions. It composes the pure
algorithm packages: the AHRS (thesis eqs. 14-20), the pose tracker and the one-scan localizer
(thesis 3.2), sweep assembly, detection and map fusion (thesis 4.2) and the heading-aware A*
with its fallback tiers (thesis 5). The daemon's task steps feed it; the mission asks it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

from marted.arena import ArenaMap
from marted.attitude import ahrs, zeroing
from marted.config import Config
from marted.localization.matching import Fix, Localizer, PosePrior
from marted.localization.tracker import FixDecision, PoseTracker
from marted.messages import Attitude, ImuSample, LidarScan, OccupancyGrid, Pose2D, Waypoint, WheelOdometry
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
# Wheel speed older than this is not used to remove the centripetal acceleration of turns.
SPEED_FRESH_S = 0.2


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
        self.tracker.on_odometry(odom, self.attitude.yaw_rad if self.attitude is not None else None)
        return True

    def record_pose(self, t_s: float) -> Pose2D | None:
        """The tracked pose now, kept in the history sweeps are assembled from."""
        pose = self.tracker.pose()
        if pose is not None:
            self.poses.append(replace(pose, t_s=t_s))
        return pose

    def pose(self) -> Pose2D | None:
        return self.tracker.pose()

    def tracked_inputs(self) -> tuple[float | None, PosePrior | None]:
        """The yaw hint and pose prior a tracked fix takes, read now (on the loop, not in a worker)."""
        return self.tracker.yaw_hint_rad(), self.tracker.sensor_prior()

    def localize(self, scan: LidarScan, *, initial: bool, yaw_hint_rad: float | None = None,
                 prior: PosePrior | None = None) -> Fix:
        """One-scan fix (thesis 3.2): the initial one breaks the start zone's symmetry; later ones
        take a yaw hint and a pose prior (``Fix.ok`` gates on the confidence against it too)."""
        if initial:
            return self.localizer.fix_scan(scan, initial=True)
        if prior is None:
            return self.localizer.fix_scan(scan, initial=False, yaw_hint_rad=yaw_hint_rad)
        return self.localizer.fix_tracked(scan, yaw_hint_rad, prior)

    def apply_fix(self, fix: Fix, t_s: float, *, initial: bool) -> FixDecision:
        """Give a good fix to the tracker: it starts the track, or passes its consistency gate."""
        if initial or self.tracker.state is None:
            self.tracker.initialize(fix, t_s, self.attitude.yaw_rad if self.attitude is not None else None)
            return FixDecision(True, True, 0.0, "initial fix")
        return self.tracker.on_fix(fix, t_s)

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
