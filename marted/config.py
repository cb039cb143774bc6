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


class ArenaConfig(Section):
    length_m: Pos = 7.38
    width_m: Pos = 3.78
    wall_height_m: Pos = 0.46
    wall_thickness_m: Pos = 0.05
    start_zone_end_m: Pos = 1.50
    obstacle_zone_end_m: Pos = 4.44
    # The collection bin stands outside the arena against the starting-end wall (UNCONFIRMED
    # size/position, hardware.md section 1): centred on the wall, 1.65 m x 0.48 m.
    bin: Box = Box(x_min_m=-0.53, x_max_m=-0.05, y_min_m=1.065, y_max_m=2.715, height_m=0.6)

    @model_validator(mode="after")
    def _zones(self) -> ArenaConfig:
        if not self.start_zone_end_m < self.obstacle_zone_end_m < self.length_m:
            raise ValueError("zones need start_zone_end_m < obstacle_zone_end_m < length_m")
        return self


class RoverConfig(Section):
    length_m: Pos = 1.10
    width_m: Pos = 0.70
    track_m: Pos = 0.60  # distance between left and right wheel contact lines
    wheelbase_m: Pos = 0.80  # front to rear axle
    wheel_clearance_m: Pos = 0.10  # ground to belly; deeper craters and taller rocks collide
    # LIDAR gimbal base in the body frame (body origin on the ground, midway between wheels).
    lidar_forward_m: float = 0.40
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


class LidarConfig(Section):
    host: str = "192.168.0.10"
    port: Annotated[int, Field(ge=1, le=65535)] = 10940
    first_step: Annotated[int, Field(ge=0, le=1080)] = 0
    last_step: Annotated[int, Field(ge=0, le=1080)] = 1080
    connect_timeout_ms: Annotated[int, Field(ge=10)] = 2000
    silence_timeout_ms: Annotated[int, Field(ge=10)] = 500
    reconnect_initial_ms: Annotated[int, Field(ge=1)] = 100
    reconnect_max_ms: Annotated[int, Field(ge=1)] = 5000

    @model_validator(mode="after")
    def _steps(self) -> LidarConfig:
        if self.last_step < self.first_step:
            raise ValueError("last_step must not be below first_step")
        return self


class CanConfig(Section):
    interface: str = "socketcan"  # socketcan | slcan | virtual | udp_multicast
    channel: str = "can0"
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 500_000
    dbc_path: str = "configs/marted_drive.dbc"
    node_id: Annotated[int, Field(ge=0, le=15)] = 1


# ---------------------------------------------------------------------------------------------
# Tasks and algorithms
# ---------------------------------------------------------------------------------------------


class TasksConfig(Section):
    attitude_period_ms: Pos = 16.0
    gimbal_period_ms: Pos = 100.0
    drive_period_ms: Pos = 50.0
    localization_period_ms: Pos = 500.0
    watchdog_period_ms: Pos = 250.0
    # A task whose step takes longer than its budget counts an overrun.
    attitude_budget_ms: Pos = 2.0
    gimbal_budget_ms: Pos = 5.0
    drive_budget_ms: Pos = 5.0


class AttitudeConfig(Section):
    mode: Literal["fused", "thesis"] = "fused"
    zeroing_window_s: Pos = 3.0
    # Stillness test during zeroing (and for bias tracking in fused mode).
    still_gyro_dps: Pos = 0.6
    still_accel_g: Pos = 0.01
    dt_min_ms: Pos = 1.0
    dt_max_ms: Pos = 100.0
    calibration_path: str = "calibration.json"  # relative to paths.state_dir


class SassConfig(Section):
    roll_offset_deg: float = 0.0
    pitch_offset_deg: float = 0.0
    sweep_min_pitch_deg: float = -25.0
    sweep_max_pitch_deg: float = 5.0
    sweep_scans: Annotated[int, Field(ge=2, le=1000)] = 90


class LocalizationConfig(Section):
    split_threshold_m: Pos = 0.03
    min_segment_points: Annotated[int, Field(ge=2)] = 12
    max_range_m: Pos = 12.0


class PerceptionConfig(Section):
    method: Literal["default", "thesis"] = "default"
    voxel_m: Pos = 0.05
    tile_m: Pos = 1.0
    cluster_distance_m: Pos = 0.10
    min_cluster_points: Annotated[int, Field(ge=1)] = 4
    obstacle_height_m: Pos = 0.075
    grid_resolution_m: Pos = 0.05
    seed: int = 0


class PlanningConfig(Section):
    margin_m: NonNeg = 0.05
    turn_radius: Literal["half_diagonal", "half_length"] = "half_diagonal"
    turn_penalty_m: NonNeg = 2.0
    tier2_margin_scale: Frac = 0.5
    tier3_concave_cost: NonNeg = 5.0


class MissionConfig(Section):
    duration_s: Pos = 600.0
    dig_dwell_s: Pos = 30.0
    dump_dwell_s: Pos = 15.0
    return_reserve_s: NonNeg = 60.0
    recalibrate_tilt_sigma_deg: Pos = 0.5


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


class SimImuConfig(Section):
    gyro_noise_dps: NonNeg = 0.095
    gyro_bias_dps: NonNeg = 0.05  # per-axis sigma of the turn-on bias after zeroing
    gyro_bias_walk_dps: NonNeg = 0.0042  # drift class: bias random-walk sigma reached in 1 s
    accel_noise_g: NonNeg = 280e-6
    # The thesis saw an unstable drift the first 2 minutes after zeroing (figure 2.5).
    startup_drift: bool = False
    startup_drift_dps: NonNeg = 0.02
    startup_drift_s: Pos = 120.0


class SimLidarConfig(Section):
    range_noise_m: NonNeg = 0.010
    dust_dropout: Frac = 0.0
    min_range_m: Pos = 0.1
    max_range_m: Pos = 30.0


class SimDriveConfig(Section):
    deadman_ms: Pos = 250.0
    slip: Frac = 0.03  # fraction of wheel speed lost to skid (random per run)
    physics_step_ms: Pos = 4.0


class SimFaultsConfig(Section):
    """Faults injected at given simulated times (negative: never)."""

    imu_detach_at_s: float = -1.0
    imu_reattach_after_s: float = -1.0
    lidar_disconnect_at_s: float = -1.0
    lidar_reconnect_after_s: float = -1.0
    can_silence_at_s: float = -1.0
    can_silence_for_s: float = -1.0


class SimConfig(Section):
    seed: int = 0
    terrain: SimTerrainConfig = SimTerrainConfig()
    imu: SimImuConfig = SimImuConfig()
    lidar: SimLidarConfig = SimLidarConfig()
    drive: SimDriveConfig = SimDriveConfig()
    faults: SimFaultsConfig = SimFaultsConfig()
    # Walls with a gap (entrance) and boxes the a priori map does not know (pillars).
    entrance_gap: tuple[Literal["left", "right", "start", "far", "none"], NonNeg, NonNeg] = ("none", 0.0, 0.0)
    unmapped_boxes: tuple[Box, ...] = ()


class PathsConfig(Section):
    state_dir: str = "/var/lib/marted"
    log_dir: str = "/var/log/marted"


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

    def with_updates(self, **sections: dict[str, Any]) -> Config:
        """A copy with some keys of some sections replaced, validated like a file."""
        data = self.model_dump(mode="python")
        for name, values in sections.items():
            _merge(data.setdefault(name, {}), values)
        return parse(data, "<updates>")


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


def load(path: str | Path) -> Config:
    """Load and validate a TOML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(str(p), [f"cannot read file: {err.strerror or err}"]) from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(p), [f"not valid TOML: {err}"]) from err
    return parse(data, str(p))


def state_path(config: Config, relative: str) -> Path:
    """A path under the state directory (absolute paths pass through)."""
    p = Path(relative)
    return p if p.is_absolute() else Path(config.paths.state_dir) / p
