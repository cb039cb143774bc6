"""The daemon's periodic task steps: they only move data between the devices and the estimator.

Each step reads one device, gives what it read to :class:`~marted.estimator.Estimator`, publishes
it on the bus and turns a device error into a named fault (the drive step then sends zero).
Attitude runs at the IMU's own pace (16 ms), the gimbal stabilization every 100 ms (thesis
2.3), the drive every 50 ms, the watchdog every 250 ms; the LIDAR step streams scans to the
mission when it asks for them and otherwise checks the link now and then.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import structlog

from marted import topics
from marted.attitude import ahrs, sass
from marted.bus import Bus
from marted.clock import Clock, within
from marted.config import Config
from marted.control import ARC_SPIN_ABOVE_RAD, SPIN_ABOVE_RAD, FollowCommand, FollowParams, follow_step
from marted.errors import DeviceError
from marted.estimator import Estimator
from marted.faults import FaultBoard
from marted.gimbal_history import GimbalHistory
from marted.hal import Devices
from marted.messages import DriveCommand, ImuSample, LidarScan
from marted.metrics import Metrics
from marted.sdnotify import Notifier

log = structlog.get_logger(__name__)

# A scan stamped this much before take_scans asked still counts (a boundary a few ulps early).
SCAN_SINCE_TOLERANCE_S = 1e-6


@dataclass
class Leg:
    """What the drive step follows: a line to a goal, then an optional final yaw."""

    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    final_yaw_rad: float | None = None
    turning: bool = True
    reverse: bool = False
    # Flown through its end as an arc (marted.control.corner): the speed there and the
    # distance before the end it hands over at; entered moving from such an arc.
    exit_speed_m_s: float = 0.0
    handover_m: float = 0.0
    entered_moving: bool = False
    done: asyncio.Event = field(default_factory=asyncio.Event)
    last: FollowCommand | None = None


class DeviceSteps:
    """The task bodies and the little state they keep between runs."""

    def __init__(self, config: Config, devices: Devices, clock: Clock, core: Estimator, bus: Bus,
                 board: FaultBoard, metrics: Metrics, notifier: Notifier) -> None:
        self.config, self.devices, self.clock, self.core = config, devices, clock, core
        self.bus, self.board, self.metrics, self.notifier = bus, board, metrics, notifier
        self.sass = sass.GimbalRateLimiter(sass.SassParams.from_config(config.gimbal, config.sass))
        self.gimbal_history = GimbalHistory()
        t = config.tasks
        self.follow_params = FollowParams.from_config(config.rover)
        self.lidar_check_s = t.lidar_check_ms / 1000.0
        self.lidar_stall_s = t.lidar_stall_ms / 1000.0
        self.odometry_stale_s = t.odometry_stale_ms / 1000.0
        self.leg: Leg | None = None
        self.last_command = DriveCommand(0.0, 0.0, 0.0)
        self.last_imu_t_s = -math.inf
        self.last_valid_imu_t_s = -math.inf  # NaN or impossible samples keep the IMU faulted
        self.last_odom_t_s = -math.inf
        self.imu_tap: list[ImuSample] | None = None  # zeroing collects the samples read meanwhile
        self.scan_wanted = 0
        self.scans_since_s = -math.inf  # take_scans wants scans measured from then on
        self.scan_queue: asyncio.Queue[LidarScan] = asyncio.Queue()
        self.scan_request = asyncio.Event()
        self.healthy: Callable[[float], bool] = lambda now_s: True
        # Whether the watchdog may ping: the service clears it when the mission task died.
        self.mission_alive: Callable[[], bool] = lambda: True

    def end_leg(self) -> None:
        leg, self.leg = self.leg, None
        if leg is not None:
            leg.done.set()
        self.board.interrupted.set()

    def fault(self, name: str, reason: str) -> None:
        self.board.set(name, reason)
        if self.leg is not None:
            self.leg.done.set()

    def clear(self, name: str) -> None:
        if name in self.board.faults:
            self.board.clear(name)

    # ------------------------------------------------------------------ attitude (16 ms)
    async def attitude(self) -> None:
        try:
            sample = await self.devices.imu.read()
        except DeviceError as err:
            self.fault("imu", str(err))
            await asyncio.sleep(0.1)
            return
        self.last_imu_t_s = sample.t_s
        if not ahrs.check_sample(sample):
            self.last_valid_imu_t_s = sample.t_s
            self.clear("imu")
        self.metrics.imu_samples += 1
        self.bus.publish(topics.IMU, sample)
        if self.imu_tap is not None:
            self.imu_tap.append(sample)
        att = self.core.on_imu(sample)
        self.metrics.imu_rejected = self.core.imu_rejected
        if att is None:
            return
        self.bus.publish(topics.ATTITUDE, att)
        self.metrics.attitude_lateness_ms.append(1000.0 * (self.clock.now_s() - sample.t_s))

    # ------------------------------------------------------------------ gimbal (100 ms, thesis 2.3)
    async def gimbal(self) -> None:
        att, rate = self.core.attitude, self.core.body_rate_rad_s
        if att is None or rate is None:
            return
        cmd = self.sass.update(self.clock.now_s(), att.roll_rad, att.pitch_rad, rate)
        self.metrics.residual_tilt_rad.append(cmd.residual_tilt_rad)
        try:
            await self.devices.gimbal.set_target(cmd.roll_rad, cmd.pitch_rad)
        except DeviceError as err:
            self.fault("gimbal", str(err))
            return
        g = self.devices.gimbal.state()
        self.gimbal_history.record(g)  # where the slew model turns: a corner for scan stamps
        self.clear("gimbal")
        self.bus.publish(topics.GIMBAL, g)
        r = self.config.rover
        self.bus.publish(topics.TRANSFORM, topics.TransformEvent(
            g.t_s, "base_link", "lidar", (r.lidar_forward_m, 0.0, r.lidar_height_m), (g.roll_rad, g.pitch_rad, 0.0)))

    # ------------------------------------------------------------------ LIDAR
    async def _read_scan(self) -> LidarScan | None:
        try:
            scan = await within(self.devices.lidar.scan(), self.lidar_stall_s)
        except DeviceError as err:
            self.fault("lidar", str(err))
            await asyncio.sleep(0.1)
            return None
        except TimeoutError:  # the stream stalled: a fault, whatever the driver says
            self.fault("lidar", f"no scan for {self.lidar_stall_s:.1f} s")
            return None
        self.clear("lidar")
        return scan

    async def lidar(self) -> None:
        if self.scan_wanted <= 0:
            self.scan_request.clear()
            with contextlib.suppress(TimeoutError):
                await within(self.scan_request.wait(), self.lidar_check_s)
                return
            # Nobody needs scans: take one anyway now and then, so a lost (or stalled) sensor is a
            # fault before the mission needs it, and a recovered one clears it.
            await self._read_scan()
            return
        scan = await self._read_scan()
        if scan is None or scan.t_s < self.scans_since_s - SCAN_SINCE_TOLERANCE_S:
            return  # measured before it was asked for (a driver's queue holds the latest few)
        if not scan.gimbal_known:
            # A sensor that knows nothing of the gimbal: stamp the scan with the servo angles at
            # the scan's own time, not at its (later) read.
            self.gimbal_history.record(self.devices.gimbal.state())
            roll_rad, pitch_rad = self.gimbal_history.at(scan.t_s)
            scan = replace(scan, gimbal_roll_rad=roll_rad, gimbal_pitch_rad=pitch_rad, gimbal_known=True)
        scan = self.core.surface_scan(scan)  # the echo of each step that belongs to a surface
        self.bus.publish(topics.SCAN, scan)  # what the estimator takes (replay redoes it from this)
        self.scan_wanted -= 1
        self.scan_queue.put_nowait(scan)

    # ------------------------------------------------------------------ drive (50 ms)
    async def drive(self) -> None:
        now = self.clock.now_s()
        odom = self.devices.drive.odometry()
        if odom.t_s > self.last_odom_t_s:
            self.last_odom_t_s = odom.t_s
            if self.core.on_odometry(odom):
                self.bus.publish(topics.ODOMETRY, odom)
        pose = self.core.record_pose(now)
        if pose is not None:
            self.bus.publish(topics.POSE, pose)
            att = self.core.attitude
            roll, pitch = (att.roll_rad, att.pitch_rad) if att is not None else (0.0, 0.0)
            self.bus.publish(topics.TRANSFORM, topics.TransformEvent(
                now, "arena", "base_link", (pose.x_m, pose.y_m, 0.0), (roll, pitch, pose.yaw_rad)))
        left = right = 0.0
        leg = self.leg
        if leg is not None and pose is not None and not self.board.blocked and not leg.done.is_set():
            cmd = follow_step(pose.x_m, pose.y_m, pose.yaw_rad, leg.start_xy, leg.goal_xy, self.follow_params,
                              leg.turning, leg.final_yaw_rad, leg.reverse, leg.exit_speed_m_s, leg.handover_m,
                              ARC_SPIN_ABOVE_RAD if leg.entered_moving else SPIN_ABOVE_RAD)
            leg.last = cmd
            if cmd.mode == "drive":
                leg.turning = False
            if cmd.mode == "arrived":
                leg.done.set()
            # Arrived at an arc's handover the rover keeps its speed until the next leg's step.
            left, right = cmd.left_m_s, cmd.right_m_s
        command = DriveCommand(now, left, right)
        self.last_command = command
        try:
            await self.devices.drive.send(command)
        except DeviceError as err:
            self.fault("drive", str(err))
            return
        self.bus.publish(topics.DRIVE, command)

    # ------------------------------------------------------------------ watchdog (250 ms)
    async def watchdog(self) -> None:
        now = self.clock.now_s()
        stale_s = self.config.imu.stale_after_ms / 1000.0
        faults = self.board.faults
        if self.last_imu_t_s > -math.inf and now - self.last_imu_t_s > stale_s and "imu" not in faults:
            self.fault("imu", f"no IMU sample for {1000 * (now - self.last_imu_t_s):.0f} ms")
        elif self.last_imu_t_s > -math.inf and now - self.last_valid_imu_t_s > stale_s and "imu" not in faults:
            self.fault("imu", f"no valid IMU sample for {1000 * (now - self.last_valid_imu_t_s):.0f} ms")
        odom = self.core.odometry
        problems = list(odom.faults) if odom is not None else []
        if self.last_odom_t_s > -math.inf and now - self.last_odom_t_s > self.odometry_stale_s:
            problems.append(f"no odometry for {1000 * (now - self.last_odom_t_s):.0f} ms")
        if problems:
            self.fault("drive", ", ".join(problems))
        else:
            self.clear("drive")
        if self.healthy(now) and "imu" not in self.board.faults and self.mission_alive():
            self.notifier.watchdog()

    # ------------------------------------------------------------------ telemetry
    async def telemetry(self) -> None:
        """The attitude at the telemetry period (raw IMU samples all go out on their own topic)."""
        self.bus.publish(topics.TELEMETRY, topics.TelemetryEvent(self.clock.now_s(), self.core.attitude))
