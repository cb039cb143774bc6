"""Config sections of the tasks and the algorithms: task periods and budgets, attitude, gimbal
stabilization, localization, perception, planning and the mission (one section each)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from marted.config_sections import Frac, NonNeg, Pos, Section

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
    # Fixes from scans taken on the move are deskewed with the body's motion over the scan
    # (marted.localization.deskew); false only to measure what that buys.
    deskew: bool = True
    reset_after_rejections: Annotated[int, Field(ge=1)] = 3

    @model_validator(mode="after")
    def _consistent(self) -> LocalizationConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("needs min_range_m < max_range_m")
        if self.coarse_tolerance_m < self.inlier_tolerance_m:
            raise ValueError("needs coarse_tolerance_m >= inlier_tolerance_m")
        return self


class PerceptionConfig(Section):
    # Read by `marted detect --method` only; the daemon always runs the default detector.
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
    # Ground the map knows: seen by a sweep from at most this far. A route over known ground
    # is driven without sweeping again (later cycles cross the mapped obstacle field at once).
    known_view_m: Annotated[float, Field(gt=0, le=5.0)] = 2.0
    # Fixes on the move: one every this often while a leg is driven; a leg then ends without a
    # stop to relocalize when the last accepted fix is at most fix_max_age_s old.
    moving_fix_interval_s: Annotated[float, Field(gt=0, le=10.0)] = 0.5
    fix_max_age_s: Annotated[float, Field(ge=0, le=60.0)] = 1.5
    # A waypoint where the path turns by at most 45 deg is flown as an arc at the turn-rate
    # limit, passing at most this far inside it (0: always stop and turn in place).
    arc_max_deviation_m: Annotated[float, Field(ge=0, le=0.5)] = 0.05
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


