"""Config sections of the simulator and its fault injection (``[sim]``, as ArduPilot keeps its
``SIM_*`` parameters beside the rest): terrain, device models, dust, faults and the start pose."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from marted.config_sections import Box, Frac, NonNeg, Pos, Section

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
    # A scan takes time: each step is cast from the sensor pose at its own time (step 0 at the
    # stamp, 25 ms a turn) and the scan is delivered once its last step is measured. Off: the
    # whole scan from the pose at its stamp, delivered at the stamp.
    scan_motion: bool = True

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


