"""The mission's primitives: zero the gyro, localize, sweep, plan, drive a leg, turn, wait.

:class:`Primitives` is the narrow interface :mod:`marted.mission` drives the rover through. Each
primitive stops safely on its own: a fault, pause or e-stop ends it at once with
:class:`~marted.faults.MissionFault`. Heavy work (localization, detection, planning) runs in one
low-priority worker thread so it never delays the 16 ms attitude task; in the simulator virtual
time holds still while it runs, so results do not depend on the host's speed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import structlog

from marted import topics
from marted.attitude import zeroing
from marted.bus import Bus
from marted.clock import Clock, hold_time, within
from marted.config import Config, state_path
from marted.control import FollowParams
from marted.errors import DeviceError
from marted.estimator import Estimator
from marted.faults import FaultBoard, MissionFault
from marted.fixes import fix_from_scan, fixes_on_the_move
from marted.io.calibration import write_calibration
from marted.localization.matching import Fix
from marted.messages import Attitude, ImuSample, LidarScan, Pose2D, Waypoint
from marted.metrics import Metrics
from marted.perception.result import Detection
from marted.planning.planner import PlanningError, PlanResult
from marted.steps import DeviceSteps, Leg
from marted.sweeps import sweep, sweep_pitches_rad
from marted.zeroing import run_zeroing

log = structlog.get_logger(__name__)

T = TypeVar("T")
# Niceness of the worker that runs localization, detection and planning (see Primitives.offload).
WORK_NICE = 5
# Waits closer than this to their end are done (float sums of virtual time never meet exactly).
TIME_EPS_S = 1e-6


def _lower_priority() -> None:
    """Lower this thread's CPU priority (Linux: niceness is per thread; raising it needs no
    privilege); where the platform has no per-thread niceness nothing changes."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WORK_NICE)
    except (AttributeError, OSError) as err:
        log.info("work_priority_unchanged", error=str(err))


class _DaemonZeroingIo:
    """The zeroing procedure's view of the running daemon: the attitude task's samples."""

    def __init__(self, rover: Primitives) -> None:
        self.rover = rover

    async def collect(self, window_s: float) -> list[ImuSample]:
        return await self.rover.collect_imu(window_s)

    async def zero_device(self) -> None:
        try:
            await self.rover.steps.devices.imu.zero_gyro()
        except DeviceError as err:
            self.rover.set_fault("imu", str(err))
            self.rover.check()

    async def wait(self, duration_s: float) -> None:
        await self.rover.wait(duration_s)

    def now_s(self) -> float:
        return self.rover.clock.now_s()


async def _finish(task: asyncio.Future[None]) -> None:
    """Cancel a helper task and wait for it; its MissionFault (if any) is the leg's too."""
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError, MissionFault):
        await task


class Primitives:
    """What the mission may ask of the rover."""

    def __init__(self, config: Config, clock: Clock, core: Estimator, steps: DeviceSteps, board: FaultBoard,
                 bus: Bus, metrics: Metrics, set_state: Callable[[str, str], None]) -> None:
        self.config, self.clock, self.core, self.steps = config, clock, core, steps
        self.board, self.bus, self.metrics = board, bus, metrics
        self._set_state = set_state
        self.state_name = "idle"
        self.offsets_changed_s = -math.inf  # when a sweep last moved the scan plane off level
        self.wheels_moved_s = math.inf  # when the last leg ended (infinite: maybe moving)
        self.last_fix_t_s = -math.inf  # the scan time of the last accepted fix
        self._executor: ThreadPoolExecutor | None = None

    # ------------------------------------------------------------------ state and faults
    def set_state(self, name: str, detail: str = "") -> None:
        self.state_name = name
        self._set_state(name, detail)

    @property
    def faults(self) -> dict[str, str]:
        return self.board.faults

    @property
    def paused(self) -> bool:
        return self.board.paused

    @property
    def estopped(self) -> bool:
        return self.board.estopped

    @property
    def abort_requested(self) -> bool:
        return self.board.abort_requested

    @property
    def tracking(self) -> bool:
        return self.core.tracker.state is not None

    @property
    def driven_m(self) -> float:
        """How far the rover has driven over its legs so far (tracked pose, straight per leg)."""
        return self.metrics.driven_m

    @property
    def attitude(self) -> Attitude | None:
        return self.core.attitude

    def set_fault(self, name: str, reason: str) -> None:
        self.steps.fault(name, reason)

    def clear_fault(self, name: str) -> None:
        self.steps.clear(name)

    def check(self) -> None:
        self.board.check()

    def halt(self) -> None:
        """End the current leg: the drive task sends zero from its next period on."""
        self.steps.end_leg()

    # ------------------------------------------------------------------ time and work
    async def offload(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` in the low-priority work thread; virtual time holds still while it runs."""
        loop = asyncio.get_running_loop()
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="marted-work", initializer=_lower_priority)
        with hold_time(loop):
            return await loop.run_in_executor(self._executor, fn, *args)

    async def shutdown(self) -> None:
        if self._executor is not None:
            executor, self._executor = self._executor, None
            # Let a computation in flight finish (its caller is gone), without blocking the loop.
            await asyncio.get_running_loop().run_in_executor(None, executor.shutdown)

    async def wait(self, duration_s: float, *, check: bool = True) -> None:
        """Wait ``duration_s``; with ``check`` end at once with MissionFault on a fault or stop."""
        end = self.clock.now_s() + duration_s
        interrupted = self.board.interrupted
        while True:
            if check:
                self.check()
            left = end - self.clock.now_s()
            if left <= TIME_EPS_S:
                return
            if check:
                interrupted.clear()
                with contextlib.suppress(TimeoutError):
                    await within(interrupted.wait(), min(left, 0.1))
            else:
                await asyncio.sleep(min(left, 0.1))

    async def stop_wheels(self, settle_s: float = 0.3) -> None:
        """End any leg and let the rover settle (a fault, pause or e-stop ends the wait at once):
        ``settle_s`` after the wheels last moved, so a rover already at rest does not wait."""
        self.halt()
        # Infinite while a leg runs (the full settle), -infinite before any leg (none).
        since_s = self.clock.now_s() - self.wheels_moved_s
        await self.wait(min(settle_s, max(0.0, settle_s - since_s)))

    # ------------------------------------------------------------------ attitude
    async def collect_imu(self, window_s: float) -> list[ImuSample]:
        """The samples the attitude task reads over ``window_s`` (a fault ends it at once)."""
        self.steps.imu_tap = []
        try:
            await self.wait(window_s)
            samples = self.steps.imu_tap
        finally:
            self.steps.imu_tap = None
        return samples

    async def zero_gyro(self) -> zeroing.Calibration:
        """Zero the gyro and average gravity over the window (rover still), then (re)start the AHRS.

        The procedure of ``marted zero-gyro`` (:func:`marted.zeroing.run_zeroing`) on the samples
        the attitude task reads: a stillness pre-check before the device zeroes, then the window;
        a rover that is not still is waited for and tried again (``mission.zeroing_attempts``,
        ``zeroing_retry_s``), then :class:`zeroing.ZeroingError` says why. A device error while
        zeroing is a fault like any other. The yaw so far is kept: gravity says nothing of it.
        """
        await self.stop_wheels(0.5)
        self.check()
        m = self.config.mission
        cal = await run_zeroing(_DaemonZeroingIo(self), self.config.attitude, attempts=m.zeroing_attempts,
                                retry_s=m.zeroing_retry_s)
        self.core.start_attitude(cal, cal.last_device_t_ms)
        try:
            write_calibration(state_path(self.config, self.config.attitude.calibration_path), cal)
        except OSError as err:
            log.warning("calibration_not_saved", error=str(err))
        log.info("gyro_zeroed", roll_deg=round(math.degrees(cal.roll_rad), 3),
                 pitch_deg=round(math.degrees(cal.pitch_rad), 3))
        return cal

    # ------------------------------------------------------------------ LIDAR
    async def take_scans(self, count: int, *, timeout_s: float = 2.0) -> list[LidarScan]:
        """The next ``count`` scans taken from now on."""
        s = self.steps
        while not s.scan_queue.empty():
            s.scan_queue.get_nowait()
        s.scans_since_s = self.clock.now_s()
        s.scan_wanted = count
        s.scan_request.set()
        scans: list[LidarScan] = []
        try:
            while len(scans) < count:
                self.check()
                try:
                    scans.append(await within(s.scan_queue.get(), timeout_s))
                except TimeoutError:
                    self.set_fault("lidar", f"no scan for {timeout_s:.1f} s")
                    self.check()
        finally:
            s.scan_wanted = 0
        return scans

    def set_gimbal_offsets(self, roll_rad: float, pitch_rad: float) -> None:
        """User offsets from level (thesis 2.3.2): sweeps tilt the scan plane with these."""
        limiter = self.steps.sass
        if (roll_rad, pitch_rad) != (limiter.roll_off_rad, limiter.pitch_off_rad):
            self.offsets_changed_s = self.clock.now_s()
        limiter.set_offsets(roll_rad, pitch_rad)

    @property
    def level_intended(self) -> bool:
        """The scan plane should be level now (no offsets, and the servos had time to get there)."""
        limiter = self.steps.sass
        return (limiter.roll_off_rad == 0.0 and limiter.pitch_off_rad == 0.0
                and self.clock.now_s() - self.offsets_changed_s > 0.5)

    async def level_gimbal(self, settle_s: float = 0.3) -> None:
        """Level the scan plane; ``settle_s`` after the offsets last changed (none if level)."""
        self.set_gimbal_offsets(0.0, 0.0)
        await self.wait(max(0.0, settle_s - (self.clock.now_s() - self.offsets_changed_s)))

    async def localize(self, *, initial: bool) -> Fix:
        """Stop, level the LIDAR, take one scan and fix the pose (thesis 3.2)."""
        await self.stop_wheels()
        await self.level_gimbal()
        scan = (await self.take_scans(1))[0]
        return await self._fix(scan, initial=initial, moving=False)

    @property
    def fix_age_s(self) -> float:
        """Time since the scan of the last accepted fix (infinite before the first)."""
        return self.clock.now_s() - self.last_fix_t_s

    async def _fix(self, scan: LidarScan, *, initial: bool, moving: bool) -> Fix:
        return await fix_from_scan(self, scan, initial=initial, moving=moving)

    def sweep_pitches_rad(self) -> list[float]:
        return sweep_pitches_rad(self.config)

    async def sweep(self) -> Detection | None:
        """Stop, pitch the LIDAR through the sweep, detect obstacles, merge them (thesis 4.2)."""
        return await sweep(self)

    # ------------------------------------------------------------------ plans and legs
    async def plan(self, goal_xy: tuple[float, float], goal_yaw_rad: float | None = None) -> PlanResult:
        pose = self.core.pose()
        if pose is None:
            raise MissionFault({"pose": "no pose to plan from"})
        start = Waypoint(pose.x_m, pose.y_m, pose.yaw_rad)
        try:
            planned = await self.offload(self.core.plan, start, goal_xy, goal_yaw_rad)
        except PlanningError as err:
            return PlanResult(False, 0, (), 0.0, 0, 0.0, 0, str(err))
        result = planned.result
        if planned.start is not start and result.ok:
            log.info("plan_from_next_cell", dx_m=round(planned.start.x_m - start.x_m, 3),
                     dy_m=round(planned.start.y_m - start.y_m, 3))
        self.metrics.plans += 1
        if result.ok:
            self.metrics.planned_paths.append([(w.x_m, w.y_m) for w in result.waypoints])
            self.bus.publish(topics.PLAN, topics.PlanEvent(self.clock.now_s(), result.waypoints, planned.start,
                                                           goal_yaw_rad))
        return result

    async def drive_leg(self, start_xy: tuple[float, float], goal_xy: tuple[float, float],
                        final_yaw_rad: float | None = None, timeout_s: float = 60.0,
                        reverse: bool = False, *, exit_speed_m_s: float = 0.0, handover_m: float = 0.0,
                        entered_moving: bool = False) -> None:
        """Turn toward ``goal_xy`` and drive there (or only turn to ``final_yaw_rad``).

        With ``reverse`` the rover backs along the leg without a turn in place first (it steers
        onto the line while moving, and spins only when more than 30 deg off): the leg retraces
        ground it drove, where there may be no room to turn. With ``exit_speed_m_s`` the leg
        ends ``handover_m`` before its goal still moving, and the next leg (``entered_moving``)
        turns onto its line as an arc (:func:`marted.control.corner`).
        """
        leg = Leg(start_xy, goal_xy, final_yaw_rad, turning=not (reverse or entered_moving), reverse=reverse,
                  exit_speed_m_s=exit_speed_m_s, handover_m=handover_m, entered_moving=entered_moving)
        self.steps.leg = leg
        self.wheels_moved_s = math.inf
        before = self.core.pose()
        fixes = asyncio.ensure_future(fixes_on_the_move(self, leg)) if self.core.pose() is not None else None
        try:
            try:
                await within(leg.done.wait(), timeout_s)
            except TimeoutError:
                self.set_fault("drive", f"leg to {goal_xy} not reached in {timeout_s:.0f} s")
            self.check()
        finally:
            self.wheels_moved_s = math.inf if exit_speed_m_s > 0.0 else self.clock.now_s()
            if fixes is not None:
                await _finish(fixes)
            if self.steps.leg is leg:
                self.steps.leg = None
            after = self.core.pose()
            if before is not None and after is not None:
                self.metrics.driven_m += math.hypot(after.x_m - before.x_m, after.y_m - before.y_m)

    async def turn_to(self, yaw_rad: float) -> None:
        pose = self.core.pose()
        if pose is None:
            raise MissionFault({"pose": "no pose to turn from"})
        await self.drive_leg((pose.x_m, pose.y_m), (pose.x_m, pose.y_m), yaw_rad, timeout_s=30.0)

    @property
    def follow_params(self) -> FollowParams:
        return self.steps.follow_params

    def can_turn_at(self, x_m: float, y_m: float, *, seen_only: bool = False) -> bool:
        return self.core.can_turn_at(x_m, y_m, seen_only=seen_only)

    def can_rotate(self, x_m: float, y_m: float, yaw_from_rad: float, yaw_to_rad: float) -> bool:
        return self.core.can_rotate(x_m, y_m, yaw_from_rad, yaw_to_rad)

    def can_back_along(self, start_xy: tuple[float, float], end_xy: tuple[float, float],
                       step_m: float = 0.025, *, seen_only: bool = True) -> bool:
        return self.core.can_back_along(start_xy, end_xy, step_m, seen_only=seen_only)

    def known_along_m(self, points_xy: list[tuple[float, float]], half_width_m: float, max_view_m: float,
                      x_band_m: tuple[float, float]) -> float:
        return self.core.known_along_m(points_xy, half_width_m, max_view_m, x_band_m)

    def pose(self) -> Pose2D:
        p = self.core.pose()
        if p is None:
            raise MissionFault({"pose": "not localized"})
        return p
