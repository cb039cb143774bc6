"""The Phidgets 1044 IMU through Phidget22 Spatial: :class:`PhidgetImu` implements :class:`marted.hal.Imu`.

Phidget22 calls the data, attach, detach and error handlers on its own thread. Each handler only
copies its arguments and hands them to the event loop with ``loop.call_soon_threadsafe``; the
loop side stamps the sample and puts it on an unbounded queue, so no sample is ever dropped (a
backlog beyond ``imu.backlog_warn_samples`` is counted and logged: the reader is too slow).

Sample times come from the device timestamp (ms since the channel opened), mapped onto the
shared clock by :class:`DeviceClock`. ``openWaitForAttachment`` and ``zeroGyro`` block and run
in a thread. A detach during a run is queued behind the samples already received: ``read()``
hands those out, then raises :class:`DeviceDetached` until the device attaches again. The
channel is configured in the attach handler (Phidget22 resets settings on every attach). A
failure there fails ``start()`` with the library's reason (the device would otherwise stream at
its 256 ms default); during a run it counts as a detach. Samples the library drops
(``EEPHIDGET_OVERRUN`` error events) are counted in :meth:`PhidgetImu.stats`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from marted.clock import within
from marted.errors import DeviceDetached, DeviceError, DeviceNotFound, DeviceTimeout
from marted.messages import ImuSample

from ..blocking import run_blocking

if TYPE_CHECKING:
    from marted.clock import Clock
    from marted.config import Config

log = logging.getLogger(__name__)

EPHIDGET_TIMEOUT = 3
EPHIDGET_ACCESS = 7
EPHIDGET_BUSY = 9
EEPHIDGET_OVERRUN = 4098
EEPHIDGET_PACKETLOST = 4099
EEPHIDGET_SATURATION = 4105

UDEV_RULE = "systemd/99-marted-phidgets.rules"
LIBUSB_FIX = "install the system USB library: `apt-get install libusb-1.0-0`"


def phidget_library_error(device: str, err: BaseException) -> DeviceNotFound:
    """The error for a Phidget22 library that cannot be loaded (no wheel, no libusb)."""
    if isinstance(err, ImportError):
        return DeviceNotFound(device, f"the Phidget22 Python library is missing ({err}): `pip install phidget22`")
    return DeviceNotFound(device, f"the Phidget22 library cannot load ({err}): {LIBUSB_FIX}")


def phidget_open_error(device: str, what: str, code: int | None, err: BaseException, serial: int,
                       timeout_ms: int) -> DeviceError:
    """Translate a failed ``openWaitForAttachment`` into marted's error, naming the fix."""
    which = "any serial number" if serial < 0 else f"serial {serial}"
    if code == EPHIDGET_TIMEOUT:
        return DeviceNotFound(
            device,
            f"no {what} ({which}) attached within {timeout_ms} ms: plug it in, check the udev rule "
            f"({UDEV_RULE}: vendor 06c2, group plugdev, 0660) and that the service user is in plugdev, "
            f"and check the serial_number in the config",
        )
    if code in (EPHIDGET_ACCESS, EPHIDGET_BUSY):
        return DeviceNotFound(device, f"{what} ({which}) is present but not accessible ({err}): install the "
                                      f"udev rule {UDEV_RULE} and close other programs using it")
    return DeviceError(device, f"cannot open {what} ({which}): {err}")


class AttachOutcome:
    """What the attach handler made of one attach, readable from any thread.

    Phidget22 runs the attach handler on its own thread during ``openWaitForAttachment``; the
    opening side waits for :meth:`wait` after the open returns and fails if configuring failed.
    """

    def __init__(self) -> None:
        self._done = threading.Event()
        self.error: BaseException | None = None

    def finish(self, error: BaseException | None = None) -> None:
        self.error = error
        self._done.set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)


def attach_config_error(device: str, what: str, outcome: AttachOutcome, finished: bool) -> DeviceError | None:
    """The start failure for an attach whose configuration failed (or never finished)."""
    if not finished:
        return DeviceError(device, f"{what} attached but its attach handler did not finish configuring it")
    if outcome.error is not None:
        reason = (str(outcome.error).splitlines() or [type(outcome.error).__name__])[0]
        return DeviceError(device, f"{what} attached but could not be configured ({reason}): "
                                   "check its cable and its settings in the config")
    return None


def _exception_code(err: BaseException) -> int | None:
    code = getattr(err, "code", None)
    return code if isinstance(code, int) else None


def default_spatial() -> Any:
    """A real Phidget22 Spatial channel (imported here: a machine without the SDK never imports it)."""
    from Phidget22.Devices.Spatial import Spatial

    return Spatial()


class DeviceClock:
    """Maps a device clock (seconds since open) onto the host clock.

    ``offset = host - device`` is estimated as the smallest offset seen: every sample arrives
    late by some latency, never early, so the minimum is the least-delayed one. The estimate may
    rise by ``drift`` (fractional rate, 2e-4 = 200 ppm) of the elapsed device time so a device
    crystal that runs fast is still followed. A device clock that goes backwards (re-attach)
    re-anchors. Results never decrease.
    """

    def __init__(self, drift: float = 2e-4) -> None:
        self._drift = drift
        self._offset_s: float | None = None
        self._last_device_s = -math.inf
        self._last_t_s = -math.inf

    def to_host(self, device_s: float, arrival_s: float) -> float:
        if self._offset_s is None or device_s < self._last_device_s:
            self._offset_s = arrival_s - device_s
        else:
            allowed = self._offset_s + self._drift * (device_s - self._last_device_s)
            self._offset_s = min(allowed, arrival_s - device_s)
        self._last_device_s = device_s
        self._last_t_s = max(self._last_t_s, device_s + self._offset_s)
        return self._last_t_s


@dataclass(frozen=True, slots=True)
class ImuStats:
    samples: int
    backlog_peak: int
    backlog_overflows: int
    packets_lost: int
    saturations: int
    detaches: int
    errors: int
    invalid: int  # samples with a non-finite value: counted, never handed on
    overruns: int  # EEPHIDGET_OVERRUN events: the library dropped samples it could not deliver
    config_failures: int  # attaches whose configuration failed


class _Detached:
    """Queue marker: the device went away after the samples queued before it."""

    def __init__(self, reason: str = "the 1044 detached during the run (USB cable or hub)") -> None:
        self.reason = reason


class PhidgetImu:
    """Phidgets 1044 PhidgetSpatial Precision 3/3/3 behind the :class:`marted.hal.Imu` seam."""

    def __init__(self, config: Config, clock: Clock, *,
                 channel_factory: Callable[[], Any] | None = None) -> None:
        self._cfg = config.imu
        self._clock = clock
        self._factory = channel_factory or default_spatial
        self.data_interval_ms = config.imu.data_interval_ms
        self._channel: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue[ImuSample | _Detached] = asyncio.Queue()
        self._device_clock = DeviceClock()
        self._attached = False
        self._detached_pending = False
        self._samples = 0
        self._backlog_peak = 0
        self._overflows = 0
        self._packets_lost = 0
        self._saturations = 0
        self._detaches = 0
        self._errors = 0
        self._invalid = 0
        self._overruns = 0
        self._config_failures = 0
        self._attach_outcome = AttachOutcome()

    # --- library-thread handlers: copy, hand over, return -----------------------------------

    def _on_attach(self, ch: Any) -> None:
        # Phidget22 resets channel settings on every attach: apply them here (the documented place).
        outcome = self._attach_outcome
        try:
            interval = max(self._cfg.data_interval_ms, math.ceil(ch.getMinDataInterval()))
            ch.setDataInterval(interval)
            interval = round(ch.getDataInterval())
        except Exception as err:  # the PhidgetException would otherwise die on the library thread
            outcome.finish(err)
            self._call(self._attach_failed, err)
            return
        outcome.finish()
        self._call(self._attached_on_loop, interval)

    def _on_detach(self, ch: Any) -> None:
        self._call(self._detached_on_loop)

    def _on_error(self, ch: Any, code: int, description: str) -> None:
        self._call(self._error_on_loop, int(code), str(description))

    def _on_data(self, ch: Any, acceleration: Any, angular_rate: Any, magnetic_field: Any,
                 timestamp: float) -> None:
        # Arrival is stamped here, not when the loop gets to it: the loop may be busy.
        arrival_s = self._clock.now_s()
        accel = (float(acceleration[0]), float(acceleration[1]), float(acceleration[2]))
        gyro = (float(angular_rate[0]), float(angular_rate[1]), float(angular_rate[2]))
        self._call(self._sample_on_loop, accel, gyro, float(timestamp), arrival_s)

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop has closed: the run is over
            loop.call_soon_threadsafe(fn, *args)

    # --- loop-thread side ---------------------------------------------------------------------

    def _attached_on_loop(self, interval_ms: int) -> None:
        if interval_ms != self._cfg.data_interval_ms:
            log.info("imu data interval %d ms (asked %d ms, device limits apply)", interval_ms,
                     self._cfg.data_interval_ms)
        self.data_interval_ms = interval_ms
        if not self._attached and self._detaches:
            log.warning("imu attached again")
        self._attached = True

    def _attach_failed(self, err: BaseException) -> None:
        self._errors += 1
        self._config_failures += 1
        log.error("imu attached but could not be configured: %s", err)
        if self._channel is not None and self._attached:
            # A re-attach during the run: unconfigured, the device is as good as gone.
            self._attached = False
            self._detaches += 1
            self._queue.put_nowait(_Detached(f"the 1044 attached again but could not be configured ({err})"))

    def _detached_on_loop(self) -> None:
        self._attached = False
        self._detaches += 1
        log.error("imu detached during the run")
        self._queue.put_nowait(_Detached())

    def _error_on_loop(self, code: int, description: str) -> None:
        self._errors += 1
        if code == EEPHIDGET_PACKETLOST:
            self._packets_lost += 1
        elif code == EEPHIDGET_OVERRUN:
            self._overruns += 1
        elif code == EEPHIDGET_SATURATION:
            self._saturations += 1
        log.warning("imu error event %d: %s", code, description)

    def _sample_on_loop(self, accel: tuple[float, float, float], gyro: tuple[float, float, float],
                        device_t_ms: float, arrival_s: float) -> None:
        if not all(math.isfinite(v) for v in (*accel, *gyro, device_t_ms)):
            self._invalid += 1  # never hand a NaN to the AHRS; the sample is counted, not used
            log.warning("imu sample with a non-finite value dropped: %s %s %s", accel, gyro, device_t_ms)
            return
        t_s = self._device_clock.to_host(device_t_ms / 1000.0, arrival_s)
        self._queue.put_nowait(ImuSample(t_s=t_s, device_t_ms=device_t_ms, accel_g=accel, gyro_dps=gyro))
        self._samples += 1
        backlog = self._queue.qsize()
        if backlog > self._backlog_peak:
            self._backlog_peak = backlog
        if backlog > self._cfg.backlog_warn_samples:
            if self._overflows == 0:
                log.warning("imu backlog above %d samples: the reader is too slow (nothing is dropped)",
                            self._cfg.backlog_warn_samples)
            self._overflows += 1

    # --- the Imu protocol -----------------------------------------------------------------------

    async def start(self) -> None:
        if self._channel is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        try:
            ch = self._factory()
        except (ImportError, OSError) as err:
            raise phidget_library_error("imu", err) from err
        try:
            if self._cfg.serial_number >= 0:
                ch.setDeviceSerialNumber(self._cfg.serial_number)
            if self._cfg.hub_port >= 0:
                ch.setHubPort(self._cfg.hub_port)
            ch.setOnAttachHandler(self._on_attach)
            ch.setOnDetachHandler(self._on_detach)
            ch.setOnErrorHandler(self._on_error)
            ch.setOnSpatialDataHandler(self._on_data)
        except OSError as err:
            raise phidget_library_error("imu", err) from err
        timeout_ms = self._cfg.attach_timeout_ms
        outcome = self._attach_outcome = AttachOutcome()

        def open_and_configure() -> bool:
            ch.openWaitForAttachment(timeout_ms)
            return outcome.wait(timeout_ms / 1000.0)

        try:
            finished = await run_blocking(open_and_configure, "phidget-imu-open")
        except OSError as err:
            raise phidget_library_error("imu", err) from err
        except Exception as err:  # PhidgetException (the vendor type is imported lazily)
            with contextlib.suppress(Exception):
                ch.close()
            raise phidget_open_error("imu", "Phidget Spatial (1044)", _exception_code(err), err,
                                     self._cfg.serial_number, timeout_ms) from err
        failed = attach_config_error("imu", "the Phidget Spatial (1044)", outcome, finished)
        if failed is not None:
            with contextlib.suppress(Exception):
                await run_blocking(ch.close, "phidget-imu-close")
            raise failed from outcome.error
        self._channel = ch
        self._attached = True
        log.info("imu attached, data interval %d ms", self.data_interval_ms)

    async def stop(self) -> None:
        ch, self._channel = self._channel, None
        if ch is not None:
            with contextlib.suppress(Exception):
                await run_blocking(ch.close, "phidget-imu-close")
        self._attached = False
        self._loop = None

    async def read(self) -> ImuSample:
        if self._channel is None:
            raise DeviceError("imu", "read() before start()")
        if self._queue.empty() and not self._attached:
            raise DeviceDetached("imu", "the 1044 is detached (USB cable or hub): the daemon must go safe")
        timeout_s = max(self._cfg.stale_after_ms, 5 * self.data_interval_ms) / 1000.0
        try:
            item = await within(self._queue.get(), timeout_s)
        except TimeoutError as err:
            raise DeviceTimeout("imu", f"no sample for {timeout_s * 1000:.0f} ms "
                                       f"(data interval {self.data_interval_ms} ms)") from err
        if isinstance(item, _Detached):
            raise DeviceDetached("imu", f"{item.reason}: the daemon must go safe")
        return item

    async def zero_gyro(self) -> None:
        if self._channel is None or not self._attached:
            raise DeviceDetached("imu", "cannot zero the gyro: the 1044 is not attached")
        ch = self._channel
        try:
            await run_blocking(ch.zeroGyro, "phidget-imu-zero")
        except Exception as err:
            raise DeviceError("imu", f"zeroGyro failed: {err}") from err
        # The device averages for about 2 s (hardware.md s.4); the rover must stay still meanwhile.
        await asyncio.sleep(self._cfg.zero_gyro_ms / 1000.0)
        if not self._attached:
            raise DeviceDetached("imu", "the 1044 detached while zeroing the gyro")

    def stats(self) -> ImuStats:
        return ImuStats(self._samples, self._backlog_peak, self._overflows, self._packets_lost,
                        self._saturations, self._detaches, self._errors, self._invalid, self._overruns,
                        self._config_failures)
