"""Phidget22 drivers: the no-device and no-libusb paths against the real library; the data path
with the library's handler calls made by fake channels from their own threads.

The fakes implement the part of the Phidget22 channel API the drivers use and call the registered
handlers from another thread, as libphidget22 does (attach during ``openWaitForAttachment``).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.phidget.imu import DeviceClock, PhidgetImu
from marted.drivers.phidget.servo import PhidgetGimbal, SlewAxis
from marted.errors import DeviceDetached, DeviceError, DeviceNotFound, DeviceTimeout
from marted.hal import Gimbal, Imu

ROOT = Path(__file__).resolve().parents[2]


class PhidgetError(Exception):
    """Stands in for PhidgetException: the drivers read only ``code``."""

    def __init__(self, code: int, description: str) -> None:
        super().__init__(description)
        self.code = code


class FakeChannel:
    """Handler registry and attach/detach from a library-like thread."""

    def __init__(self, present: bool = True) -> None:
        self.present = present
        self.handlers: dict[str, Any] = {}
        self.calls: list[tuple[str, Any]] = []
        self.closed = False
        self.serial = -1
        self.hub_port = -1
        self.channel = -1

    def setDeviceSerialNumber(self, n: int) -> None:
        self.serial = n

    def setHubPort(self, n: int) -> None:
        self.hub_port = n

    def setChannel(self, n: int) -> None:
        self.channel = n

    def setOnAttachHandler(self, h: Any) -> None:
        self.handlers["attach"] = h

    def setOnDetachHandler(self, h: Any) -> None:
        self.handlers["detach"] = h

    def setOnErrorHandler(self, h: Any) -> None:
        self.handlers["error"] = h

    def _in_thread(self, fn: Any, *args: Any) -> None:
        t = threading.Thread(target=fn, args=args, name="PhidgetThread-fake")
        t.start()
        t.join()

    def openWaitForAttachment(self, timeout_ms: int) -> None:
        if not self.present:
            raise PhidgetError(3, "Timed Out")
        self._in_thread(self.handlers["attach"], self)

    def detach(self) -> None:
        self._in_thread(self.handlers["detach"], self)

    def reattach(self) -> None:
        self._in_thread(self.handlers["attach"], self)

    def error_event(self, code: int, text: str) -> None:
        self._in_thread(self.handlers["error"], self, code, text)

    def close(self) -> None:
        self.closed = True


class FakeSpatial(FakeChannel):
    def __init__(self, min_interval_ms: float = 4.0, present: bool = True) -> None:
        super().__init__(present)
        self.min_interval_ms = min_interval_ms
        self.interval_ms = 256.0  # the 1044's power-on default; attach must change it
        self.zeroed = 0

    def setOnSpatialDataHandler(self, h: Any) -> None:
        self.handlers["data"] = h

    def getMinDataInterval(self) -> float:
        return self.min_interval_ms

    def setDataInterval(self, ms: int) -> None:
        if ms < self.min_interval_ms:
            raise PhidgetError(21, "Value Invalid")
        self.interval_ms = float(ms)

    def getDataInterval(self) -> float:
        return self.interval_ms

    def zeroGyro(self) -> None:
        self.zeroed += 1

    def _samples(self, n: int, t0_ms: float) -> list[tuple[Any, ...]]:
        return [((0.01 * i, -0.02, -1.0), (0.1, -0.2, 1.5 + 0.001 * i), (0.2, 0.0, 0.4),
                 t0_ms + i * self.interval_ms) for i in range(n)]

    def emit(self, n: int, t0_ms: float = 0.0) -> list[tuple[Any, ...]]:
        """Send ``n`` samples at once from a library-like thread (and wait for it)."""
        sent = self._samples(n, t0_ms)

        def run() -> None:
            for acc, gyro, mag, ts in sent:
                self.handlers["data"](self, list(acc), list(gyro), list(mag), ts)

        self._in_thread(run)
        return sent

    def stream(self, n: int, per_packet: int = 4) -> tuple[list[tuple[Any, ...]], threading.Thread]:
        """Send ``n`` samples in real time from a library thread, ``per_packet`` per USB packet."""
        sent = self._samples(n, 0.0)

        def run() -> None:
            start = time.monotonic()
            for k in range(0, n, per_packet):
                packet = sent[k:k + per_packet]
                # A packet leaves the device once its last sample is measured.
                due = start + packet[-1][3] / 1000.0
                time.sleep(max(0.0, due - time.monotonic()))
                for acc, gyro, mag, ts in packet:
                    self.handlers["data"](self, list(acc), list(gyro), list(mag), ts)

        thread = threading.Thread(target=run, name="PhidgetThread-fake-stream")
        thread.start()
        return sent, thread


class FakeRCServo(FakeChannel):
    def __init__(self, present: bool = True) -> None:
        super().__init__(present)
        self.min_pulse, self.max_pulse = 544.0, 2400.0
        self.velocity_limit = 1900.0
        self.acceleration = 3800.0
        self.engaged = False
        self.target: float | None = None
        self.async_targets: list[float] = []

    def getMaxPulseWidth(self) -> float:
        return self.max_pulse

    def setMinPulseWidth(self, v: float) -> None:
        if v >= self.max_pulse:
            raise PhidgetError(21, "min >= max")
        self.min_pulse = v

    def setMaxPulseWidth(self, v: float) -> None:
        if v <= self.min_pulse:
            raise PhidgetError(21, "max <= min")
        self.max_pulse = v

    def getMinVelocityLimit(self) -> float:
        return 0.0

    def getMaxVelocityLimit(self) -> float:
        return 1900.0

    def setVelocityLimit(self, v: float) -> None:
        self.velocity_limit = v

    def getMinAcceleration(self) -> float:
        return 0.1

    def getMaxAcceleration(self) -> float:
        return 3800.0

    def setAcceleration(self, v: float) -> None:
        self.acceleration = v

    def getMinPosition(self) -> float:
        return 0.0

    def getMaxPosition(self) -> float:
        return 180.0

    def setTargetPosition(self, p: float) -> None:
        self.target = p

    def setTargetPosition_async(self, p: float, handler: Any) -> None:
        self.target = p
        self.async_targets.append(p)
        self._in_thread(handler, self, 0, "")

    def setEngaged(self, e: bool) -> None:
        self.engaged = e


def imu_config(**imu: object) -> Config:
    updates: dict[str, object] = {"data_interval_ms": 16, "attach_timeout_ms": 100, "stale_after_ms": 100,
                                  "zero_gyro_ms": 10}
    updates.update(imu)
    return Config().with_updates(imu=updates)


# --- the real library, no device -----------------------------------------------------------------


async def test_imu_without_a_device_fails_naming_the_fix_real_library() -> None:
    imu = PhidgetImu(imu_config(attach_timeout_ms=100), LoopClock(asyncio.get_running_loop()))
    with pytest.raises(DeviceNotFound) as info:
        await imu.start()
    text = str(info.value)
    assert text.startswith("imu: no Phidget Spatial (1044) (any serial number) attached within 100 ms: plug it in")
    assert "systemd/99-marted-phidgets.rules" in text and "plugdev" in text
    assert info.value.device == "imu"
    await imu.stop()


async def test_gimbal_without_a_device_fails_naming_the_fix_real_library() -> None:
    config = Config().with_updates(gimbal={"attach_timeout_ms": 100, "serial_number": 4242})
    gimbal = PhidgetGimbal(config, LoopClock(asyncio.get_running_loop()))
    with pytest.raises(DeviceNotFound, match=r"gimbal: no RCServo channel 0 \(roll\) \(serial 4242\) attached "
                                             r"within 100 ms: plug it in, check the udev rule"):
        await gimbal.start()
    await gimbal.stop()


def test_without_libusb_the_error_names_apt_get_real_library(tmp_path: Path) -> None:
    # A libusb-1.0.so.0 that is not a library, found first: libphidget22 cannot load, as on a
    # machine without the Debian package.
    (tmp_path / "libusb-1.0.so.0").write_bytes(b"")
    script = (
        "import asyncio\n"
        "from marted.clock import LoopClock\n"
        "from marted.config import Config\n"
        "from marted.drivers.phidget.imu import PhidgetImu\n"
        "from marted.errors import DeviceNotFound\n"
        "async def main():\n"
        "    imu = PhidgetImu(Config(), LoopClock(asyncio.get_running_loop()))\n"
        "    try:\n"
        "        await imu.start()\n"
        "    except DeviceNotFound as err:\n"
        "        print('ERROR', err)\n"
        "asyncio.run(main())\n"
    )
    env = dict(os.environ, LD_LIBRARY_PATH=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=30)
    line = next((x for x in out.stdout.splitlines() if x.startswith("ERROR")), out.stdout + out.stderr)
    assert line.startswith("ERROR imu: the Phidget22 library cannot load (")
    assert "libusb-1.0.so.0" in line
    assert line.endswith("install the system USB library: `apt-get install libusb-1.0-0`")


# --- the IMU data path, fake channel ----------------------------------------------------------------


async def start_fake_imu(**imu: object) -> tuple[PhidgetImu, FakeSpatial]:
    fake = FakeSpatial(min_interval_ms=imu.pop("min_interval_ms", 4.0))  # type: ignore[arg-type]
    driver = PhidgetImu(imu_config(**imu), LoopClock(asyncio.get_running_loop()), channel_factory=lambda: fake)
    await driver.start()
    return driver, fake


async def test_imu_samples_arrive_in_order_with_device_timestamps_none_dropped() -> None:
    imu, fake = await start_fake_imu(serial_number=331234, data_interval_ms=2, min_interval_ms=1.0,
                                     backlog_warn_samples=100)
    try:
        assert isinstance(imu, Imu)
        assert (fake.serial, fake.interval_ms, imu.data_interval_ms) == (331234, 2.0, 2)
        sent, thread = fake.stream(400, per_packet=4)  # 0.8 s of data, 4 samples a USB packet
        await asyncio.sleep(0.5)  # a slow reader: the backlog grows, nothing is dropped
        got = [await imu.read() for _ in range(400)]
        thread.join()
        assert [s.device_t_ms for s in got] == [x[3] for x in sent]
        assert [s.accel_g for s in got] == [x[0] for x in sent]
        assert [s.gyro_dps for s in got] == [x[1] for x in sent]
        # Host times follow the device clock, not the packet arrivals: 2 ms apart within jitter.
        steps = [b.t_s - a.t_s for a, b in itertools.pairwise(got)]
        assert min(steps) >= 0.0
        assert got[-1].t_s - got[0].t_s == pytest.approx(399 * 0.002, abs=0.01)
        inside_packets = [st for i, st in enumerate(steps) if (i + 1) % 4]
        assert sorted(inside_packets)[len(inside_packets) // 2] == pytest.approx(0.002, abs=1e-6)
        stats = imu.stats()
        assert stats.samples == 400 and stats.backlog_peak > 200 and stats.backlog_overflows > 100
    finally:
        await imu.stop()
    assert fake.closed


async def test_imu_interval_is_raised_to_the_device_minimum() -> None:
    imu, fake = await start_fake_imu(data_interval_ms=2, min_interval_ms=4.0)
    try:
        assert fake.interval_ms == 4.0 and imu.data_interval_ms == 4
    finally:
        await imu.stop()


async def test_imu_detach_during_a_run_raises_after_the_queued_samples_then_recovers() -> None:
    imu, fake = await start_fake_imu()
    try:
        fake.emit(5)
        fake.detach()
        got = [await imu.read() for _ in range(5)]
        assert [s.device_t_ms for s in got] == [0.0, 16.0, 32.0, 48.0, 64.0]
        with pytest.raises(DeviceDetached, match="imu: the 1044 detached during the run"):
            await imu.read()
        with pytest.raises(DeviceDetached, match="imu: the 1044 is detached"):
            await imu.read()
        with pytest.raises(DeviceDetached, match="cannot zero the gyro"):
            await imu.zero_gyro()
        fake.interval_ms = 256.0  # the device forgot its settings
        fake.reattach()
        await asyncio.sleep(0)
        assert fake.interval_ms == 16.0
        fake.emit(3, t0_ms=0.0)  # its clock restarted with the new attach
        got = [await imu.read() for _ in range(3)]
        assert [s.device_t_ms for s in got] == [0.0, 16.0, 32.0]
        assert got[0].t_s >= 0.0
        assert imu.stats().detaches == 1
    finally:
        await imu.stop()


async def test_imu_silence_times_out() -> None:
    imu, _fake = await start_fake_imu(stale_after_ms=50, data_interval_ms=8)
    try:
        with pytest.raises(DeviceTimeout, match=r"imu: no sample for 50 ms \(data interval 8 ms\)"):
            await imu.read()
    finally:
        await imu.stop()


async def test_imu_zero_gyro_and_error_events() -> None:
    imu, fake = await start_fake_imu()
    try:
        await imu.zero_gyro()
        assert fake.zeroed == 1
        fake.error_event(4099, "Packet lost")
        fake.error_event(4105, "Saturation")
        await asyncio.sleep(0)
        s = imu.stats()
        assert (s.packets_lost, s.saturations, s.errors) == (1, 1, 2)
    finally:
        await imu.stop()


async def test_imu_non_finite_samples_are_counted_not_passed_on() -> None:
    imu, fake = await start_fake_imu()
    try:
        fake.handlers["data"](fake, [math.nan, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0)
        fake.emit(1, t0_ms=16.0)
        sample = await imu.read()
        assert sample.device_t_ms == 16.0
        assert imu.stats().invalid == 1
    finally:
        await imu.stop()


async def test_imu_read_before_start() -> None:
    imu = PhidgetImu(imu_config(), LoopClock(asyncio.get_running_loop()), channel_factory=FakeSpatial)
    with pytest.raises(Exception, match=r"imu: read\(\) before start\(\)"):
        await imu.read()


def test_device_clock_takes_the_least_delayed_sample_and_reanchors() -> None:
    clock = DeviceClock(drift=0.0)
    # Device samples every 16 ms; arrivals late by 5, 1, 9 ms.
    assert clock.to_host(0.000, 10.005) == pytest.approx(10.005)
    assert clock.to_host(0.016, 10.017) == pytest.approx(10.017)
    assert clock.to_host(0.032, 10.041) == pytest.approx(10.033)  # offset stays at the 1 ms sample
    assert clock.to_host(0.000, 20.000) == pytest.approx(20.000)  # device clock restarted


# --- the gimbal, fake channels ------------------------------------------------------------------------


async def start_fake_gimbal(**gimbal: object) -> tuple[PhidgetGimbal, list[FakeRCServo], LoopClock]:
    fakes: list[FakeRCServo] = []

    def factory() -> FakeRCServo:
        fakes.append(FakeRCServo())
        return fakes[-1]

    clock = LoopClock(asyncio.get_running_loop())
    updates: dict[str, object] = {"rate_dps": 200.0, "travel_deg": 30.0, "deadband_deg": 0.2}
    updates.update(gimbal)
    g = PhidgetGimbal(Config().with_updates(gimbal=updates), clock, channel_factory=factory)
    await g.start()
    return g, fakes, clock


async def test_gimbal_configures_servos_and_maps_angles() -> None:
    g, (roll, pitch), _clock = await start_fake_gimbal(
        roll={"channel": 2, "min_pulse_us": 600.0, "max_pulse_us": 2400.0, "centre_deg": 90.0, "sign": -1},
        pitch={"channel": 5, "centre_deg": 100.0})
    try:
        assert isinstance(g, Gimbal)
        assert (roll.channel, pitch.channel) == (2, 5)
        assert (roll.min_pulse, roll.max_pulse, roll.velocity_limit) == (600.0, 2400.0, 200.0)
        assert roll.engaged and pitch.engaged
        assert (roll.target, pitch.target) == (90.0, 100.0)  # level on start
        await g.set_target(math.radians(10.0), math.radians(-50.0))
        assert roll.target == pytest.approx(80.0)  # sign -1
        assert pitch.target == pytest.approx(70.0)  # -50 deg clamped to the 30 deg travel
        n = len(roll.async_targets)
        await g.set_target(math.radians(10.1), math.radians(-50.0))  # inside the deadband
        assert len(roll.async_targets) == n
        with pytest.raises(ValueError, match=r"gimbal target pitch_rad must be finite \(got nan\)"):
            await g.set_target(0.0, math.nan)
    finally:
        await g.stop()
    assert roll.closed and pitch.closed


async def test_gimbal_slew_model_moves_at_the_velocity_limit() -> None:
    g, _fakes, clock = await start_fake_gimbal()
    try:
        t_before = clock.now_s()
        await g.set_target(math.radians(20.0), 0.0)
        t_after = clock.now_s()
        await asyncio.sleep(0.05)
        s = g.state()
        # The model starts moving when the target is sent, at 200 deg/s.
        assert 200.0 * (s.t_s - t_after) - 1e-9 <= math.degrees(s.roll_rad) <= 200.0 * (s.t_s - t_before) + 1e-9
        assert math.degrees(s.roll_rad) < 20.0
        assert math.degrees(s.target_roll_rad) == pytest.approx(20.0)
        await g.park()
        s = g.state()
        assert (s.roll_rad, s.pitch_rad) == (0.0, 0.0)
    finally:
        await g.stop()


def test_slew_axis() -> None:
    axis = SlewAxis(rate_dps=100.0, position_deg=0.0, t_s=0.0)
    axis.set_target(0.0, 30.0)
    assert axis.position_deg(0.1) == pytest.approx(10.0)
    axis.set_target(0.1, -10.0)  # reverses from where it is, not from the old target
    assert axis.position_deg(0.15) == pytest.approx(5.0)
    assert axis.position_deg(1.0) == -10.0
    assert axis.time_to_target_s(0.1) == pytest.approx(0.2)


async def test_gimbal_detach_is_reported_and_reattach_restores_settings() -> None:
    g, (roll, _pitch), _clock = await start_fake_gimbal()
    try:
        await g.set_target(math.radians(5.0), 0.0)
        roll.detach()
        await asyncio.sleep(0)
        with pytest.raises(DeviceDetached, match="gimbal: roll servo detached: the daemon must go safe"):
            await g.set_target(0.0, 0.0)
        roll.engaged, roll.velocity_limit, roll.target = False, 1900.0, None
        roll.reattach()
        await asyncio.sleep(0)
        assert roll.engaged and roll.velocity_limit == 200.0
        assert roll.target == pytest.approx(95.0)  # the last target, re-applied on attach
        await g.set_target(0.0, 0.0)
    finally:
        await g.stop()


async def test_gimbal_missing_second_servo_closes_the_first() -> None:
    fakes = [FakeRCServo(), FakeRCServo(present=False)]
    it = iter(fakes)
    g = PhidgetGimbal(Config().with_updates(gimbal={"attach_timeout_ms": 100}),
                      LoopClock(asyncio.get_running_loop()), channel_factory=lambda: next(it))
    with pytest.raises(DeviceNotFound, match=r"RCServo channel 1 \(pitch\)"):
        await g.start()
    assert fakes[0].closed


# --- configuration failures in the attach handler, overruns: the library's own exceptions -----------


class UnattachedSpatial(FakeSpatial):
    """Attaches, but the settings go to a real, never-opened Phidget22 Spatial channel: the
    library raises its own PhidgetException (Device not Attached), as when the device drops off
    the bus between its attach event and its configuration."""

    def __init__(self) -> None:
        super().__init__()
        from Phidget22.Devices.Spatial import Spatial

        self._real = Spatial()
        self.fail = True

    def setDataInterval(self, ms: int) -> None:
        if self.fail:
            self._real.setDataInterval(ms)
        else:
            super().setDataInterval(ms)


async def test_imu_configuration_failure_in_the_attach_handler_fails_start_real_library() -> None:
    from Phidget22.PhidgetException import PhidgetException

    fake = UnattachedSpatial()
    imu = PhidgetImu(imu_config(), LoopClock(asyncio.get_running_loop()), channel_factory=lambda: fake)
    with pytest.raises(DeviceError) as info:
        await imu.start()
    assert str(info.value) == ("imu: the Phidget Spatial (1044) attached but could not be configured "
                               "(PhidgetException 0x34 (Device not Attached)): check its cable and its "
                               "settings in the config")
    assert isinstance(info.value.__cause__, PhidgetException)
    assert fake.closed and fake.interval_ms == 256.0  # never left streaming at the default
    with pytest.raises(DeviceError, match=r"read\(\) before start\(\)"):
        await imu.read()
    await asyncio.sleep(0)
    assert imu.stats().config_failures == 1
    await imu.stop()


async def test_imu_reattach_that_cannot_be_configured_is_a_detach_real_library() -> None:
    fake = UnattachedSpatial()
    fake.fail = False
    imu = PhidgetImu(imu_config(), LoopClock(asyncio.get_running_loop()), channel_factory=lambda: fake)
    await imu.start()
    try:
        fake.emit(2)
        fake.fail = True
        fake.reattach()  # the library re-attaches without a detach first; configuring fails
        await asyncio.sleep(0)
        assert [(await imu.read()).device_t_ms for _ in range(2)] == [0.0, 16.0]
        with pytest.raises(DeviceDetached, match=r"imu: the 1044 attached again but could not be configured "
                                                 r"\(PhidgetException 0x34 \(Device not Attached\)"):
            await imu.read()
        s = imu.stats()
        assert (s.config_failures, s.detaches) == (1, 1)
    finally:
        await imu.stop()


async def test_imu_library_overruns_are_counted_real_library_codes() -> None:
    from Phidget22.ErrorEventCode import ErrorEventCode

    imu, fake = await start_fake_imu()
    try:
        fake.error_event(ErrorEventCode.EEPHIDGET_OVERRUN, "Sample overrun")
        fake.error_event(ErrorEventCode.EEPHIDGET_OVERRUN, "Sample overrun")
        fake.error_event(ErrorEventCode.EEPHIDGET_PACKETLOST, "Packet lost")
        await asyncio.sleep(0)
        s = imu.stats()
        assert (s.overruns, s.packets_lost, s.errors) == (2, 1, 3)
    finally:
        await imu.stop()


class UnattachedRCServo(FakeRCServo):
    """Engaging goes to a real, never-opened Phidget22 RCServo channel (the library's error)."""

    def __init__(self) -> None:
        super().__init__()
        from Phidget22.Devices.RCServo import RCServo

        self._real = RCServo()

    def setEngaged(self, e: bool) -> None:
        self._real.setEngaged(e)


async def test_gimbal_configuration_failure_in_the_attach_handler_fails_start_real_library() -> None:
    fakes = [FakeRCServo(), UnattachedRCServo()]
    it = iter(fakes)
    g = PhidgetGimbal(Config().with_updates(gimbal={"attach_timeout_ms": 100}),
                      LoopClock(asyncio.get_running_loop()), channel_factory=lambda: next(it))
    with pytest.raises(DeviceError, match=r"gimbal: the pitch servo \(RCServo channel 1\) attached but could not "
                                          r"be configured \(PhidgetException 0x34 \(Device not Attached\)\)"):
        await g.start()
    assert fakes[0].closed and fakes[1].closed
    assert not fakes[1].engaged
    await g.stop()


async def test_gimbal_reattach_that_cannot_be_configured_leaves_the_axis_detached() -> None:
    g, (roll, _pitch), _clock = await start_fake_gimbal()
    try:
        def refuse(e: bool) -> None:
            raise PhidgetError(52, "Device not Attached")

        roll.setEngaged = refuse  # type: ignore[method-assign]
        roll.reattach()
        await asyncio.sleep(0)
        with pytest.raises(DeviceDetached, match="gimbal: roll servo detached"):
            await g.set_target(0.1, 0.0)
        assert g.failures == 1
    finally:
        await g.stop()
