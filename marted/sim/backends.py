"""The simulated devices behind the four seams of :mod:`marted.hal`: SimImu, SimGimbal, SimLidar, SimDrive.

They implement the seams' protocols exactly, so the daemon cannot tell them from the hardware.
:func:`factories` closes them over one :class:`~marted.sim.rig.SimRig` (one world, one rover):
the registry's ``sim`` family builds its own, the simulation harness passes the one it scores.
Time comes from the injected clock (readers sleep to the next sample or scan), so on
:class:`marted.clock.VirtualTimeLoop` a 10-minute mission runs in seconds. The IMU gives a
sample every 16 ms, none dropped; the servos follow the slew model and report no position; the
LIDAR a scan every 25 ms stamped on the grid ``k * 25 ms`` (step 0's time), each step cast from
the sensor pose at its own time and the scan delivered once its last step is measured
(``sim.lidar.scan_motion``; off: one pose at the stamp, delivered then), gimbal angles at the
stamp filled in (a late reader gets the newest scan due); the drive the motor-controller
model with its deadman. Faults (``sim.faults``) are clean on/off windows: detach, silence, stuck
or garbage as :mod:`marted.sim.rig` schedules them. No USB, Ethernet or CAN framing here: the
real transports have their own emulators in ``marted.drivers``.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from marted.clock import Clock, VirtualTimeLoop, sleep_until
from marted.config import Config
from marted.errors import DeviceDetached, DeviceError, DeviceTimeout
from marted.geometry import LIDAR_FRONT_STEP, LIDAR_STEP_RAD, LIDAR_STEPS_PER_REV
from marted.hal import Factory
from marted.messages import DriveCommand, GimbalState, ImuSample, LidarScan, WheelOdometry
from marted.sim.rig import SimRig

_SCAN_PERIOD_S = 0.025
_STEP_RAD = LIDAR_STEP_RAD
_FRONT_STEP = LIDAR_FRONT_STEP
_STEPS_PER_REV = LIDAR_STEPS_PER_REV


class SimImu:
    """The simulated Phidgets 1044 (see the module docstring)."""

    def __init__(self, config: Config, clock: Clock, rig: SimRig) -> None:
        self.rig = rig
        self.clock = clock
        self.data_interval_ms = config.imu.data_interval_ms
        self._stale_s = config.imu.stale_after_ms * 1e-3
        self._zero_s = config.sim.imu.zero_duration_ms * 1e-3
        self._started = False
        self._detach_reported = False

    async def start(self) -> None:
        self.rig.imu_start(self.clock.now_s())
        self._started = True

    async def stop(self) -> None:
        self._started = False
        self.rig.imu_stop()

    async def read(self) -> ImuSample:
        if not self._started:
            raise DeviceError("sim imu", "read() before start()")
        rig = self.rig
        while True:
            if not self._started:
                raise DeviceError("sim imu", "stopped while reading")
            now = self.clock.now_s()
            rig.advance_to(now)
            sample = rig.imu_pop()
            if sample is not None:
                return sample
            if rig.imu_fault.active(now):
                if not self._detach_reported:
                    self._detach_reported = True
                    raise DeviceDetached("sim imu", f"detached at {rig.imu_fault.start_s:.3f} s")
                # Already reported: wait a while (or until re-attached) instead of failing in a tight loop.
                await sleep_until(self.clock, min(now + self._stale_s, rig.imu_fault.end_s))
                if rig.imu_fault.active(self.clock.now_s()):
                    raise DeviceDetached("sim imu", "still detached")
                continue
            self._detach_reported = False
            await sleep_until(self.clock, rig.imu_next_t_s())

    async def zero_gyro(self) -> None:
        if not self._started:
            raise DeviceError("sim imu", "zero_gyro() before start()")
        await asyncio.sleep(self._zero_s)
        now = self.clock.now_s()
        self.rig.advance_to(now)
        if self.rig.imu_fault.active(now):
            raise DeviceDetached("sim imu", "detached while zeroing")
        self.rig.imu_model.zero_gyro()


class SimGimbal:
    """The two simulated mount servos."""

    def __init__(self, config: Config, clock: Clock, rig: SimRig) -> None:
        self.rig = rig
        self.clock = clock
        self._engaged = False

    async def start(self) -> None:
        self._engaged = True

    async def stop(self) -> None:
        self._engaged = False

    async def set_target(self, roll_rad: float, pitch_rad: float) -> None:
        if not self._engaged:
            raise DeviceError("sim gimbal", "set_target() before start()")
        # ValueError for NaN/inf: the servos keep their previous targets.
        self.rig.servos.command(self.clock.now_s(), roll_rad, pitch_rad)

    def state(self) -> GimbalState:
        return self.rig.servos.state(self.clock.now_s())

    async def park(self) -> None:
        """Level both axes and wait until they are there."""
        await self.set_target(0.0, 0.0)
        await sleep_until(self.clock, self.rig.servos.arrival_s())


class SimLidar:
    """The simulated UTM-30LX-EW streaming scans."""

    def __init__(self, config: Config, clock: Clock, rig: SimRig) -> None:
        self.rig = rig
        self.clock = clock
        self.first_step = config.lidar.first_step
        self.last_step = config.lidar.last_step
        self._lidar_cfg = config.sim.lidar
        self._motion = config.sim.lidar.scan_motion
        # What the stream asks for (lidar.stream_command): ME/NE intensities, ND/NE every echo.
        self._stream = config.lidar.stream_command
        self._silence_s = config.lidar.silence_timeout_ms * 1e-3
        self._started = False
        self._next_k = 0
        self._detach_reported = False
        self.scans = 0
        self.skipped = 0

    async def start(self) -> None:
        self._started = True
        self._next_k = max(self._next_k, math.ceil(self.clock.now_s() / _SCAN_PERIOD_S - 1e-6))

    async def stop(self) -> None:
        self._started = False

    async def scan(self) -> LidarScan:

        if not self._started:
            raise DeviceError("sim lidar", "scan() before start()")
        rig = self.rig
        fault = rig.lidar_fault
        while True:
            if not self._started:
                raise DeviceError("sim lidar", "stopped while waiting for a scan")
            now = self.clock.now_s()
            if fault.active(now):
                if not self._detach_reported:
                    self._detach_reported = True
                    raise DeviceDetached("sim lidar", f"connection lost at {fault.start_s:.3f} s")
                await sleep_until(self.clock, min(now + self._silence_s, fault.end_s))
                if fault.active(self.clock.now_s()):
                    raise DeviceTimeout("sim lidar", f"no data for {self._silence_s * 1000:.0f} ms")
                continue
            self._detach_reported = False
            if rig.lidar_stall.active(now):
                # A stalled stream: no scan and no error, for as long as it lasts.
                await sleep_until(self.clock, rig.lidar_stall.end_s if math.isfinite(rig.lidar_stall.end_s)
                                  else now + 3600.0)
                continue
            k = max(self._next_k, math.ceil(now / _SCAN_PERIOD_S - 1e-6))
            t_k = k * _SCAN_PERIOD_S
            if self.clock.now_s() < t_k:
                await sleep_until(self.clock, t_k)
                if fault.active(self.clock.now_s()):
                    continue
            if self._motion:
                # The sensor sends a scan once its last step is measured (step 0 at the stamp).
                gimbal_start = rig.servos.angles_at(t_k)
                await sleep_until(self.clock, t_k + self.last_step * _SCAN_PERIOD_S / _STEPS_PER_REV)
                if fault.active(self.clock.now_s()):
                    continue
            if self.scans:
                self.skipped += k - self._next_k
            self._next_k = k + 1
            if rig.lidar_garbage.active(t_k):
                raise DeviceError("sim lidar", f"malformed scan at {t_k:.3f} s: checksum mismatch")
            break
        if self._motion:
            # The scan's gimbal angles are those of its mean plane: linear from the stamp to the
            # last step (as the steps are cast), so their mean is the mid-scan angle.
            g_end = rig.servos.angles_at(self.clock.now_s())
            g_roll, g_pitch = 0.5 * (gimbal_start[0] + g_end[0]), 0.5 * (gimbal_start[1] + g_end[1])
            R, p = rig.scan_sensor_poses(t_k, self.first_step, self.last_step, gimbal_start, _SCAN_PERIOD_S)
        else:
            R, p = rig.sensor_pose_at(t_k)
            g_roll, g_pitch = rig.servos.angles_at(t_k)
        loop = asyncio.get_running_loop()
        if isinstance(loop, VirtualTimeLoop):
            ranges, codes, extra = self._measure(R, p, t_k)
        else:
            # On the wall clock the ray cast (about 0.7 ms, a nogil kernel) runs beside the loop,
            # as the real sensor measures beside the daemon: on the loop it would delay the 16 ms
            # attitude task that shares the loop with this simulated device.
            ranges, codes, extra = await loop.run_in_executor(None, self._measure, R, p, t_k)
        self.scans += 1
        device_t_ms = (round(t_k * 1000.0) + rig.lidar_clock_offset_ms) & 0xFFFFFF
        return LidarScan(
            t_s=t_k,
            device_t_ms=device_t_ms,
            first_step=self.first_step,
            angle_min_rad=(self.first_step - _FRONT_STEP) * _STEP_RAD,
            angle_increment_rad=_STEP_RAD,
            ranges_m=ranges,
            codes=codes,
            scan_period_s=_SCAN_PERIOD_S,
            gimbal_roll_rad=g_roll,
            gimbal_pitch_rad=g_pitch,
            gimbal_known=True,
            **extra,
        )

    def _measure(self, R: Any, p: Any, t_s: float) -> tuple[Any, Any, dict[str, Any]]:
        """Ranges and codes, plus the intensities and echoes the stream asks for (dust: always echoes)."""
        from marted.sim.dust import field_of
        from marted.sim.lidar_model import simulate_echo_scan, simulate_scan

        rig = self.rig
        dust = field_of(rig)
        if self._stream == "MD" and dust is None:
            ranges, codes = simulate_scan(rig.world, R, p, rig.lidar_rng, self._lidar_cfg, self.first_step,
                                          self.last_step)
            return ranges, codes, {}
        echo_field = dust if dust is not None else field_of(rig, always=True)
        assert echo_field is not None
        e = simulate_echo_scan(rig.world, R, p, rig.lidar_rng, self._lidar_cfg, self.first_step, self.last_step,
                               dust=dust, t_s=t_s, aux_rng=echo_field.intensity_rng)
        extra: dict[str, Any] = {}
        if self._stream in ("ME", "NE"):
            extra["intensities"] = e.intensities
        if self._stream in ("ND", "NE"):
            extra["echo_ranges_m"] = e.echo_ranges_m
            if self._stream == "NE":
                extra["echo_intensities"] = e.echo_intensities
        return e.ranges_m, e.codes, extra


class SimDrive:
    """The simulated motor controllers on the (simulated) CAN bus."""

    def __init__(self, config: Config, clock: Clock, rig: SimRig) -> None:
        self.rig = rig
        self.clock = clock
        self._started = False
        self.lost_commands = 0

    async def start(self) -> None:
        self._started = True

    async def stop(self) -> None:
        # Stopping the link: the controllers' deadman brings the wheels to rest.
        self._started = False

    async def send(self, command: DriveCommand) -> None:
        if not self._started:
            raise DeviceError("sim drive", "send() before start()")
        now = self.clock.now_s()
        if self.rig.can_down(now) is not None:
            self.lost_commands += 1
            return
        # ValueError for NaN/inf, after the controllers have been told to stop.
        self.rig.command_drive(now, command.left_m_s, command.right_m_s)

    def odometry(self) -> WheelOdometry:
        now = self.clock.now_s()
        down = self.rig.can_down(now)
        if down == "silence":
            # Nothing arrives while the bus is silent: the newest frame is the one sent before it.
            return self.rig.odometry_before_silence()
        if down is not None:
            # The driver still hears (stuck) or knows the bus state (bus-off): it says so.
            frozen = self.rig.odometry_before_silence()
            return WheelOdometry(frozen.t_s, frozen.left_m, frozen.right_m, 0.0, 0.0, (*frozen.faults, down))
        return self.rig.odometry(now)


def factories(rig: SimRig) -> dict[str, Factory]:
    """The four simulated devices' factories, closed over one simulated world."""
    return {
        "imu": lambda config, clock: SimImu(config, clock, rig),
        "gimbal": lambda config, clock: SimGimbal(config, clock, rig),
        "lidar": lambda config, clock: SimLidar(config, clock, rig),
        "drive": lambda config, clock: SimDrive(config, clock, rig),
    }


def factories_from_config(config: Config, clock: Clock) -> dict[str, Factory]:
    """The ``sim`` backend family of :mod:`marted.hal`: a world of its own from the config."""
    return factories(SimRig.from_config(config, clock))
