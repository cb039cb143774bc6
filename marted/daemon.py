"""The daemon: one asyncio process, one task table, the rover's live state.

:class:`Daemon` owns the estimates (attitude, pose, map) and the periodic tasks that keep them
(see :meth:`Daemon.task_table`); the mission (:mod:`marted.mission`) drives it through a few
primitives (zero the gyro, localize, sweep, plan, follow a path). Heavy work (localization,
detection, planning) runs in an executor so it never delays the 16 ms attitude task; in the
simulator it holds virtual time while it runs, so results do not depend on the host's speed.

Safety: the drive task sends zero whenever any fault is active, the operator paused or
e-stopped, or the mission's target is stale; the wheels' own deadman stops them if the daemon
itself stops sending.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np
import structlog

from marted.arena import ArenaMap
from marted.attitude import ahrs, sass, zeroing
from marted.clock import Clock, hold_time, within
from marted.config import Config, state_path
from marted.control import FollowCommand, FollowParams, follow_step
from marted.errors import DeviceError
from marted.gimbal_history import GimbalHistory
from marted.hal import Devices
from marted.localization.matching import Fix, Localizer
from marted.localization.tracker import PoseTracker, body_from_sensor
from marted.messages import (
    Attitude,
    DriveCommand,
    LidarScan,
    OccupancyGrid,
    PointCloud,
    Pose2D,
    Waypoint,
    WheelOdometry,
)
from marted.perception.detect import detect_sweep
from marted.perception.echo import EchoFilter
from marted.perception.grid import MapFusion, arena_grid
from marted.perception.result import Detection, PerceptionError, arena_region
from marted.perception.sweep import assemble_sweep, ground_range_pitches, pose_interpolator
from marted.planning.footprint import rotation_clear
from marted.planning.planner import PlanningError, PlanResult
from marted.planning.replan import Replanner
from marted.planning.tiers import TierMaps, build_tier_maps
from marted.sdnotify import Notifier
from marted.tasks import TaskRunner, TaskSpec

log = structlog.get_logger(__name__)

# A scan stamped this much before take_scans asked still counts (a boundary a few ulps early).
_SCAN_SINCE_TOLERANCE_S = 1e-6
# Scans a sweep takes at its last gimbal offset, while the servos catch up (see Daemon.sweep).
SWEEP_TAIL_SCANS = 4
# Niceness of the worker that runs localization, detection and planning (see Daemon.offload).
WORK_NICE = 5


def _lower_priority() -> None:
    """Lower this thread's CPU priority (Linux: niceness is per thread). Raising niceness
    needs no privilege; where the platform has no per-thread niceness nothing changes."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WORK_NICE)
    except (AttributeError, OSError) as err:
        log.info("work_priority_unchanged", error=str(err))

T = TypeVar("T")
_LIDAR_CHECK_S = 1.0  # idle LIDAR link check period
_LIDAR_STALL_S = 2.0  # a scan that takes longer: the stream stalled (a fault, whatever the driver says)
_ODOMETRY_STALE_S = 0.3  # odometry older than this while the daemon drives: a drive fault
# Waits closer than this to their end are done (float sums of virtual time never meet exactly).
_TIME_EPS_S = 1e-6
_HISTORY = 2000  # poses and attitudes kept for sweep assembly (>= 10 s at 62.5 Hz)


class MissionFault(Exception):
    """Raised inside mission primitives when a fault or an operator stop interrupts them."""

    def __init__(self, reasons: dict[str, str]) -> None:
        self.reasons = dict(reasons)
        super().__init__("; ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "stopped")

    def __reduce__(self) -> tuple[type[MissionFault], tuple[dict[str, str]]]:
        # Pickle rebuilds an exception from its args (the message); this one is built from reasons.
        return (type(self), (self.reasons,))


@dataclass
class Leg:
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    final_yaw_rad: float | None = None
    turning: bool = True
    reverse: bool = False
    done: asyncio.Event = field(default_factory=asyncio.Event)
    last: FollowCommand | None = None


@dataclass
class Metrics:
    """Figures the summary and the tests read."""

    fixes: int = 0
    fixes_rejected: int = 0
    fix_errors_m: list[float] = field(default_factory=list)  # sim only: fix vs ground truth
    track_errors_m: list[float] = field(default_factory=list)  # sim only: estimate vs truth at fixes
    residual_tilt_rad: deque[float] = field(default_factory=lambda: deque(maxlen=200_000))
    imu_samples: int = 0
    imu_rejected: int = 0
    # How long after its device time each IMU sample was integrated (ms): the 16 ms loop's lateness.
    attitude_lateness_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    sweeps: int = 0
    plans: int = 0
    replans: int = 0
    planned_paths: list[list[tuple[float, float]]] = field(default_factory=list)
    driven_xy: list[tuple[float, float]] = field(default_factory=list)
    faults_seen: list[tuple[float, str, str]] = field(default_factory=list)


class Daemon:
    def __init__(self, config: Config, devices: Devices, clock: Clock, *, notifier: Notifier | None = None,
                 recorder: Any = None) -> None:
        self.config = config
        self.devices = devices
        self.clock = clock
        self.notifier = notifier or Notifier({})
        self.recorder = recorder
        self.arena = ArenaMap.from_config(config.arena)
        # Attitude.
        self.ahrs_params = ahrs.AhrsParams.from_config(config.attitude, config.imu.data_interval_ms)
        self.ahrs_state: ahrs.AhrsState | None = None
        self.attitude: Attitude | None = None
        self.attitudes: deque[Attitude] = deque(maxlen=_HISTORY)
        self.last_imu_t_s = -math.inf
        self.last_valid_imu_t_s = -math.inf  # NaN or impossible samples keep the IMU faulted
        self._zeroing: list[Any] | None = None
        self.calibration: zeroing.Calibration | None = None
        # Gimbal.
        self.sass = sass.GimbalRateLimiter(sass.SassParams.from_config(config))
        self.offsets_changed_s = -math.inf  # when a sweep last moved the scan plane off level
        # Pose.
        self.localizer = Localizer(config)
        self.tracker = PoseTracker(config)
        self.poses: deque[Pose2D] = deque(maxlen=_HISTORY)
        self._last_odom_t_s = -math.inf
        self.odometry: WheelOdometry | None = None
        # Map and plans.
        self.base_grid = arena_grid(self.arena, config.perception.grid_resolution_m, config.arena.wall_thickness_m)
        self.grid: OccupancyGrid = self.base_grid
        self.fusion = MapFusion(self.base_grid)
        self.detections: list[Detection] = []
        self.replanner = Replanner(config.rover, config.planning)
        # Tier-1 maps of the current grid for turn and reverse checks (key: unknown blocked).
        self._turn_maps: dict[bool, tuple[OccupancyGrid, TierMaps]] = {}
        self._executor: ThreadPoolExecutor | None = None
        # Drive.
        r = config.rover
        self.follow_params = FollowParams(r.max_speed_m_s, r.max_accel_m_s2, math.radians(r.max_turn_rate_dps),
                                          r.track_m)
        self.leg: Leg | None = None
        self.faults: dict[str, str] = {}
        self.paused = False
        self.estopped = False
        self.abort_requested = False
        self.last_command = DriveCommand(0.0, 0.0, 0.0)
        # LIDAR acquisition.
        self._scan_wanted = 0
        self._scans_since_s = -math.inf  # take_scans wants scans measured from then on
        self._scan_queue: asyncio.Queue[LidarScan] = asyncio.Queue()
        self._scan_request = asyncio.Event()
        self.echo_filter = EchoFilter(config.lidar)  # surface echoes through dust (lidar.echo)
        self._gimbal_history = GimbalHistory()
        self.metrics = Metrics()
        self.state_name = "idle"
        self.runner = TaskRunner(clock, self.task_table(),
                                 on_failure=lambda name, error: self.set_fault(f"task_{name}", f"task died: {error}"))
        self._fault_listeners: list[Callable[[], None]] = []
        # Set whenever the mission's current step must end now (fault, pause, e-stop, abort):
        # waits wake on it instead of finishing their sleep.
        self.interrupted = asyncio.Event()
        self._stop_sends: set[asyncio.Task[None]] = set()
        # Whether the watchdog may ping: the service clears it when the mission task died.
        self.mission_alive: Callable[[], bool] = lambda: True

    # ------------------------------------------------------------------ the task table
    def task_table(self) -> list[TaskSpec]:
        t = self.config.tasks
        return [
            TaskSpec("attitude", 0.0, t.attitude_budget_ms, self._attitude_step),
            TaskSpec("gimbal", t.gimbal_period_ms, t.gimbal_budget_ms, self._gimbal_step),
            TaskSpec("lidar", 0.0, 30.0, self._lidar_step),
            TaskSpec("drive", t.drive_period_ms, t.drive_budget_ms, self._drive_step),
            TaskSpec("watchdog", t.watchdog_period_ms, 5.0, self._watchdog_step),
            *([TaskSpec("recorder", float(self.config.recording.flush_ms), 20.0, self._recorder_step)]
              if self.recorder is not None else []),
        ]

    async def start(self) -> None:
        d = self.devices
        for name, dev in (("imu", d.imu), ("gimbal", d.gimbal), ("lidar", d.lidar), ("drive", d.drive)):
            await dev.start()
            log.info("device_started", device=name, backend=type(dev).__name__)
        self.runner.start()

    async def stop(self) -> None:
        """Stop the wheels, park the gimbal, stop every task and device (SIGTERM path)."""
        self.leg = None
        try:
            await self.devices.drive.send(DriveCommand(self.clock.now_s(), 0.0, 0.0))
        except DeviceError as err:
            log.warning("stop_drive_failed", error=str(err))
        await self.runner.stop()
        try:
            await self.devices.gimbal.park()
        except DeviceError as err:
            log.warning("park_failed", error=str(err))
        for dev in (self.devices.lidar, self.devices.imu, self.devices.gimbal, self.devices.drive):
            try:
                await dev.stop()
            except DeviceError as err:
                log.warning("device_stop_failed", device=type(dev).__name__, error=str(err))
        if self._executor is not None:
            executor, self._executor = self._executor, None
            # Let a computation in flight finish (its caller is gone), without blocking the loop.
            await asyncio.get_running_loop().run_in_executor(None, executor.shutdown)

    # ------------------------------------------------------------------ faults
    def set_fault(self, name: str, reason: str) -> None:
        if self.faults.get(name) != reason:
            new = name not in self.faults
            self.faults[name] = reason
            if new:
                self.metrics.faults_seen.append((self.clock.now_s(), name, reason))
                log.warning("fault", fault=name, reason=reason)
                self._record_state(f"fault {name}: {reason}")
        if self.leg is not None:
            self.leg.done.set()
        self.interrupted.set()

    def clear_fault(self, name: str) -> None:
        if name in self.faults:
            reason = self.faults.pop(name)
            log.info("fault_cleared", fault=name, was=reason)
            self._record_state(f"fault {name} cleared")

    def check(self) -> None:
        """Raise :class:`MissionFault` if the mission must not go on now."""
        reasons = dict(self.faults)
        if self.estopped:
            reasons["estop"] = "emergency stop"
        if self.paused:
            reasons["paused"] = "paused by operator"
        if reasons:
            raise MissionFault(reasons)

    def estop(self) -> None:
        """Emergency stop: works in every state; the drive goes to zero at once and the mission's
        current step (a leg, a turn, a wait) ends now, not when it would have."""
        self.estopped = True
        log.warning("estop")
        self._end_leg()
        self.last_command = DriveCommand(self.clock.now_s(), 0.0, 0.0)
        task = asyncio.get_running_loop().create_task(self._send_stop(self.last_command))
        self._stop_sends.add(task)
        task.add_done_callback(self._stop_sends.discard)

    def pause(self) -> None:
        """Operator pause: the wheels stop and the current step ends (the mission waits in
        ``safe_stop`` until :meth:`resume`, then plans afresh from where the rover is)."""
        self.paused = True
        self._end_leg()

    def resume(self) -> None:
        self.paused = False

    def request_abort(self) -> None:
        """Operator abort: the current step ends and the mission ends with the reason."""
        self.abort_requested = True
        self.pause()

    def halt(self) -> None:
        """End the current leg: the drive task sends zero from its next period on."""
        self._end_leg()

    def _end_leg(self) -> None:
        leg, self.leg = self.leg, None
        if leg is not None:
            leg.done.set()
        self.interrupted.set()

    async def _send_stop(self, command: DriveCommand) -> None:
        try:
            await self.devices.drive.send(command)
        except DeviceError as err:
            # The drive task keeps sending zero; the controllers' deadman stops the wheels anyway.
            log.warning("estop_send_failed", error=str(err))

    # ------------------------------------------------------------------ periodic steps
    async def _attitude_step(self) -> None:
        try:
            sample = await self.devices.imu.read()
        except DeviceError as err:
            self.set_fault("imu", str(err))
            await asyncio.sleep(0.1)
            return
        self.last_imu_t_s = sample.t_s
        if not ahrs.check_sample(sample):
            self.last_valid_imu_t_s = sample.t_s
            if "imu" in self.faults:
                self.clear_fault("imu")
        self.metrics.imu_samples += 1
        if self.recorder is not None:
            self.recorder.imu(sample)
        if self._zeroing is not None:
            self._zeroing.append(sample)
        state = self.ahrs_state
        if state is None:
            return
        odo = self.odometry
        # Forward speed from the wheels lets the AHRS remove the centripetal acceleration of
        # turns before it trusts gravity (fused mode; thesis mode ignores it).
        speed = None if odo is None or sample.t_s - odo.t_s > 0.2 else 0.5 * (odo.left_m_s + odo.right_m_s)
        new = ahrs.update(state, sample, self.ahrs_params, speed)
        if new.rejected != state.rejected:
            self.metrics.imu_rejected += 1
        self.ahrs_state = new
        att = ahrs.to_attitude(new, sample.t_s, self.ahrs_params)
        self.attitude = att
        self.attitudes.append(att)
        self.metrics.attitude_lateness_ms.append(1000.0 * (self.clock.now_s() - sample.t_s))

    async def _gimbal_step(self) -> None:
        att, st = self.attitude, self.ahrs_state
        if att is None or st is None:
            return
        cmd = self.sass.update(self.clock.now_s(), att.roll_rad, att.pitch_rad, st.rate_rad_s)
        self.metrics.residual_tilt_rad.append(cmd.residual_tilt_rad)
        try:
            await self.devices.gimbal.set_target(cmd.roll_rad, cmd.pitch_rad)
        except DeviceError as err:
            self.set_fault("gimbal", str(err))
            return
        g = self.devices.gimbal.state()
        self._gimbal_history.record(g)  # where the slew model turns: a corner for scan stamps
        if "gimbal" in self.faults:
            self.clear_fault("gimbal")
        if self.recorder is not None:
            self.recorder.gimbal(g)
            r = self.config.rover
            self.recorder.transform(g.t_s, "base_link", "lidar", (r.lidar_forward_m, 0.0, r.lidar_height_m),
                                    (g.roll_rad, g.pitch_rad, 0.0))

    async def _lidar_step(self) -> None:
        if self._scan_wanted <= 0:
            self._scan_request.clear()
            try:
                await within(self._scan_request.wait(), _LIDAR_CHECK_S)
                return
            except TimeoutError:
                pass
            # Nobody needs scans: take one anyway now and then, so a lost (or stalled) sensor is a
            # fault before the mission needs it, and a recovered one clears it.
            try:
                await within(self.devices.lidar.scan(), _LIDAR_STALL_S)
            except DeviceError as err:
                self.set_fault("lidar", str(err))
                return
            except TimeoutError:
                self.set_fault("lidar", f"no scan for {_LIDAR_STALL_S:.1f} s")
                return
            if "lidar" in self.faults:
                self.clear_fault("lidar")
            return
        try:
            scan = await within(self.devices.lidar.scan(), _LIDAR_STALL_S)
        except DeviceError as err:
            self.set_fault("lidar", str(err))
            await asyncio.sleep(0.1)
            return
        except TimeoutError:
            self.set_fault("lidar", f"no scan for {_LIDAR_STALL_S:.1f} s")
            return
        if "lidar" in self.faults:
            self.clear_fault("lidar")
        if scan.t_s < self._scans_since_s - _SCAN_SINCE_TOLERANCE_S:
            return  # measured before it was asked for (a driver's queue holds the latest few)
        if self.config.backends.lidar != "sim":
            # The real sensor knows nothing of the gimbal: stamp the scan with the servo angles
            # at the scan's own time, not at its (later) read.
            self._gimbal_history.record(self.devices.gimbal.state())
            roll_rad, pitch_rad = self._gimbal_history.at(scan.t_s)
            scan = replace(scan, gimbal_roll_rad=roll_rad, gimbal_pitch_rad=pitch_rad)
        if self.recorder is not None:
            self.recorder.scan(scan)
        self._scan_wanted -= 1
        self._scan_queue.put_nowait(self.echo_filter(scan))

    async def _drive_step(self) -> None:
        now = self.clock.now_s()
        odom = self.devices.drive.odometry()
        if odom.t_s > self._last_odom_t_s:
            self._last_odom_t_s = odom.t_s
            self.odometry = odom
            # The turn between odometry samples comes from the AHRS (eq. 20 integration),
            # the travel from the wheels.
            self.tracker.on_odometry(odom, self.attitude.yaw_rad if self.attitude is not None else None)
            if self.recorder is not None:
                self.recorder.odometry(odom)
        pose = self.tracker.pose()
        if pose is not None:
            self.poses.append(replace(pose, t_s=now))
            if self.recorder is not None:
                self.recorder.pose(pose)
                att = self.attitude
                roll, pitch = (att.roll_rad, att.pitch_rad) if att is not None else (0.0, 0.0)
                self.recorder.transform(now, "arena", "base_link", (pose.x_m, pose.y_m, 0.0),
                                        (roll, pitch, pose.yaw_rad))
        left = right = 0.0
        leg = self.leg
        blocked = bool(self.faults) or self.paused or self.estopped
        if leg is not None and pose is not None and not blocked and not leg.done.is_set():
            cmd = follow_step(pose.x_m, pose.y_m, pose.yaw_rad, leg.start_xy, leg.goal_xy, self.follow_params,
                              leg.turning, leg.final_yaw_rad, leg.reverse)
            leg.last = cmd
            if cmd.mode == "drive":
                leg.turning = False
            if cmd.mode == "arrived":
                leg.done.set()
            else:
                left, right = cmd.left_m_s, cmd.right_m_s
        command = DriveCommand(now, left, right)
        self.last_command = command
        try:
            await self.devices.drive.send(command)
        except DeviceError as err:
            self.set_fault("drive", str(err))
            return
        if self.recorder is not None:
            self.recorder.drive(command)

    async def _watchdog_step(self) -> None:
        now = self.clock.now_s()
        stale_s = self.config.imu.stale_after_ms / 1000.0
        if self.last_imu_t_s > -math.inf and now - self.last_imu_t_s > stale_s and "imu" not in self.faults:
            self.set_fault("imu", f"no IMU sample for {1000 * (now - self.last_imu_t_s):.0f} ms")
        elif (self.last_imu_t_s > -math.inf and now - self.last_valid_imu_t_s > stale_s
              and "imu" not in self.faults):
            self.set_fault("imu", f"no valid IMU sample for {1000 * (now - self.last_valid_imu_t_s):.0f} ms")
        problems = list(self.odometry.faults) if self.odometry is not None else []
        if self._last_odom_t_s > -math.inf and now - self._last_odom_t_s > _ODOMETRY_STALE_S:
            problems.append(f"no odometry for {1000 * (now - self._last_odom_t_s):.0f} ms")
        if problems:
            self.set_fault("drive", ", ".join(problems))
        elif "drive" in self.faults:
            self.clear_fault("drive")
        if self.runner.healthy(now) and "imu" not in self.faults and self.mission_alive():
            self.notifier.watchdog()

    async def _recorder_step(self) -> None:
        # Attitude at the flush rate (the raw IMU samples are all recorded by the attitude task).
        if self.attitude is not None:
            self.recorder.attitude(self.attitude)
        self.recorder.tick()

    # ------------------------------------------------------------------ helpers for the mission
    async def offload(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` in the work executor; virtual time holds still while it runs.

        Localization, detection and planning run in one worker thread of lower CPU priority
        (nice ``WORK_NICE``): on a busy core the scheduler then gives the event loop, and with
        it the 16 ms attitude task, the processor first. One worker, so they run in turn, as
        the mission asks for them.
        """
        loop = asyncio.get_running_loop()
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="marted-work", initializer=_lower_priority)
        with hold_time(loop):
            return await loop.run_in_executor(self._executor, fn, *args)

    async def wait(self, duration_s: float, *, check: bool = True) -> None:
        """Wait ``duration_s``; with ``check``, end at once with :class:`MissionFault` when a
        fault, pause or e-stop comes."""
        end = self.clock.now_s() + duration_s
        while True:
            if check:
                self.check()
            left = end - self.clock.now_s()
            if left <= _TIME_EPS_S:
                return
            if check:
                self.interrupted.clear()
                with contextlib.suppress(TimeoutError):
                    await within(self.interrupted.wait(), min(left, 0.1))
            else:
                await asyncio.sleep(min(left, 0.1))

    def _record_state(self, detail: str) -> None:
        if self.recorder is not None:
            self.recorder.state(self.clock.now_s(), self.state_name, detail)

    def set_state(self, name: str, detail: str = "") -> None:
        self.state_name = name
        log.info("mission_state", state=name, detail=detail)
        self.notifier.status(f"{name}{': ' + detail if detail else ''}")
        self._record_state(detail)

    async def stop_wheels(self, settle_s: float = 0.3) -> None:
        """End any leg and let the rover settle (a fault, pause or e-stop ends the wait at once)."""
        self.halt()
        await self.wait(settle_s)

    # ------------------------------------------------------------------ mission primitives
    async def zero_gyro(self) -> zeroing.Calibration:
        """Zero the gyro and average gravity over the window (rover still), then (re)start the AHRS.

        The procedure of ``marted zero-gyro`` (:func:`marted.attitude.zeroing.zero_gyro`) on the
        samples the attitude task reads: a stillness pre-check before the device zeroes, then
        the window. A rover that is not still is waited for and tried again
        (``mission.zeroing_attempts``, ``mission.zeroing_retry_s``); when it never is, or the
        samples cannot make a calibration, :class:`zeroing.ZeroingError` says why. A device
        error while zeroing is a :class:`MissionFault` like any other. On a recalibration stop
        the current yaw is kept: gravity says nothing about yaw.
        """
        m = self.config.mission
        problem = ""
        for attempt in range(m.zeroing_attempts):
            if attempt:
                log.warning("zeroing_retry", attempt=attempt + 1, reason=problem)
                await self.wait(m.zeroing_retry_s)
            await self.stop_wheels(0.5)
            self.check()
            pre = await self._collect_imu(zeroing.PRECHECK_S)
            try:
                problem = zeroing.precheck_problem(zeroing.window_stats(pre), self.config.attitude)
            except zeroing.ZeroingError as err:  # too few valid samples (NaN, rejected)
                problem = str(err)
            if problem:
                continue
            yaw = self.attitude.yaw_rad if self.attitude is not None else 0.0
            try:
                await self.devices.imu.zero_gyro()
            except DeviceError as err:
                self.set_fault("imu", str(err))
                self.check()
            samples = await self._collect_imu(self.config.attitude.zeroing_window_s)
            try:
                cal = zeroing.calibrate(samples, self.config.attitude, self.clock.now_s(), device_zeroed=True)
            except zeroing.RoverMoving as err:
                problem = err.reason
                continue
            except zeroing.ZeroingError as err:
                problem = str(err)
                continue
            break
        else:
            raise zeroing.ZeroingError(f"gyro zeroing failed {m.zeroing_attempts} times: {problem}")
        self.calibration = cal
        last = samples[-1]
        self.ahrs_state = ahrs.initial_state(
            self.ahrs_params, cal.gravity_g, cal.gyro_bias_dps, cal.samples, cal.window_s, yaw, last.device_t_ms)
        try:
            zeroing.write_calibration(state_path(self.config, self.config.attitude.calibration_path), cal)
        except OSError as err:
            log.warning("calibration_not_saved", error=str(err))
        log.info("gyro_zeroed", roll_deg=round(math.degrees(cal.roll_rad), 3),
                 pitch_deg=round(math.degrees(cal.pitch_rad), 3))
        return cal

    async def _collect_imu(self, window_s: float) -> list[Any]:
        """The samples the attitude task reads over ``window_s`` (a fault ends it at once)."""
        self._zeroing = []
        try:
            await self.wait(window_s)
            samples = self._zeroing
        finally:
            self._zeroing = None
        return samples

    async def take_scans(self, count: int, *, timeout_s: float = 2.0) -> list[LidarScan]:
        """The next ``count`` scans taken from now on."""
        while not self._scan_queue.empty():
            self._scan_queue.get_nowait()
        self._scans_since_s = self.clock.now_s()
        self._scan_wanted = count
        self._scan_request.set()
        scans: list[LidarScan] = []
        try:
            while len(scans) < count:
                self.check()
                try:
                    scans.append(await within(self._scan_queue.get(), timeout_s))
                except TimeoutError:
                    self.set_fault("lidar", f"no scan for {timeout_s:.1f} s")
                    self.check()
        finally:
            self._scan_wanted = 0
        return scans

    def set_gimbal_offsets(self, roll_rad: float, pitch_rad: float) -> None:
        """User offsets from level (thesis 2.3.2): sweeps tilt the scan plane with these."""
        if (roll_rad, pitch_rad) != (self.sass.roll_off_rad, self.sass.pitch_off_rad):
            self.offsets_changed_s = self.clock.now_s()
        self.sass.set_offsets(roll_rad, pitch_rad)

    @property
    def level_intended(self) -> bool:
        """The scan plane should be level now (no offsets, and the servos had time to get there)."""
        return (self.sass.roll_off_rad == 0.0 and self.sass.pitch_off_rad == 0.0
                and self.clock.now_s() - self.offsets_changed_s > 0.5)

    async def level_gimbal(self, settle_s: float = 0.3) -> None:
        self.set_gimbal_offsets(0.0, 0.0)
        await self.wait(settle_s)

    async def localize(self, *, initial: bool) -> Fix:
        """Stop, level the LIDAR, take one scan and fix the pose (thesis 3.2)."""
        await self.stop_wheels()
        await self.level_gimbal()
        scan = (await self.take_scans(1))[0]
        hint = None if initial else self.tracker.yaw_hint_rad()
        prior = None if initial else self.tracker.sensor_prior()  # Fix.ok gates on confidence too
        fix = await self.offload(lambda: self.localizer.fix_scan(scan, initial=True) if initial
                                 else self.localizer.fix_tracked(scan, hint, prior))
        if not fix.ok:
            log.warning("no_fix", reason=fix.reason)
            return fix
        self.metrics.fixes += 1
        if self.recorder is not None:
            # /fix is the body pose the fix measures (what /pose and /truth describe); /fix/lidar
            # the localizer's own answer, the LIDAR's pose (what the sim's fix error scores).
            z, cov = body_from_sensor(fix, self.tracker.lidar_forward_m)
            self.recorder.pose(Pose2D(scan.t_s, float(z[0]), float(z[1]), float(z[2]), cov), channel="/fix")
            self.recorder.pose(Pose2D(scan.t_s, fix.x_m, fix.y_m, fix.yaw_rad, fix.cov), channel="/fix/lidar")
        truth = self._sensor_truth(scan.t_s)
        if truth is not None:
            self.metrics.fix_errors_m.append(math.hypot(fix.x_m - truth[0], fix.y_m - truth[1]))
            if self.recorder is not None:  # what the error was scored against, for marted plot
                self.recorder.lidar_truth(scan.t_s, truth[0], truth[1])
        before = self.tracker.pose()
        if initial or self.tracker.state is None:
            self.tracker.initialize(fix, self.clock.now_s(),
                                    self.attitude.yaw_rad if self.attitude is not None else None)
            decision_ok = True
        else:
            decision = self.tracker.on_fix(fix, self.clock.now_s())
            decision_ok = decision.accepted
            if not decision.accepted:
                self.metrics.fixes_rejected += 1
                log.warning("fix_rejected", reason=decision.reason)
        after = self.tracker.pose()
        if self.devices.rig is not None and after is not None:
            tr = self.devices.rig.truth()
            self.metrics.track_errors_m.append(math.hypot(after.x_m - tr.x_m, after.y_m - tr.y_m))
        log.info("fix", x_m=round(fix.x_m, 3), y_m=round(fix.y_m, 3), yaw_deg=round(math.degrees(fix.yaw_rad), 2),
                 accepted=decision_ok, moved_m=None if before is None or after is None else
                 round(math.hypot(after.x_m - before.x_m, after.y_m - before.y_m), 3))
        return fix

    def _sensor_truth(self, t_s: float) -> tuple[float, float] | None:
        rig = self.devices.rig
        if rig is None:
            return None
        _, p = rig.sensor_pose_at(t_s)
        return float(p[0]), float(p[1])

    def sweep_pitches_rad(self) -> list[float]:
        """Gimbal pitch offsets of one sweep (positive: beam down), far ground first."""
        cfg = self.config.sass
        if cfg.sweep_spacing == "ground_range":
            pitches = ground_range_pitches(self.config.rover.lidar_height_m, cfg.sweep_near_m, cfg.sweep_far_m,
                                           cfg.sweep_scans)
            return [float(p) for p in pitches[::-1]]
        top, bottom = math.radians(cfg.sweep_max_pitch_deg), math.radians(cfg.sweep_min_pitch_deg)
        n = cfg.sweep_scans
        return [-(top + (bottom - top) * k / (n - 1)) for k in range(n)]

    async def sweep(self) -> Detection | None:
        """Stop, pitch the LIDAR through the sweep, detect obstacles, merge them into the map (thesis 4.2)."""
        await self.stop_wheels()
        pitches = self.sweep_pitches_rad()
        self.set_gimbal_offsets(0.0, pitches[0])
        await self.wait(0.3)
        # One offset per scan period, each sent to the servos at once: left to the 100 ms gimbal
        # task, only every fourth offset would reach them and the scan lines on the far ground
        # would lie four times as far apart as planned (hidden-ground cues read such gaps as
        # crater shadows). Each scan carries the gimbal angles at its own time, so the servo lag
        # does not matter for assembly.
        # The servos trail the commands by a scan or two, most where the steps are largest (the
        # steep end, near the rover): a few more scans at the last offset let them arrive there.
        scans_task = asyncio.ensure_future(self.take_scans(len(pitches) + SWEEP_TAIL_SCANS))
        try:
            for pitch in pitches:
                self.set_gimbal_offsets(0.0, pitch)
                await self._gimbal_step()
                await asyncio.sleep(0.025)
            scans = await scans_task
        finally:
            if not scans_task.done():
                scans_task.cancel()
            self.set_gimbal_offsets(0.0, 0.0)
        poses = list(self.poses)
        atts = list(self.attitudes)
        if not poses or not atts:
            return None
        pose_at = pose_interpolator(poses, atts)
        region = arena_region(self.arena.length_m, self.arena.width_m, 0.15)

        clouds: list[PointCloud] = []

        def work() -> Detection:
            sweep = assemble_sweep(scans, pose_at, self.config.rover)
            if self.recorder is not None:
                clouds.append(PointCloud(scans[-1].t_s, sweep.cloud(), sweep.sensor_xyz_m()))
            return detect_sweep(sweep, self.config.perception, region)

        try:
            detection = await self.offload(work)
        except PerceptionError as err:
            log.warning("sweep_failed", error=str(err))
            return None
        self.metrics.sweeps += 1
        self.detections.append(detection)
        self.grid = self.fusion.add(detection)
        if self.recorder is not None:
            for cloud in clouds:
                self.recorder.cloud(cloud)
            # The exact poses the scans were placed with: replay rebuilds the sweep from them.
            self.recorder.sweep(scans[-1].t_s, scans, [pose_at(s.t_s) for s in scans])
            self.recorder.obstacles(self.clock.now_s(), detection.obstacles)
            self.recorder.grid(self.grid)
        log.info("sweep", obstacles=len(detection.obstacles),
                 rocks=len(detection.rocks), craters=len(detection.craters))
        return detection

    async def plan(self, goal_xy: tuple[float, float], goal_yaw_rad: float | None = None) -> PlanResult:
        pose = self.tracker.pose()
        if pose is None:
            raise MissionFault({"pose": "no pose to plan from"})
        start = Waypoint(pose.x_m, pose.y_m, pose.yaw_rad)
        try:
            result = await self.offload(self.replanner.plan, self.grid, start, goal_xy, goal_yaw_rad)
            if not result.ok:
                # The tracked pose is good to a few centimetres, so the rover may stand on either
                # side of a cell edge. Stopped against an inflated obstacle, its own cell may have
                # no move out (a diagonal's corner cell blocked) where the neighbouring cell has:
                # plan from the cells next to it, nearest first (the first leg then starts within
                # one cell of the planned line, inside the margin).
                res = self.grid.resolution_m
                for dx, dy in sorted(((i, j) for i in (-1, 0, 1) for j in (-1, 0, 1) if i or j),
                                     key=lambda d: math.hypot(*d)):
                    near = Waypoint(pose.x_m + dx * res, pose.y_m + dy * res, pose.yaw_rad)
                    try:
                        retry = await self.offload(self.replanner.plan, self.grid, near, goal_xy, goal_yaw_rad)
                    except PlanningError:
                        continue  # that cell is inside the obstacles or off the grid
                    if retry.ok:
                        log.info("plan_from_next_cell", dx_m=round(dx * res, 3), dy_m=round(dy * res, 3))
                        start, result = near, retry
                        break
        except PlanningError as err:
            return PlanResult(False, 0, (), 0.0, 0, 0.0, 0, str(err))
        self.metrics.plans += 1
        if result.ok:
            self.metrics.planned_paths.append([(w.x_m, w.y_m) for w in result.waypoints])
            if self.recorder is not None:
                self.recorder.plan(self.clock.now_s(), result.waypoints, start=start, goal_yaw_rad=goal_yaw_rad)
        return result

    async def drive_leg(self, start_xy: tuple[float, float], goal_xy: tuple[float, float],
                        final_yaw_rad: float | None = None, timeout_s: float = 60.0,
                        reverse: bool = False) -> None:
        """Turn toward ``goal_xy`` and drive there (or only turn to ``final_yaw_rad``).

        With ``reverse`` the rover backs along the leg without a turn in place first (it steers
        onto the line while moving, and spins only when more than 30 deg off): the leg retraces
        ground it drove, where there may be no room to turn.
        """
        leg = Leg(start_xy, goal_xy, final_yaw_rad, turning=not reverse, reverse=reverse)
        self.leg = leg
        try:
            try:
                await within(leg.done.wait(), timeout_s)
            except TimeoutError:
                self.set_fault("drive", f"leg to {goal_xy} not reached in {timeout_s:.0f} s")
            self.check()
        finally:
            if self.leg is leg:
                self.leg = None

    async def turn_to(self, yaw_rad: float) -> None:
        pose = self.tracker.pose()
        if pose is None:
            raise MissionFault({"pose": "no pose to turn from"})
        await self.drive_leg((pose.x_m, pose.y_m), (pose.x_m, pose.y_m), yaw_rad, timeout_s=30.0)

    def can_turn_at(self, x_m: float, y_m: float, *, seen_only: bool = False) -> bool:
        """Whether the rover may turn in place here on the current map (tier-1 Turn Grid).

        With ``seen_only`` unknown cells count as obstacles (the turn must sweep seen ground).
        """
        free = self._tier1_maps(seen_only).turn_free
        r, c = self.grid.cell_of(x_m, y_m)
        return 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and bool(free[r, c])

    def can_rotate(self, x_m: float, y_m: float, yaw_from_rad: float, yaw_to_rad: float) -> bool:
        """Whether a turn in place between the yaws keeps the body and margin off obstacles.

        The exact footprint swept through the turn (tier-1 obstacles, unknown cells at the
        planner's policy), for turns too small to need the Turn Grid's whole circle.
        """
        rover = self.config.rover
        return rotation_clear(self.grid, self._tier1_maps(False).obstacle, x_m, y_m, yaw_from_rad, yaw_to_rad,
                              rover.length_m, rover.width_m, self.config.planning.margin_m)

    def can_back_along(self, start_xy: tuple[float, float], end_xy: tuple[float, float],
                       step_m: float = 0.025, *, seen_only: bool = True) -> bool:
        """Whether a straight leg between the points stays on Forward-free ground (tier 1).

        With ``seen_only`` (the default) unknown cells count as obstacles: backing up, the
        LIDAR looks the other way, so the rover must not back onto ground no sweep has seen
        (unless it is retracing ground it has just driven over).
        """
        free = self._tier1_maps(seen_only).forward_free
        (x0, y0), (x1, y1) = start_xy, end_xy
        n = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / step_m))
        for k in range(n + 1):
            r, c = self.grid.cell_of(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n)
            if not (0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]):
                return False
        return True

    def _tier1_maps(self, seen_only: bool) -> TierMaps:
        cached = self._turn_maps.get(seen_only)
        if cached is None or cached[0] is not self.grid:
            planning = self.config.planning
            if seen_only:
                planning = planning.model_copy(update={"unknown_policy": "blocked"})
            cached = (self.grid, build_tier_maps(self.grid, 1, self.config.rover, planning))
            self._turn_maps[seen_only] = cached
        return cached[1]

    def pose(self) -> Pose2D:
        p = self.tracker.pose()
        if p is None:
            raise MissionFault({"pose": "not localized"})
        return p

    def warm_up(self) -> None:
        """Compile every numba kernel before READY (first calls would otherwise take seconds)."""
        from marted.planning.planner import warm_up as planning_warm_up

        planning_warm_up()
        from marted.perception.warm import warm_up as perception_warm_up
        perception_warm_up(self.config.perception, self.config.rover.lidar_height_m)
        angles = -3 * np.pi / 4 + np.arange(1081) * (2 * np.pi / 1440)
        ranges = np.full(1081, 2.0)
        self.localizer.fix(angles, ranges, initial=True)
