"""Gyro zeroing on the rover: the one procedure of ``marted zero-gyro`` and the daemon.

:func:`run_zeroing` checks that the rover is still (a pre-check over ``PRECHECK_S``), lets the
device zero its gyro (thesis section 2.3.1), averages the zeroing window and calibrates gravity
(:mod:`marted.attitude.zeroing`). A rover that is not still, or a window without enough valid
samples, is waited for and tried again up to ``attempts`` times; the device is never zeroed
while the pre-check fails. The samples come through a :class:`ZeroingIo`: :class:`ImuZeroingIo`
reads a started IMU directly (the CLI); the daemon hands over the samples its attitude task reads.
"""

from __future__ import annotations

import asyncio
import math
from typing import TYPE_CHECKING, Protocol

import structlog

from marted.attitude.ahrs import check_sample
from marted.attitude.zeroing import (
    MIN_SAMPLES,
    PRECHECK_S,
    Calibration,
    RoverMoving,
    ZeroingError,
    calibrate,
    precheck_problem,
    window_stats,
)

if TYPE_CHECKING:
    from marted.clock import Clock
    from marted.config import AttitudeConfig
    from marted.hal import Imu
    from marted.messages import ImuSample

log = structlog.get_logger(__name__)


class ZeroingIo(Protocol):
    """What the procedure needs from the rover."""

    async def collect(self, window_s: float) -> list[ImuSample]:
        """Valid and invalid samples spanning ``window_s`` from now."""
        ...

    async def zero_device(self) -> None:
        """The device's own gyro zeroing (device errors pass through)."""
        ...

    async def wait(self, duration_s: float) -> None: ...

    def now_s(self) -> float: ...


async def run_zeroing(io: ZeroingIo, cfg: AttitudeConfig, *, attempts: int = 1, retry_s: float = 0.0,
                      device_zero: bool = True) -> Calibration:
    """Pre-check, device zeroing, window, calibration; retried while the rover is not still.

    After ``attempts`` failures raises :class:`RoverMoving` (the last failure was motion) or
    :class:`ZeroingError` (too few valid samples), with the last reason. Device errors
    (DeviceDetached, DeviceTimeout) pass through at once.
    """
    if attempts < 1 or not (math.isfinite(retry_s) and retry_s >= 0.0):
        raise ValueError(f"need attempts >= 1 and a finite retry_s >= 0 (got {attempts}, {retry_s})")
    problem = ""
    moving = False
    for attempt in range(1, attempts + 1):
        if attempt > 1:
            log.warning("zeroing_retry", attempt=attempt, attempts=attempts, reason=problem)
            await io.wait(retry_s)
        try:
            problem = precheck_problem(window_stats(await io.collect(PRECHECK_S)), cfg)
        except ZeroingError as err:  # too few valid samples (NaN, rejected)
            problem, moving = str(err), False
            continue
        if problem:
            moving = True
            continue
        if device_zero:
            await io.zero_device()
        window = await io.collect(cfg.zeroing_window_s)
        try:
            return calibrate(window, cfg, io.now_s(), device_zeroed=device_zero)
        except RoverMoving as err:
            problem, moving = err.reason, True
        except ZeroingError as err:
            problem, moving = str(err), False
    if moving:
        raise RoverMoving(problem, attempts)
    raise ZeroingError(problem if attempts == 1 else f"gyro zeroing failed {attempts} times: {problem}")


class ImuZeroingIo:
    """A started :class:`~marted.hal.Imu` read directly (nothing else may read it meanwhile).

    Samples stamped before a collection starts are a backlog (queued while waiting) and are
    skipped, as are those up to the end of the device zeroing: they still carry the old bias.
    """

    def __init__(self, imu: Imu, clock: Clock) -> None:
        self.imu = imu
        self.clock = clock
        self._zeroed_s: float | None = None

    def now_s(self) -> float:
        return self.clock.now_s()

    async def wait(self, duration_s: float) -> None:
        await asyncio.sleep(duration_s)

    async def zero_device(self) -> None:
        await self.imu.zero_gyro()
        self._zeroed_s = self.clock.now_s()

    async def collect(self, window_s: float) -> list[ImuSample]:
        """Samples until their device timestamps span ``window_s`` (bounded by a count too)."""
        start_s = self.clock.now_s()
        zeroed_s, self._zeroed_s = self._zeroed_s, None
        interval_ms = self.imu.data_interval_ms
        expected = max(MIN_SAMPLES, math.ceil(window_s * 1000.0 / interval_ms))
        samples: list[ImuSample] = []
        first_t: float | None = None
        skipped = 0
        while len(samples) < 2 * expected + 10 and skipped < 100 * expected:
            s = await self.imu.read()
            if s.t_s < start_s or (zeroed_s is not None and s.t_s <= zeroed_s):
                skipped += 1
                continue
            samples.append(s)
            if not check_sample(s):
                if first_t is None:
                    first_t = s.device_t_ms
                elif s.device_t_ms - first_t >= window_s * 1000.0 - 0.5 * interval_ms:
                    break
        return samples
