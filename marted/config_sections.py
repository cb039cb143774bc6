"""Config sections of the world, the devices and the links: the arena, the rover, each device's
backend and settings, the flight recording, the live view and the operator link.

Every key carries its unit; unknown keys are errors; ranges are checked on load
(:mod:`marted.config`). Shared by the algorithm and simulator sections.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Frac = Annotated[float, Field(ge=0, le=1)]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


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


