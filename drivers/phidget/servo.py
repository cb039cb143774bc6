"""The LIDAR gimbal's two servos through Phidget22 RCServo: :class:`PhidgetGimbal` implements
:class:`marted.hal.Gimbal`.

Each axis is one RCServo channel (a 1061 board or an RCC1000 on a VINT hub). On every attach the
channel is configured again (Phidget22 resets settings on attach): pulse limits, velocity limit
(the servo's own rate), acceleration, the last target, engaged. Targets are clamped to the
configured travel and sent without blocking (``setTargetPosition_async``); updates smaller than
the servo deadband are not sent. The servos report no position, so :meth:`state` runs a slew
model: each axis moves toward its target at the velocity limit actually applied. Servo position
on the library scale (deg, 0-180 by default) = ``centre_deg + sign * angle``. A failure while
configuring a channel in its attach handler fails ``start()`` with the library's reason (the
servo would stay limp while the slew model says it moves); during a run it leaves the axis
detached, so ``set_target`` raises :class:`DeviceDetached`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from marted.errors import DeviceDetached, DeviceError
from marted.messages import GimbalState

from ..blocking import run_blocking
from .imu import AttachOutcome, attach_config_error, phidget_library_error, phidget_open_error

if TYPE_CHECKING:
    from marted.clock import Clock
    from marted.config import Config, GimbalConfig, ServoChannel

log = logging.getLogger(__name__)


def default_rcservo() -> Any:
    """A real Phidget22 RCServo channel (imported lazily)."""
    from Phidget22.Devices.RCServo import RCServo

    return RCServo()


class SlewAxis:
    """One servo's position estimate: straight-line motion toward the target at ``rate_dps``."""

    def __init__(self, rate_dps: float, position_deg: float = 0.0, t_s: float = 0.0) -> None:
        self.rate_dps = rate_dps
        self._from_deg = position_deg
        self.target_deg = position_deg
        self._t_s = t_s

    def position_deg(self, t_s: float) -> float:
        dt_s = max(0.0, t_s - self._t_s)
        gap = self.target_deg - self._from_deg
        step = self.rate_dps * dt_s
        return self.target_deg if abs(gap) <= step else self._from_deg + math.copysign(step, gap)

    def set_target(self, t_s: float, target_deg: float) -> None:
        self._from_deg = self.position_deg(t_s)
        self._t_s = t_s
        self.target_deg = target_deg

    def time_to_target_s(self, t_s: float) -> float:
        return abs(self.target_deg - self.position_deg(t_s)) / self.rate_dps


@dataclass
class _Axis:
    name: str
    cfg: ServoChannel
    model: SlewAxis
    channel: Any = None
    attached: bool = False
    sent_deg: float = math.nan  # last angle sent (deg about level)
    failures: int = 0
    outcome: AttachOutcome = field(default_factory=AttachOutcome)


class PhidgetGimbal:
    """Roll (outer) and pitch (inner) servos of the SPT200TR mount behind the Gimbal seam."""

    def __init__(self, config: Config, clock: Clock, *,
                 channel_factory: Callable[[], Any] | None = None) -> None:
        self._cfg: GimbalConfig = config.gimbal
        self._clock = clock
        self._factory = channel_factory or default_rcservo
        now = clock.now_s()
        self._axes = (_Axis("roll", self._cfg.roll, SlewAxis(self._cfg.rate_dps, 0.0, now)),
                      _Axis("pitch", self._cfg.pitch, SlewAxis(self._cfg.rate_dps, 0.0, now)))
        self._loop: asyncio.AbstractEventLoop | None = None
        self.detaches = 0

    # --- library-thread handlers --------------------------------------------------------------

    def _configure(self, axis: _Axis, ch: Any) -> None:
        """Apply every setting (runs in the attach handler, on the library thread)."""
        c = axis.cfg
        # Set the pulse limits in an order that never crosses the current pair.
        if c.min_pulse_us >= ch.getMaxPulseWidth():
            ch.setMaxPulseWidth(c.max_pulse_us)
            ch.setMinPulseWidth(c.min_pulse_us)
        else:
            ch.setMinPulseWidth(c.min_pulse_us)
            ch.setMaxPulseWidth(c.max_pulse_us)
        velocity = min(max(self._cfg.rate_dps, ch.getMinVelocityLimit()), ch.getMaxVelocityLimit())
        ch.setVelocityLimit(velocity)
        accel = min(max(self._cfg.accel_dps2, ch.getMinAcceleration()), ch.getMaxAcceleration())
        ch.setAcceleration(accel)
        angle = 0.0 if math.isnan(axis.sent_deg) else axis.sent_deg
        ch.setTargetPosition(self._position_of(axis, angle, ch))
        ch.setEngaged(True)
        axis.model.rate_dps = min(self._cfg.rate_dps, velocity)

    def _on_attach_factory(self, axis: _Axis) -> Callable[[Any], None]:
        def on_attach(ch: Any) -> None:
            outcome = axis.outcome
            try:
                self._configure(axis, ch)
            except Exception as err:
                outcome.finish(err)
                self._call(self._attach_failed, axis, err)
                return
            outcome.finish()
            self._call(self._attached_on_loop, axis)

        return on_attach

    def _on_detach_factory(self, axis: _Axis) -> Callable[[Any], None]:
        return lambda ch: self._call(self._detached_on_loop, axis)

    def _on_error_factory(self, axis: _Axis) -> Callable[[Any, int, str], None]:
        return lambda ch, code, description: self._call(self._error_on_loop, axis, int(code), str(description))

    def _on_sent_factory(self, axis: _Axis) -> Callable[[Any, int, str], None]:
        def on_sent(ch: Any, res: int, details: str) -> None:
            if res != 0:
                self._call(self._error_on_loop, axis, int(res), f"setTargetPosition failed: {details}")

        return on_sent

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    # --- loop-thread side ------------------------------------------------------------------------

    def _attached_on_loop(self, axis: _Axis) -> None:
        if not axis.attached and self.detaches:
            log.warning("gimbal %s servo attached again", axis.name)
        axis.attached = True

    def _attach_failed(self, axis: _Axis, err: BaseException) -> None:
        axis.failures += 1
        axis.attached = False  # not engaged: no target may be taken as reached
        log.error("gimbal %s servo attached but could not be configured: %s", axis.name, err)

    def _detached_on_loop(self, axis: _Axis) -> None:
        axis.attached = False
        self.detaches += 1
        log.error("gimbal %s servo detached during the run", axis.name)

    def _error_on_loop(self, axis: _Axis, code: int, description: str) -> None:
        axis.failures += 1
        log.warning("gimbal %s servo error %d: %s", axis.name, code, description)

    # --- helpers ---------------------------------------------------------------------------------

    def _clamp_deg(self, angle_deg: float) -> float:
        return min(self._cfg.travel_deg, max(-self._cfg.travel_deg, angle_deg))

    def _position_of(self, axis: _Axis, angle_deg: float, ch: Any) -> float:
        position = axis.cfg.centre_deg + axis.cfg.sign * angle_deg
        return float(min(max(position, ch.getMinPosition()), ch.getMaxPosition()))

    # --- the Gimbal protocol ---------------------------------------------------------------------

    async def start(self) -> None:
        if any(a.channel is not None for a in self._axes):
            return
        self._loop = asyncio.get_running_loop()
        opened: list[_Axis] = []
        try:
            for axis in self._axes:
                await self._open(axis)
                opened.append(axis)
        except BaseException:
            for axis in opened:
                await self._close(axis)
            raise
        now = self._clock.now_s()
        for axis in self._axes:
            axis.sent_deg = 0.0
            axis.model.set_target(now, 0.0)
        log.info("gimbal servos attached and engaged (roll ch %d, pitch ch %d)", self._cfg.roll.channel,
                 self._cfg.pitch.channel)

    async def _open(self, axis: _Axis) -> None:
        try:
            ch = self._factory()
        except (ImportError, OSError) as err:
            raise phidget_library_error("gimbal", err) from err
        try:
            if self._cfg.serial_number >= 0:
                ch.setDeviceSerialNumber(self._cfg.serial_number)
            if self._cfg.hub_port >= 0:
                ch.setHubPort(self._cfg.hub_port)
            ch.setChannel(axis.cfg.channel)
            ch.setOnAttachHandler(self._on_attach_factory(axis))
            ch.setOnDetachHandler(self._on_detach_factory(axis))
            ch.setOnErrorHandler(self._on_error_factory(axis))
        except OSError as err:
            raise phidget_library_error("gimbal", err) from err
        timeout_ms = self._cfg.attach_timeout_ms
        outcome = axis.outcome = AttachOutcome()

        def open_and_configure() -> bool:
            ch.openWaitForAttachment(timeout_ms)
            return outcome.wait(timeout_ms / 1000.0)

        try:
            finished = await run_blocking(open_and_configure, f"phidget-servo-{axis.name}")
        except OSError as err:
            raise phidget_library_error("gimbal", err) from err
        except Exception as err:  # PhidgetException
            with contextlib.suppress(Exception):
                ch.close()
            code = getattr(err, "code", None)
            raise phidget_open_error("gimbal", f"RCServo channel {axis.cfg.channel} ({axis.name})",
                                     code if isinstance(code, int) else None, err,
                                     self._cfg.serial_number, timeout_ms) from err
        failed = attach_config_error("gimbal", f"the {axis.name} servo (RCServo channel {axis.cfg.channel})",
                                     outcome, finished)
        if failed is not None:
            with contextlib.suppress(Exception):
                await run_blocking(ch.close, f"phidget-servo-{axis.name}-close")
            raise failed from outcome.error
        axis.channel = ch
        axis.attached = True

    async def _close(self, axis: _Axis) -> None:
        ch, axis.channel = axis.channel, None
        axis.attached = False
        if ch is not None:
            with contextlib.suppress(Exception):
                # Closing disengages the servo: the mount goes limp, which is safe for it.
                await run_blocking(ch.close, f"phidget-servo-{axis.name}-close")

    async def stop(self) -> None:
        for axis in self._axes:
            await self._close(axis)
        self._loop = None

    async def set_target(self, roll_rad: float, pitch_rad: float) -> None:
        for name, value in (("roll_rad", roll_rad), ("pitch_rad", pitch_rad)):
            if not math.isfinite(value):
                raise ValueError(f"gimbal target {name} must be finite (got {value!r})")
        if any(a.channel is None for a in self._axes):
            raise DeviceError("gimbal", "set_target() before start()")
        detached = [a.name for a in self._axes if not a.attached]
        if detached:
            raise DeviceDetached("gimbal", f"{' and '.join(detached)} servo detached: the daemon must go safe")
        now = self._clock.now_s()
        for axis, angle_rad in zip(self._axes, (roll_rad, pitch_rad), strict=True):
            angle_deg = self._clamp_deg(math.degrees(angle_rad))
            if not math.isnan(axis.sent_deg) and abs(angle_deg - axis.sent_deg) < self._cfg.deadband_deg:
                continue  # inside the servo deadband: sending would only make it buzz
            position = self._position_of(axis, angle_deg, axis.channel)
            try:
                axis.channel.setTargetPosition_async(position, self._on_sent_factory(axis))
            except Exception as err:
                raise DeviceError("gimbal", f"{axis.name} servo: cannot set the target ({err})") from err
            axis.sent_deg = angle_deg
            axis.model.set_target(now, angle_deg)

    def state(self) -> GimbalState:
        now = self._clock.now_s()
        roll, pitch = self._axes
        return GimbalState(
            t_s=now,
            roll_rad=math.radians(roll.model.position_deg(now)),
            pitch_rad=math.radians(pitch.model.position_deg(now)),
            target_roll_rad=math.radians(roll.model.target_deg),
            target_pitch_rad=math.radians(pitch.model.target_deg),
        )

    async def park(self) -> None:
        """Level both axes and wait (by the slew model) until they are there."""
        await self.set_target(0.0, 0.0)
        now = self._clock.now_s()
        await asyncio.sleep(max(a.model.time_to_target_s(now) for a in self._axes))

    @property
    def failures(self) -> int:
        return sum(a.failures for a in self._axes)
