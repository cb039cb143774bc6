"""Configuration: pydantic models loaded from one explicit TOML file.

Every key carries its unit; unknown keys are errors; ranges are checked on load. A bad file
raises :class:`ConfigError` listing every bad field in one message. Each subsystem owns one
section (``[attitude]``, ``[planning]``, ...); the simulator and fault injection live in
``[sim]`` of the same file, as ArduPilot keeps its ``SIM_*`` parameters.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Frac = Annotated[float, Field(ge=0, le=1)]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ConfigError(Exception):
    """A config file that cannot be used; ``str()`` lists every problem, one per line."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        super().__init__(f"{path}: {len(problems)} problem(s)\n" + "\n".join(f"  {p}" for p in problems))

    def __reduce__(self) -> tuple[type[ConfigError], tuple[str, list[str]]]:
        # Rebuilt from its fields, not from the message (a worker process may send one back).
        return (type(self), (self.path, self.problems))


# ---------------------------------------------------------------------------------------------
# The world the rover works in
# ---------------------------------------------------------------------------------------------


class Box(Section):
    """An axis-aligned box in the arena frame (a bin, a pillar)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    height_m: Pos

    @model_validator(mode="after")
    def _ordered(self) -> Box:
        if self.x_max_m <= self.x_min_m or self.y_max_m <= self.y_min_m:
            raise ValueError("box needs x_min_m < x_max_m and y_min_m < y_max_m")
        return self


class Opening(Section):
    """A known opening in a wall (an entrance), from ``from_m`` to ``to_m`` along the wall: x for
    the right (y = 0) and left (y = width) walls, y for the start (x = 0) and far (x = length) ones."""

    wall: Literal["right", "far", "left", "start"]
    from_m: NonNeg
    to_m: NonNeg

    @model_validator(mode="after")
    def _ordered(self) -> Opening:
        if not self.from_m < self.to_m:
            raise ValueError("an opening needs from_m < to_m")
        return self


# Arena sizes are bounded so that grids and simulated heightmaps stay a sane size (an RMC arena
# is 7.38 m x 3.78 m; 20 m leaves room for any practice field).
ArenaM = Annotated[float, Field(gt=0, le=20.0)]


class ArenaConfig(Section):
    length_m: ArenaM = 7.38
    width_m: ArenaM = 3.78
    wall_height_m: Annotated[float, Field(gt=0, le=5.0)] = 0.46
    wall_thickness_m: Annotated[float, Field(gt=0, le=1.0)] = 0.05
    start_zone_end_m: ArenaM = 1.50
    obstacle_zone_end_m: ArenaM = 4.44
    # The collection bin stands outside the arena against the starting-end wall (UNCONFIRMED
    # size/position, hardware.md section 1): centred on the wall, 1.65 m x 0.48 m.
    bin: Box = Box(x_min_m=-0.53, x_max_m=-0.05, y_min_m=1.065, y_max_m=2.715, height_m=0.6)
    # Openings of the a priori map (entrances): localization expects returns through them.
    # Unknown ones are inferred from the scan (marted.localization.matching).
    openings: tuple[Opening, ...] = ()

    @model_validator(mode="after")
    def _zones(self) -> ArenaConfig:
        if not self.start_zone_end_m < self.obstacle_zone_end_m < self.length_m:
            raise ValueError("zones need start_zone_end_m < obstacle_zone_end_m < length_m")
        return self


class RoverConfig(Section):
    # Within the RMC envelope (1.5 m x 0.75 m) and small enough to turn in place inside the
    # 1.5 m starting zone: the half-diagonal (0.54 m) plus margins fits twice in 1.5 m.
    length_m: Pos = 0.90
    width_m: Pos = 0.60
    track_m: Pos = 0.50  # distance between left and right wheel contact lines
    wheelbase_m: Pos = 0.65  # front to rear axle
    wheel_clearance_m: Pos = 0.10  # ground to belly; deeper craters and taller rocks collide
    # LIDAR gimbal base in the body frame (body origin on the ground, midway between wheels).
    lidar_forward_m: float = 0.35
    lidar_height_m: Pos = 0.35
    max_speed_m_s: Pos = 0.40
    max_accel_m_s2: Pos = 0.8
    max_turn_rate_dps: Pos = 45.0
    # Regolith carried per dig (the simulated excavator fills this much each cycle).
    load_kg: Pos = 10.0


# ---------------------------------------------------------------------------------------------
# Devices and backends
# ---------------------------------------------------------------------------------------------


class BackendsConfig(Section):
    """Which implementation sits behind each seam (chosen by name, imported lazily)."""

    imu: Literal["sim", "phidget"] = "sim"
    gimbal: Literal["sim", "phidget"] = "sim"
    lidar: Literal["sim", "hokuyo"] = "sim"
    drive: Literal["sim", "can"] = "sim"


class ImuConfig(Section):
    data_interval_ms: Annotated[int, Field(ge=1, le=1000)] = 16
    serial_number: int = -1  # -1: any device
    hub_port: int = -1
    attach_timeout_ms: Annotated[int, Field(ge=100)] = 5000
    # A sample older than this is stale: the attitude task declares a fault.
    stale_after_ms: Annotated[int, Field(ge=1)] = 200
    # zeroGyro() takes the device this long (hardware.md s.4: 1-2 s, rover still).
    zero_gyro_ms: Annotated[int, Field(ge=0, le=10_000)] = 2000
    # Samples are never dropped; a backlog beyond this is counted and logged (reader too slow).
    backlog_warn_samples: Annotated[int, Field(ge=10)] = 1000


class ServoChannel(Section):
    channel: Annotated[int, Field(ge=0, le=15)]
    min_pulse_us: Pos = 600.0
    max_pulse_us: Pos = 2400.0
    # Servo position (deg of the library's position scale) that levels this axis.
    centre_deg: float = 90.0
    sign: Literal[-1, 1] = 1


class GimbalConfig(Section):
    serial_number: int = -1
    roll: ServoChannel = ServoChannel(channel=0)
    pitch: ServoChannel = ServoChannel(channel=1)
    travel_deg: Annotated[float, Field(gt=0, le=90)] = 40.0  # +- about level
    # Hitec HS-5645MG: about 0.23 s per 60 deg at 4.8 V.
    rate_dps: Pos = 260.0
    deadband_deg: NonNeg = 0.1
    attach_timeout_ms: Annotated[int, Field(ge=100)] = 5000
    hub_port: int = -1  # RCC1000 on a VINT hub: its port; 1061: -1
    accel_dps2: Pos = 20_000.0  # high: the velocity limit alone shapes the motion


class LidarConfig(Section):
    host: str = "192.168.0.10"
    port: Annotated[int, Field(ge=1, le=65535)] = 10940
    first_step: Annotated[int, Field(ge=0, le=1080)] = 0
    last_step: Annotated[int, Field(ge=0, le=1080)] = 1080
    connect_timeout_ms: Annotated[int, Field(ge=10)] = 2000
    silence_timeout_ms: Annotated[int, Field(ge=10)] = 500
    reconnect_initial_ms: Annotated[int, Field(ge=1)] = 100
    reconnect_max_ms: Annotated[int, Field(ge=1)] = 5000
    # The stream start() asks for: MD distances, ME + intensities, ND all echoes, NE both.
    stream_command: Literal["MD", "ME", "ND", "NE"] = "MD"
    # How long start() waits out a sensor that refuses time sync (status 10) while it boots,
    # retrying with the reconnect backoff.
    boot_timeout_ms: Annotated[int, Field(ge=0)] = 30000
    # Which echo of a step the estimators take (marted.perception.echo): "surface" picks the echo
    # whose intensity for its range fits a surface and drops dust; "first" takes the first echo.
    # Needs intensities (ME/NE) and, to see through dust, every echo (NE).
    echo: Literal["surface", "first"] = "surface"
    # Sensor calibration: intensity of a white Lambertian target at 1 m, normal incidence (the
    # receiver saturates nearer than echo_near_m).
    echo_intensity_at_1m: Pos = 4000.0
    echo_near_m: Pos = 0.3
    # Largest apparent reflectance of a dust echo: pi / (2 S) of an optically thick cloud, lidar
    # ratio S >= 40 sr for mineral dust.
    echo_dust_max_reflectance: Annotated[float, Field(gt=0, lt=1)] = 0.04
    # A weaker echo is a surface only on a run of this many steps, neighbours within the tolerance.
    echo_run_steps: Annotated[int, Field(ge=2, le=100)] = 8
    echo_run_tolerance_m: Pos = 0.05

    @model_validator(mode="after")
    def _steps(self) -> LidarConfig:
        if self.last_step < self.first_step:
            raise ValueError("last_step must not be below first_step")
        return self


class CanConfig(Section):
    # socketcan on the rover (bring can0 up outside the daemon); slcan: a serial port or a
    # socket://host:port URL; virtual (one process) and udp_multicast (channel = group) in tests.
    interface: Literal["socketcan", "slcan", "virtual", "udp_multicast"] = "socketcan"
    channel: str = "can0"
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 500_000
    dbc_path: str = "configs/marted_drive.dbc"
    # CANopen node ids: heartbeats go out on 0x700 + node id.
    node_id: Annotated[int, Field(ge=1, le=127)] = 1
    controller_node_id: Annotated[int, Field(ge=1, le=127)] = 16
    # Driver deadman: zero speed once the daemon has not updated the command for this long.
    command_timeout_ms: Annotated[float, Field(ge=10, le=5000)] = 200.0
    # No fresh odometry or speed frame (counter advanced) for this long: the controller is silent or
    # stuck; the driver stops and reports it.
    odometry_timeout_ms: Annotated[float, Field(ge=10, le=5000)] = 200.0
    # The same for controller status frames (sent every 100 ms): stale or stuck status stops the drive.
    status_timeout_ms: Annotated[float, Field(ge=10, le=5000)] = 500.0
    heartbeat_period_ms: Annotated[float, Field(ge=10, le=10_000)] = 200.0
    # After error-passive, a failed send or a reopen the drive stays stopped at least this long and
    # until the controller is heard (bus-off: until it is heard, the bus reopened with backoff).
    fault_hold_ms: Annotated[float, Field(ge=0, le=60_000)] = 500.0
    reopen_initial_ms: Annotated[float, Field(ge=1)] = 100.0
    reopen_max_ms: Annotated[float, Field(ge=1)] = 5000.0
    udp_port: Annotated[int, Field(ge=1, le=65535)] = 43113  # udp_multicast only
    slcan_sleep_after_open_s: Annotated[float, Field(ge=0, le=10)] = 0.0  # some adapters reset on open


# ---------------------------------------------------------------------------------------------
# Tasks and algorithms
# ---------------------------------------------------------------------------------------------


# A period below 1 ms would only spin the event loop; above a minute a task is as good as off.
PeriodMs = Annotated[float, Field(ge=1.0, le=60_000.0)]
BudgetMs = Annotated[float, Field(ge=0.01, le=60_000.0)]


class TasksConfig(Section):
    # The attitude task runs at the IMU's own pace (imu.data_interval_ms), the LIDAR task at the
    # sensor's (25 ms); the others at these periods.
    gimbal_period_ms: PeriodMs = 100.0
    drive_period_ms: PeriodMs = 50.0
    watchdog_period_ms: PeriodMs = 250.0
    telemetry_period_ms: PeriodMs = 500.0
    # A task whose step takes longer than its budget counts an overrun.
    attitude_budget_ms: BudgetMs = 2.0
    gimbal_budget_ms: BudgetMs = 5.0
    lidar_budget_ms: BudgetMs = 30.0
    drive_budget_ms: BudgetMs = 5.0
    watchdog_budget_ms: BudgetMs = 5.0
    telemetry_budget_ms: BudgetMs = 20.0
    # With no scan wanted the LIDAR link is checked this often; a scan taking longer than the
    # stall time is a LIDAR fault; odometry older than its stale time while driving a drive fault.
    lidar_check_ms: PeriodMs = 1000.0
    lidar_stall_ms: PeriodMs = 2000.0
    odometry_stale_ms: PeriodMs = 300.0


class AttitudeConfig(Section):
    mode: Literal["fused", "thesis"] = "fused"
    zeroing_window_s: Pos = 3.0
    # Stillness test during zeroing (and for bias tracking in fused mode).
    still_gyro_dps: Pos = 0.6
    still_accel_g: Pos = 0.01
    dt_min_ms: Pos = 1.0
    dt_max_ms: Pos = 100.0
    calibration_path: str = "calibration.json"  # relative to paths.state_dir
    # Fused mode: quiet samples must last this long before bias tracking trusts stillness.
    still_min_s: Pos = 0.5
    still_rate_mean_dps: Pos = 0.1  # and the body rate averaged over 0.25 s stays below this
    # Sensor model the fused filter weighs with (Phidgets 1044 datasheet, hardware.md s.4).
    gyro_noise_dps: Pos = 0.095  # white-noise sigma of one sample
    gyro_bias_walk_dps: Pos = 0.0042  # bias random walk reached in 1 s
    gyro_bias_init_dps: Pos = 0.05  # residual bias right after the device's zeroGyro
    accel_noise_g: Pos = 280e-6
    # Gravity-reference sigma while still (covers accelerations too small to flag motion) and
    # while driving (linear accelerations over rough ground); innovations beyond the gate
    # (in sigmas) are treated as acceleration and down-weighted.
    still_accel_sigma_g: Pos = 0.002
    drive_accel_sigma_g: Pos = 0.001
    drive_accel_corr_s: Pos = 0.1  # how long driving accelerations last (their correlation time)
    accel_gate: Annotated[float, Field(ge=1.0, le=10.0)] = 2.0
    # Forward-speed input (wheel odometry): its error, relative (skid slip) plus absolute (the
    # lag of a held 20-50 ms update), weighs the centripetal residual left after removing v * w_z.
    speed_error_frac: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    speed_error_m_s: NonNeg = 0.02


class SassConfig(Section):
    roll_offset_deg: float = 0.0
    pitch_offset_deg: float = 0.0
    # 3D sweeps. "ground_range": scan lines evenly spaced on flat ground from sweep_near_m to
    # sweep_far_m (even angle steps leave 12 cm between lines at 2.5 m, enough to miss a
    # crater's visible inside). "angle": evenly in angle over the two pitch limits (degrees
    # above the horizon, so -25 looks down).
    sweep_spacing: Literal["ground_range", "angle"] = "ground_range"
    sweep_near_m: Pos = 0.45
    sweep_far_m: Pos = 4.0
    sweep_min_pitch_deg: float = -25.0
    sweep_max_pitch_deg: float = 5.0
    sweep_scans: Annotated[int, Field(ge=2, le=1000)] = 100
    # Servo targets lead the attitude by this much (half the update period plus servo lag).
    lead_ms: Annotated[float, Field(ge=0, le=500)] = 50.0


class LocalizationConfig(Section):
    # Line extraction (thesis 3.2). The split threshold sits at 5 sigma of the UTM-30LX range
    # noise so noise alone rarely splits a wall; a corner or a pillar face always does.
    split_threshold_m: Pos = 0.05
    min_segment_points: Annotated[int, Field(ge=3)] = 12
    min_range_m: Pos = 0.1
    max_range_m: Pos = 12.0
    # Consecutive returns farther apart than this (plus a grazing-incidence allowance) start a
    # new segment: an occluding edge.
    break_distance_m: Pos = 0.2
    # Map matching: a line within this angle of a wall direction may be that wall.
    wall_angle_tolerance_deg: Annotated[float, Field(gt=0, le=30)] = 10.0
    coarse_tolerance_m: Pos = 0.15  # inlier gate for unrefined candidates
    inlier_tolerance_m: Pos = 0.05  # final inlier gate (5 sigma of the range noise)
    min_axis_points: Annotated[int, Field(ge=3)] = 10  # inliers needed on x walls and on y walls
    # ... spread over at least this much of one wall on each axis (longer than a pillar face).
    min_wall_span_m: Pos = 0.5
    # Candidates scoring at least this fraction of the best are equally viable (symmetry). At
    # least 0.7: the matcher fits in full only candidates above 0.6 of the best.
    viable_score_ratio: Annotated[float, Field(ge=0.7, le=1)] = 0.85
    start_zone_margin_m: NonNeg = 0.25
    # A fix is given only with at least this confidence (whole-scan consistency of the chosen
    # candidate times its separation from the runner-up; see marted.localization.matching).
    min_fix_confidence: Annotated[float, Field(ge=0, le=1)] = 0.5
    # A position prior rejects candidates farther than this many of its sigmas.
    prior_gate_sigmas: Annotated[float, Field(gt=0)] = 5.0
    max_yaw_hint_error_deg: Annotated[float, Field(gt=0, le=90)] = 45.0
    # Added to the least-squares covariance: wall flatness and map errors the noise model lacks.
    fix_sigma_floor_m: NonNeg = 0.003
    fix_sigma_floor_deg: NonNeg = 0.05
    # Pose tracker between fixes.
    # Along-track and side-slip error grow as a random walk over the distance travelled:
    # sigma = value * sqrt(distance_m) (0.05: 5 cm after 1 m, 9 cm after 3 m).
    odometry_sigma_m_sqrt_m: NonNeg = 0.05
    lateral_sigma_m_sqrt_m: NonNeg = 0.03
    wheel_yaw_sigma_frac: NonNeg = 0.3  # skid-steer wheel yaw is poor: fraction of the turn
    gyro_yaw_sigma_frac: NonNeg = 0.02  # the AHRS yaw increment, when the daemon supplies it
    ahrs_yaw_sigma_deg: Pos = 0.5
    ahrs_offset_walk_deg_sqrt_s: NonNeg = 0.02  # AHRS heading drift against the arena
    ahrs_offset_sigma_deg: NonNeg = 2.0  # initial uncertainty of that offset
    gate_chi2: Pos = 16.27  # 3 dof, 99.9 %
    reset_after_rejections: Annotated[int, Field(ge=1)] = 3

    @model_validator(mode="after")
    def _consistent(self) -> LocalizationConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("needs min_range_m < max_range_m")
        if self.coarse_tolerance_m < self.inlier_tolerance_m:
            raise ValueError("needs coarse_tolerance_m >= inlier_tolerance_m")
        return self


class PerceptionConfig(Section):
    method: Literal["default", "thesis"] = "default"
    voxel_m: Annotated[float, Field(ge=0.001, le=1.0)] = 0.05
    tile_m: Annotated[float, Field(ge=0.05, le=50.0)] = 1.0
    cluster_distance_m: Pos = 0.10
    min_cluster_points: Annotated[int, Field(ge=1)] = 4
    # Thesis pipeline: RANSAC inlier distance, i.e. the obstacle threshold of section 4.3.
    obstacle_height_m: Pos = 0.075
    ransac_iterations: Annotated[int, Field(ge=1, le=10_000)] = 100
    # 5 mm .. 1 m: finer cells make an arena grid of tens of millions of cells for nothing.
    grid_resolution_m: Annotated[float, Field(ge=0.005, le=1.0)] = 0.05
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    # Both pipelines look this far (horizontally) from the sensor, inside the walls by the margin.
    max_range_m: Annotated[float, Field(gt=0, le=30)] = 4.0
    wall_margin_m: NonNeg = 0.10
    # The rover's own sweeps: its walls are placed by the tracked pose, a few centimetres off.
    onboard_wall_margin_m: NonNeg = 0.15
    # Default pipeline: height above / depth below the fitted ground that marks a cell.
    rock_min_height_m: Annotated[float, Field(gt=0, le=0.5)] = 0.045
    crater_min_depth_m: Annotated[float, Field(gt=0, le=0.5)] = 0.025
    ground_block_m: Annotated[float, Field(gt=0, le=1.0)] = 0.10
    ground_window_m: Annotated[float, Field(gt=0, le=5.0)] = 0.8
    ground_inlier_m: Pos = 0.03
    flat_cell_spread_m: Pos = 0.04
    # Ground must lie within this of z = 0 (arena frame, or the CLI cloud convention).
    ground_tolerance_m: Pos = 0.25
    # Hidden ground (grid UNKNOWN): a gap of ground returns at least this long along the line of
    # sight, within this range of the sensor (see marted.perception.detect).
    shadow_min_gap_m: Pos = 0.2
    shadow_max_range_m: Pos = 3.2
    # Rim shadows (ordered sweeps): a gap of min..max along one line of sight whose last return
    # before it stands rim_min_height_m above the ground and rim_min_prominence_m above the
    # returns 7-16 cm before it (a narrow rim ridge, not a broad crest), on at least
    # rim_min_lines lines of sight. A crater found only so is reported hidden_crater_depth_m deep.
    # The rim-shadow cue finds craters hidden behind their rim from 0.35 m (thesis test at 2.5 m:
    # 100 % with it, 80 % without). Jumps ending at a wall's foot and far-rim shadows behind a
    # crater already seen are not evidence (tools/detection_campaign.py --mission: mission sweeps).
    rim_shadow_cue: bool = True
    rim_shadow_min_gap_m: Pos = 0.2
    rim_shadow_max_gap_m: Pos = 0.7
    rim_min_height_m: Pos = 0.006
    rim_min_prominence_m: Pos = 0.005
    # ... or whose far end is 1 cm or more below the ground and this far below its near end.
    rim_step_min_m: Pos = 0.025
    rim_min_lines: Annotated[int, Field(ge=1)] = 6
    hidden_crater_depth_m: Annotated[float, Field(gt=0, le=0.5)] = 0.15
    # Rim shadows and hidden bowls count only this close to an ordered sweep's heading.
    hidden_max_bearing_deg: Annotated[float, Field(gt=0, le=180)] = 45.0
    # Returns below the ground this close to a rock's cells are not crater evidence (the rock's
    # flanks can lift the ground fit there); the rules keep craters and rocks further apart.
    crater_rock_clearance_m: Annotated[float, Field(ge=0, le=0.5)] = 0.15
    # Returns below the ground count as crater evidence within this range of the sensor only.
    crater_max_range_m: Pos = 3.5
    # Hidden bowls: a hole of hidden ground (see shadow_min_gap_m) of at most bowl_max_area_m2
    # (a 475 mm crater covers 0.18 m2) whose far edge holds at least bowl_edge_cells cells (and
    # bowl_edge_fraction of that edge) with returns bowl_edge_depth_m or more below the ground
    # is a crater (0 cells: off).
    bowl_edge_depth_m: Pos = 0.012
    bowl_edge_cells: Annotated[int, Field(ge=0)] = 4
    bowl_edge_fraction: Frac = 0.35
    bowl_max_area_m2: Pos = 0.2
    # Far walls: from far_wall_min_range_m to shadow_max_range_m, a connected group of cells
    # holding at least far_wall_min_points returns bowl_edge_depth_m or more below the ground,
    # on average far_wall_min_mean_depth_m below it, is a crater (the top of its far wall, the
    # rest hidden behind the near rim); 0 points: off. Far out the ground noise gives groups of
    # 1-3 such returns, the attitude error broad groups only just below bowl_edge_depth_m; in the
    # dense near field the fit's own errors give more, but there a crater shows its floor.
    # A group wider than far_wall_max_area_m2 is a dip of the ground, not the top of a far wall.
    far_wall_min_points: Annotated[int, Field(ge=0)] = 6
    far_wall_min_range_m: NonNeg = 2.0
    far_wall_min_mean_depth_m: Pos = 0.0145
    far_wall_max_area_m2: Pos = 0.04


class PlanningConfig(Section):
    # Safety margin added to both inflation radii (Forward Grid: half the rover width; Turn Grid:
    # the radius swept turning in place).
    margin_m: NonNeg = 0.05
    # half_diagonal sqrt(L^2 + W^2)/2 covers the corners; half_length max(L, W)/2 is the thesis value.
    turn_radius: Literal["half_diagonal", "half_length"] = "half_diagonal"
    # Cost of one 45 deg heading change, in metres of straight travel (fewest turns wins).
    turn_penalty_m: NonNeg = 2.0
    # Tier 2 (and 3) shrink the safety margin to this fraction; the body radius never shrinks.
    tier2_margin_scale: Frac = 0.5
    # Tier 3 crosses concave cells shallower than rover.wheel_clearance_m at this cost per metre.
    tier3_concave_cost: Annotated[float, Field(ge=1)] = 5.0
    # Crater depths are lower bounds (the floor is rarely in view): tier 3 crosses a concave
    # cell only when depth x this factor is below rover.wheel_clearance_m. In sim missions the
    # depth seen is 1.5-4.3x short of the true one and does not tell deep craters from shallow
    # ones (133 mm seen as 31 mm, 53 mm as 33 mm; at 2.0 a 109 mm crater seen as 43 mm was
    # crossed and a wheel went in): 4.0 keeps every crater the detector reports (seen depth
    # >= perception.crater_min_depth_m, 25 mm) an obstacle.
    tier3_depth_safety_factor: Annotated[float, Field(ge=1)] = 4.0
    # Unknown cells: "traversable" at unknown_cost_factor per metre (the arena is mostly free and
    # every sweep replans), or "blocked" (treated as convex obstacles and inflated).
    unknown_policy: Literal["traversable", "blocked"] = "traversable"
    unknown_cost_factor: Annotated[float, Field(ge=1)] = 3.0
    # Cells outside the grid are walls (the grid covers the arena interior).
    border_blocked: bool = True
    # Where the rover cannot turn in place (outside the Turn Grid) at the start, or must arrive
    # at a goal yaw there, a yaw this close to a 45 deg lattice heading counts as aligned.
    align_tolerance_deg: Annotated[float, Field(ge=0, le=22.5)] = 10.0


class MissionConfig(Section):
    duration_s: Pos = 600.0
    dig_dwell_s: Pos = 30.0
    dump_dwell_s: Pos = 15.0
    return_reserve_s: NonNeg = 15.0
    recalibrate_tilt_sigma_deg: Pos = 0.5
    # Gyro zeroing when the rover is not still (bumped, rocking on its suspension): wait this
    # long and try again, at most this many times, before the mission gives up with the reason.
    zeroing_attempts: Annotated[int, Field(ge=1, le=20)] = 4
    zeroing_retry_s: Annotated[float, Field(ge=0, le=60)] = 2.0
    # Crossing the obstacle area: sweeps this far apart (a sweep covers about 3 m), and a sweep
    # of its own for a leg heading further than the sector from the last sweep's heading.
    sweep_spacing_m: Annotated[float, Field(gt=0.1, le=5.0)] = 1.2
    sweep_sector_deg: Annotated[float, Field(gt=0, le=180)] = 30.0
    max_fix_attempts: Annotated[int, Field(ge=1, le=20)] = 4
    # No path: how often one travel may back up to a place to turn and plan again; how far the
    # rover drives toward the goal for a nearer look and the side step of the candidate points;
    # how far it may back up, in steps of; reverse legs only within the align angle (no spin).
    max_no_path_recoveries: Annotated[int, Field(ge=0, le=50)] = 5
    approach_m: Annotated[float, Field(gt=0, le=5.0)] = 1.0
    approach_step_m: Annotated[float, Field(gt=0, le=2.0)] = 0.4
    max_backup_m: Annotated[float, Field(gt=0, le=5.0)] = 1.2
    backup_step_m: Annotated[float, Field(ge=0.01, le=0.5)] = 0.05
    backup_align_deg: Annotated[float, Field(gt=0, le=90)] = 10.0
    # A fault that does not clear in this time ends the mission; so do this many in a row.
    fault_recovery_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 60.0
    max_recoveries_in_a_row: Annotated[int, Field(ge=1, le=100)] = 8


# ---------------------------------------------------------------------------------------------
# The simulator and its fault injection
# ---------------------------------------------------------------------------------------------


class SimTerrainConfig(Section):
    cell_m: Annotated[float, Field(gt=0, le=0.02)] = 0.01
    undulation_amplitude_m: NonNeg = 0.02
    undulation_wavelength_m: Pos = 1.2
    rocks: Annotated[int, Field(ge=0, le=20)] = 3
    rock_diameter_m: tuple[Pos, Pos] = (0.10, 0.30)
    rock_height_m: tuple[Pos, Pos] = (0.06, 0.20)
    craters: Annotated[int, Field(ge=0, le=20)] = 2
    crater_diameter_m: tuple[Pos, Pos] = (0.25, 0.475)
    crater_depth_m: tuple[Pos, Pos] = (0.05, 0.15)
    # Sinusoids summed for the undulations (random directions, wavelengths 0.7-1.4x the nominal).
    undulation_components: Annotated[int, Field(ge=1, le=64)] = 8
    # Rock profile z = h * (1 - (r/R)^n)^(1/n): n = 2 is a half ellipsoid, larger n is boxier.
    rock_shape_exponent: Annotated[float, Field(ge=1.0, le=8.0)] = 2.0
    # Height of a crater's raised rim as a fraction of its depth (0: no rim).
    crater_rim_fraction: Frac = 0.1
    # Random placement keeps every footprint this far from the side walls and from each other.
    wall_margin_m: NonNeg = 0.25
    obstacle_gap_m: NonNeg = 0.15
    # A layout with no lane this wide (between footprints incl. crater rims, and the walls) from
    # the start zone to the mining zone is drawn again: a field a rover this size cannot cross
    # without driving over an obstacle measures the draw, not the software. 0 keeps every draw.
    min_passage_m: Annotated[float, Field(ge=0, le=3.0)] = 1.0

    @model_validator(mode="after")
    def _ranges_ordered(self) -> SimTerrainConfig:
        for name in ("rock_diameter_m", "rock_height_m", "crater_diameter_m", "crater_depth_m"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name} needs (min, max) with min <= max (got {(lo, hi)})")
        return self


class SimImuConfig(Section):
    gyro_noise_dps: NonNeg = 0.095
    gyro_bias_dps: NonNeg = 0.05  # per-axis sigma of the turn-on bias after zeroing
    gyro_unzeroed_bias_dps: NonNeg = 0.3  # per-axis sigma of the power-on bias before any zeroing
    zero_duration_ms: Pos = 2000.0  # how long the device's zeroGyro takes (1-2 s, hardware.md)
    gyro_bias_walk_dps: NonNeg = 0.0042  # drift class: bias random-walk sigma reached in 1 s
    accel_noise_g: NonNeg = 280e-6
    # The thesis saw an unstable drift the first 2 minutes after zeroing (figure 2.5).
    startup_drift: bool = False
    startup_drift_dps: NonNeg = 0.02
    startup_drift_s: Pos = 120.0


class SimLidarConfig(Section):
    range_noise_m: NonNeg = 0.010
    # Fraction of beams lost to suspended dust; of those, this fraction returns a short spurious
    # range (a dust cloud near the sensor) instead of a measurement-error code.
    dust_dropout: Frac = 0.0
    dust_spurious_fraction: Frac = 0.5
    dust_spurious_max_m: Pos = 1.5
    min_range_m: Pos = 0.1
    max_range_m: Pos = 30.0
    # Intensity (marted.sim.lidar_model): intensity_at_1m * reflectance * cos(incidence) / r^2, r
    # clamped at intensity_near_m, with a relative 1-sigma noise; regolith floor, and structures.
    intensity_at_1m: Pos = 4000.0
    intensity_near_m: Pos = 0.3
    intensity_noise: Annotated[float, Field(ge=0, le=0.5)] = 0.05
    regolith_reflectance: Annotated[float, Field(gt=0, le=1)] = 0.3
    structure_reflectance: Annotated[float, Field(gt=0, le=1)] = 0.6

    @model_validator(mode="after")
    def _range_ordered(self) -> SimLidarConfig:
        if not self.min_range_m < self.dust_spurious_max_m <= self.max_range_m:
            raise ValueError("needs min_range_m < dust_spurious_max_m <= max_range_m")
        return self


class SimDustConfig(Section):
    """Airborne regolith dust raised by digging and dumping (:mod:`marted.sim.dust`); off by default."""

    enabled: bool = False
    density_per_m: Annotated[float, Field(ge=0, le=20)] = 1.5  # extinction at the scoop while digging
    plume_radius_m: Annotated[float, Field(gt=0, le=5)] = 0.4  # 1-sigma size of a fresh puff
    plume_height_m: Annotated[float, Field(ge=0, le=2)] = 0.3  # puff centre above the floor
    diffusivity_m2_s: Annotated[float, Field(ge=0, le=1)] = 0.01
    drift_speed_m_s: Annotated[float, Field(ge=0, le=2)] = 0.05
    settling_s: Annotated[float, Field(gt=0, le=3600)] = 20.0
    emit_interval_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    # Dust echo strength: pi / (2 S) (1 - exp(-2 sigma range_cell_m)) with lidar ratio S and
    # speckle of speckle_cells independent cells; the surface echo is lost below min_transmission.
    lidar_ratio_sr: Annotated[float, Field(ge=10, le=200)] = 50.0
    range_cell_m: Annotated[float, Field(gt=0, le=2)] = 0.3
    speckle_cells: Annotated[int, Field(ge=1, le=1000)] = 16
    min_transmission: Annotated[float, Field(gt=0, lt=1)] = 0.1


class SimDriveConfig(Section):
    deadman_ms: Pos = 250.0
    slip: Frac = 0.03  # fraction of wheel speed lost to skid (random per run)
    slip_jitter: Frac = 0.2  # step-to-step variation of the slip, relative to it
    physics_step_ms: Annotated[float, Field(gt=0, le=20)] = 4.0
    # The motor controllers brake this hard when the deadman trips (commands go stale).
    brake_decel_m_s2: Pos = 3.0
    # Low-pass of the body's linear acceleration (tyres and frame flex smooth terrain steps).
    accel_filter_ms: NonNeg = 40.0


class SimFaultsConfig(Section):
    """Faults injected at given simulated times (negative: never)."""

    imu_detach_at_s: float = -1.0
    imu_reattach_after_s: float = -1.0
    lidar_disconnect_at_s: float = -1.0
    lidar_reconnect_after_s: float = -1.0
    can_silence_at_s: float = -1.0
    can_silence_for_s: float = -1.0
    # IMU samples with NaN in every axis; the device clock leaping ahead (for good); the rover
    # shaken (bumped, rocked) as when somebody leans on it during zeroing.
    imu_nan_at_s: float = -1.0
    imu_nan_for_s: float = -1.0
    imu_time_jump_at_s: float = -1.0
    imu_time_jump_ms: float = 5000.0
    imu_motion_at_s: float = -1.0
    imu_motion_for_s: float = -1.0
    # The LIDAR stream stalls (no scan, no error) or sends frames that fail their checksums.
    lidar_stall_at_s: float = -1.0
    lidar_stall_for_s: float = -1.0
    lidar_garbage_at_s: float = -1.0
    lidar_garbage_for_s: float = -1.0
    # A motor controller repeating its last frames (counters stuck), or the bus off: commands
    # are lost and the driver reports the fault in the odometry.
    can_stuck_at_s: float = -1.0
    can_stuck_for_s: float = -1.0
    can_bus_off_at_s: float = -1.0
    can_bus_off_for_s: float = -1.0


class SimStartConfig(Section):
    """Start pose of the simulated rover; any key left out is drawn from the run's seed.

    As in the RMC rules: a random position in the starting zone, heading one of the four cardinal
    directions (the footprint stays inside the zone with ``margin_m`` to spare).
    """

    x_m: float | None = None
    y_m: float | None = None
    yaw_deg: float | None = None
    margin_m: NonNeg = 0.05


# numpy's generators take non-negative seeds.
Seed = Annotated[int, Field(ge=0, le=2**63 - 1)]


class SimConfig(Section):
    seed: Seed = 0
    start: SimStartConfig = SimStartConfig()
    terrain: SimTerrainConfig = SimTerrainConfig()
    imu: SimImuConfig = SimImuConfig()
    lidar: SimLidarConfig = SimLidarConfig()
    dust: SimDustConfig = SimDustConfig()
    drive: SimDriveConfig = SimDriveConfig()
    faults: SimFaultsConfig = SimFaultsConfig()
    # Walls with a gap (entrance) and boxes the a priori map does not know (pillars). The gap is
    # (wall, start, length): it covers the wall's arena coordinate (x for "right"/"left", y for
    # "start"/"far") from start to start + length; "none" keeps every wall whole.
    entrance_gap: tuple[Literal["left", "right", "start", "far", "none"], NonNeg, NonNeg] = ("none", 0.0, 0.0)
    unmapped_boxes: tuple[Box, ...] = ()


# ---------------------------------------------------------------------------------------------
# Flight recording, live view and the operator link
# ---------------------------------------------------------------------------------------------


class RecordingConfig(Section):
    """MCAP flight recording (:mod:`marted.io.recorder`)."""

    enabled: bool = True
    dir: str = "recordings"  # relative to paths.state_dir
    rotate_mb: Annotated[float, Field(gt=0, le=4096)] = 256.0
    rotate_s: Annotated[float, Field(gt=0)] = 900.0
    # A kill -9 loses at most this much: the open chunk is written out at least this often.
    flush_ms: Annotated[int, Field(ge=10, le=1000)] = 500
    # Topics to record; empty records every channel.
    channels: tuple[str, ...] = ()


class LiveConfig(Section):
    """Optional Foxglove WebSocket live view (:mod:`marted.live`)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8765


class OperatorConfig(Section):
    """The command-center link (:mod:`marted.operator`): UDP, HMAC-SHA256, sessions opened by a rover challenge."""

    enabled: bool = False
    host: str = "0.0.0.0"
    port: Annotated[int, Field(ge=0, le=65535)] = 47800
    key_path: str = "operator.key"  # relative to paths.state_dir; mode 0600
    telemetry_period_ms: Annotated[int, Field(ge=100, le=60000)] = 1000
    # The competition deducts points for bandwidth: every byte the link sends (IP and UDP headers
    # included) counts against this.
    budget_bytes_per_min: Annotated[int, Field(ge=500, le=1_000_000)] = 10000
    # The link counts as lost when no authenticated datagram came for this long after the first
    # (the operator client polls STATUS); what the daemon then does: carry on, pause the
    # mission (RESUME goes on), or stop it for good.
    link_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 10.0
    on_link_lost: Literal["continue", "pause", "stop"] = "continue"


class PathsConfig(Section):
    state_dir: str = "/var/lib/marted"


class LoggingConfig(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "json", "console"] = "auto"


class Config(Section):
    arena: ArenaConfig = ArenaConfig()
    rover: RoverConfig = RoverConfig()
    backends: BackendsConfig = BackendsConfig()
    imu: ImuConfig = ImuConfig()
    gimbal: GimbalConfig = GimbalConfig()
    lidar: LidarConfig = LidarConfig()
    can: CanConfig = CanConfig()
    tasks: TasksConfig = TasksConfig()
    attitude: AttitudeConfig = AttitudeConfig()
    sass: SassConfig = SassConfig()
    localization: LocalizationConfig = LocalizationConfig()
    perception: PerceptionConfig = PerceptionConfig()
    planning: PlanningConfig = PlanningConfig()
    mission: MissionConfig = MissionConfig()
    sim: SimConfig = SimConfig()
    paths: PathsConfig = PathsConfig()
    logging: LoggingConfig = LoggingConfig()
    recording: RecordingConfig = RecordingConfig()
    live: LiveConfig = LiveConfig()
    operator: OperatorConfig = OperatorConfig()

    def with_updates(self, **sections: dict[str, Any]) -> Config:
        """A copy with some keys of some sections replaced, validated like a file."""
        data = self.model_dump(mode="python")
        for name, values in sections.items():
            _merge(data.setdefault(name, {}), values)
        keys = ", ".join(_dotted(sections))
        return parse(data, f"override of {keys}" if keys else "<updates>")


def _dotted(values: dict[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for key, value in values.items():
        name = f"{prefix}{key}"
        out.extend(_dotted(value, name + ".") if isinstance(value, dict) and value else [name])
    return out


def _merge(into: dict[str, Any], values: dict[str, Any]) -> None:
    for key, value in values.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _format_errors(err: ValidationError) -> list[str]:
    problems = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            problems.append(f"{where}: unknown key")
            continue
        got = e.get("input")
        shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
        problems.append(f"{where}: {e['msg']}{shown}")
    return problems


def _check_finite(data: Any, where: str, problems: list[str]) -> None:
    if isinstance(data, dict):
        for k, v in data.items():
            _check_finite(v, f"{where}.{k}" if where else str(k), problems)
    elif isinstance(data, list | tuple):
        for i, v in enumerate(data):
            _check_finite(v, f"{where}.{i}", problems)
    elif isinstance(data, float) and not math.isfinite(data):
        problems.append(f"{where}: must be a finite number (got {data!r})")


def parse(data: dict[str, Any], source: str) -> Config:
    """Validate a parsed TOML document; raise :class:`ConfigError` with every problem."""
    problems: list[str] = []
    _check_finite(data, "", problems)
    try:
        config = Config.model_validate(data)
    except ValidationError as err:
        problems.extend(_format_errors(err))
    if problems:
        raise ConfigError(source, problems)
    return config


MAX_CONFIG_BYTES = 1 << 20


def load(path: str | Path) -> Config:
    """Load and validate a TOML config file (UTF-8, a regular file of at most 1 MiB)."""
    p = Path(path)
    try:
        if not p.is_file():
            raise ConfigError(str(p), [f"cannot read file: {'not a regular file' if p.exists() else 'no such file'}"])
        with p.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(str(p), [f"cannot read file: {err.strerror or err}"]) from err
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(str(p), [f"larger than {MAX_CONFIG_BYTES} bytes (not a config file?)"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ConfigError(str(p), [f"not UTF-8 text (byte 0x{raw[err.start]:02x} on line {line}; "
                                   "save the file as UTF-8)"]) from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(p), [f"not valid TOML: {err}"]) from err
    except RecursionError as err:
        raise ConfigError(str(p), ["not valid TOML: nested too deeply"]) from err
    return parse(data, str(p))


def state_path(config: Config, relative: str) -> Path:
    """A path under the state directory (absolute paths pass through)."""
    p = Path(relative)
    return p if p.is_absolute() else Path(config.paths.state_dir) / p
