"""The CAN drive driver against the motor-controller emulator on real python-can buses.

Buses: ``virtual`` (both nodes in this process), slcan through the slcan adapter emulator over
TCP (``socket://``), ``udp_multicast`` with the emulator in another process, socketcan when the
kernel has AF_CAN (it does not on the test machines: skipped).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.can.bus import open_bus
from marted.drivers.can.codec import DriveCodec
from marted.drivers.can.driver import CanDrive
from marted.drivers.can.emulator import MotorControllerEmulator, WheelModel
from marted.drivers.can.slcan import SlcanAdapter
from marted.errors import DeviceNotFound
from marted.hal import Drive
from marted.messages import DriveCommand

ROOT = Path(__file__).resolve().parents[2]
DBC = str(ROOT / "configs" / "marted_drive.dbc")


def make_config(**can_updates: object) -> Config:
    updates: dict[str, object] = {"interface": "virtual", "channel": f"test-{uuid.uuid4().hex}", "dbc_path": DBC}
    updates.update(can_updates)
    return Config().with_updates(can=updates)


@dataclass
class Bench:
    config: Config
    clock: LoopClock
    drive: CanDrive
    emulator: MotorControllerEmulator
    extra_bus: can.BusABC  # a third node on the bus: fault injection and raw senders


@contextlib.asynccontextmanager
async def bench(**can_updates: object) -> AsyncIterator[Bench]:
    config = make_config(**can_updates)
    clock = LoopClock(asyncio.get_running_loop())
    emu_bus = open_bus(config.can)
    extra = open_bus(config.can)
    emulator = MotorControllerEmulator(emu_bus, DriveCodec.from_file(DBC), clock,
                                       model=WheelModel(max_accel_m_s2=0.8, max_speed_m_s=0.4))
    drive = CanDrive(config, clock)
    await drive.start()  # first, so its unwrapped travel starts with the emulator's at zero
    await emulator.start()
    try:
        yield Bench(config, clock, drive, emulator, extra)
    finally:
        await drive.stop()
        await emulator.stop()
        emu_bus.shutdown()
        extra.shutdown()


async def drive_for(b: Bench, left_m_s: float, right_m_s: float, duration_s: float, step_s: float = 0.02) -> None:
    end = b.clock.now_s() + duration_s
    while b.clock.now_s() < end:
        await b.drive.send(DriveCommand(b.clock.now_s(), left_m_s, right_m_s))
        await asyncio.sleep(step_s)


async def drive_until(b: Bench, left_m_s: float, right_m_s: float, predicate, timeout_s: float) -> None:  # type: ignore[no-untyped-def]
    end = b.clock.now_s() + timeout_s
    while not predicate():
        if b.clock.now_s() > end:
            raise AssertionError(f"condition not met within {timeout_s} s while driving")
        await b.drive.send(DriveCommand(b.clock.now_s(), left_m_s, right_m_s))
        await asyncio.sleep(0.02)


async def wait_for(predicate, timeout_s: float, step_s: float = 0.01) -> float:  # type: ignore[no-untyped-def]
    """Seconds until ``predicate()`` held; fails the test after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not predicate():
        if loop.time() - t0 > timeout_s:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(step_s)
    return loop.time() - t0


async def test_driver_implements_the_drive_seam_and_tracks_emulated_wheels() -> None:
    async with bench() as b:
        assert isinstance(b.drive, Drive)
        await drive_for(b, 0.3, -0.2, 1.2)
        odo = b.drive.odometry()
        true_left, true_right = b.emulator.travel_m
        assert odo.faults == ()
        assert odo.left_m_s == pytest.approx(0.3, abs=0.002)
        assert odo.right_m_s == pytest.approx(-0.2, abs=0.002)
        # Travel: 1 mm wire resolution plus at most one 20 ms frame in flight (0.3 m/s * 20 ms).
        assert odo.left_m == pytest.approx(true_left, abs=0.0075)
        assert odo.right_m == pytest.approx(true_right, abs=0.0055)
        assert true_left > 0.25
        assert b.clock.now_s() - odo.t_s < 0.05
        stats = b.drive.stats()
        assert stats.frames_bad == 0 and stats.frames_lost == 0 and stats.sends_failed == 0
        assert b.emulator.commands_accepted > 15 and b.emulator.commands_stale == 0
        assert b.emulator.host_heartbeats >= 3


async def test_driver_deadman_stops_wheels_when_the_daemon_stops_updating() -> None:
    async with bench() as b:
        await drive_for(b, 0.3, 0.3, 0.8)
        assert b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.3)
        # No more send(): within command_timeout (200 ms) the driver sends zero, then the wheels ramp down.
        t = await wait_for(lambda: b.emulator.wheel_speeds_m_s == (0.0, 0.0), timeout_s=1.5)
        assert 0.2 < t < 0.2 + 0.3 / 0.8 + 0.15
        assert "command_stale" in b.drive.odometry().faults
        assert b.drive.last_sent == (0.0, 0.0, False)
        assert b.emulator.deadman_trips == 0  # the driver stopped them, not the controller's own deadman


async def test_controller_deadman_stops_wheels_when_commands_stop() -> None:
    async with bench() as b:
        await b.drive.stop()  # this test is the only sender now: raw frames from the third node
        codec = DriveCodec.from_file(DBC)
        loop = asyncio.get_running_loop()
        for counter in range(1, 16):
            b.extra_bus.send(can.Message(arbitration_id=0x100, is_extended_id=False,
                                         data=codec.encode_command(0.4, 0.4, True, counter)))
            last_sent_s = loop.time()
            await asyncio.sleep(0.05)
        assert b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.4)
        # Timed from the last frame itself (a late wake-up after it must not shorten the figure).
        t = loop.time() - last_sent_s
        t += await wait_for(lambda: b.emulator.wheel_speeds_m_s == (0.0, 0.0), timeout_s=1.5)
        # Controller deadman 250 ms after the last frame, then a brake from 0.4 m/s at 3 m/s^2.
        assert 0.25 + 0.4 / 3.0 - 0.06 < t < 0.25 + 0.4 / 3.0 + 0.2
        assert b.emulator.deadman_trips == 1


async def test_a_stuck_sender_repeating_its_counter_does_not_hold_the_deadman_off() -> None:
    async with bench() as b:
        await b.drive.stop()
        codec = DriveCodec.from_file(DBC)
        frozen = can.Message(arbitration_id=0x100, is_extended_id=False,
                             data=codec.encode_command(0.4, 0.4, True, 7))
        b.extra_bus.send(frozen)
        await asyncio.sleep(0.05)
        for _ in range(30):  # the same frame, over and over, for 1.5 s
            b.extra_bus.send(frozen)
            await asyncio.sleep(0.05)
        assert b.emulator.wheel_speeds_m_s == (0.0, 0.0)
        assert b.emulator.commands_stale >= 29
        assert b.emulator.deadman_trips == 1


async def test_controller_fault_holds_the_wheels_and_is_reported() -> None:
    async with bench() as b:
        await drive_for(b, 0.2, 0.2, 0.5)
        b.emulator.set_fault("overcurrent_left")
        await drive_for(b, 0.2, 0.2, 0.4)
        assert "controller:overcurrent_left" in b.drive.odometry().faults
        assert "controller:fault_state" in b.drive.odometry().faults
        assert b.drive.last_sent == (0.0, 0.0, False)
        assert b.emulator.wheel_speeds_m_s == (0.0, 0.0)
        b.emulator.set_fault("overcurrent_left", active=False)
        await drive_for(b, 0.2, 0.2, 0.6)
        assert b.drive.odometry().faults == ()
        assert b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.2)
        with pytest.raises(ValueError, match="not an injectable controller fault: 'melted'"):
            b.emulator.set_fault("melted")


async def test_silent_controller_is_a_fault_and_the_drive_holds() -> None:
    async with bench() as b:
        await drive_for(b, 0.2, 0.2, 0.4)
        b.emulator.silence(0.6)
        await drive_for(b, 0.2, 0.2, 0.45)
        assert "odometry_stale" in b.drive.odometry().faults
        assert b.drive.last_sent == (0.0, 0.0, False)
        await drive_for(b, 0.2, 0.2, 0.5)
        assert b.drive.odometry().faults == ()
        assert b.drive.last_sent == (0.2, 0.2, True)


@contextlib.asynccontextmanager
async def keep_driving(b: Bench, left_m_s: float, right_m_s: float) -> AsyncIterator[None]:
    """The daemon keeps sending this command every 20 ms while the body runs (command never stale)."""
    async def sender() -> None:
        while True:
            await b.drive.send(DriveCommand(b.clock.now_s(), left_m_s, right_m_s))
            await asyncio.sleep(0.02)

    task = asyncio.create_task(sender(), name="test-daemon")
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on a bus (the virtual bus stamps each with the wall time it was sent)."""
    frames = []
    while (msg := bus.recv(0.0)) is not None:
        frames.append(msg)
    return frames


async def test_stuck_controller_is_a_fault_within_half_a_second_and_the_drive_stops() -> None:
    db = cantools.database.load_file(DBC)  # an independent decoder for what is on the wire
    async with bench() as b, keep_driving(b, 0.1, 0.1):
        await wait_for(lambda: b.drive.last_sent == (0.1, 0.1, True), timeout_s=1.0)
        await asyncio.sleep(0.3)
        assert b.drive.odometry().faults == ()
        repeated_before = b.drive.stats().frames_repeated
        drain(b.extra_bus)
        await asyncio.sleep(0.1)  # a few advancing frames on the record first
        b.emulator.stick(1.0)
        await wait_for(lambda: b.drive.last_sent == (0.0, 0.0, False), timeout_s=1.0)
        await asyncio.sleep(0.2)
        faults = b.drive.odometry().faults
        assert "odometry_counter_stuck" in faults and "speed_counter_stuck" in faults
        assert "odometry_stale" not in faults  # frames arrive: stuck, not silent
        assert b.drive.stats().frames_repeated - repeated_before > 15
        wire = drain(b.extra_bus)
        odometry = [m for m in wire if m.arbitration_id == 0x181]
        counters = [db.decode_message(0x181, m.data)["Counter"] for m in odometry]
        # The last odometry frame whose counter advanced, then only repeats of it, byte for byte.
        last_fresh = max(i for i in range(1, len(counters)) if counters[i] != counters[i - 1])
        repeats = odometry[last_fresh + 1:]
        assert len(repeats) > 15 and all(m.data == odometry[last_fresh].data for m in repeats)
        t_fresh = odometry[last_fresh].timestamp
        commands = [(m.timestamp, db.decode_message(0x100, m.data)) for m in wire if m.arbitration_id == 0x100]
        before = [c for t, c in commands if t <= t_fresh]
        after = [(t, c) for t, c in commands if t > t_fresh]
        assert before and all(c["Enable"] == 1 and c["LeftSpeed"] == pytest.approx(0.1) for c in before)
        t_stop = next(t for t, c in after if c["Enable"] == 0)
        stopped = [c for t, c in after if t >= t_stop]
        assert all(c["Enable"] == 0 and c["LeftSpeed"] == 0 and c["RightSpeed"] == 0 for c in stopped)
        fault_s = t_stop - t_fresh
        print(f"stuck controller: stop command on the bus {fault_s * 1000:.0f} ms after the last advancing frame")
        assert fault_s <= 0.5
        # The sender recovers: advancing counters, the drive resumes without a restart.
        t = await wait_for(lambda: b.drive.last_sent == (0.1, 0.1, True), timeout_s=1.5)
        assert b.drive.odometry().faults == ()
        assert t > 0.2  # not before the stuck second was over


async def test_bus_off_holds_the_wheels_reopens_with_backoff_and_resumes_after_restart() -> None:
    async with bench(reopen_initial_ms=100.0, reopen_max_ms=5000.0) as b, keep_driving(b, 0.2, 0.2):
        await wait_for(lambda: b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.2), timeout_s=2.0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        b.emulator.bus_off(0.6)  # the kernel restarts the controller after 600 ms (restart-ms)
        await wait_for(lambda: b.drive.last_sent == (0.0, 0.0, False), timeout_s=0.2)
        assert "bus:bus_off" in b.drive.faults()
        # Held through the bus-off, the bus reopened at +0.1 s and +0.3 s (backoff doubling).
        while loop.time() - t0 < 0.55:
            assert b.drive.last_sent == (0.0, 0.0, False)
            await asyncio.sleep(0.01)
        assert 2 <= b.drive.stats().reopens <= 3
        await wait_for(lambda: b.drive.last_sent == (0.2, 0.2, True), timeout_s=1.0)
        resume_s = loop.time() - t0
        stats = b.drive.stats()
        print(f"bus-off of 600 ms: drive resumed {resume_s * 1000:.0f} ms after it began "
              f"(bus-off until heard: {stats.last_bus_off_s * 1000:.0f} ms, {stats.reopens} reopens)")
        # Resumed once odometry, speed and status are fresh again: up to one status period (100 ms)
        # and one drive period (50 ms) after the restart.
        assert 0.6 <= resume_s <= 0.6 + 0.1 + 0.05 + 0.1
        assert stats.bus_offs == 1 and stats.bus_off_recoveries == 1
        assert stats.last_bus_off_s == pytest.approx(0.6, abs=0.1)
        assert stats.error_frames == {"bus_off": 1, "restarted": 1}
        assert b.drive.odometry().faults == ()


async def test_bus_off_without_restart_keeps_reopening_until_the_bus_is_back() -> None:
    async with bench(reopen_initial_ms=100.0, reopen_max_ms=400.0) as b, keep_driving(b, 0.2, 0.2):
        await wait_for(lambda: b.drive.last_sent == (0.2, 0.2, True), timeout_s=1.0)
        b.emulator.bus_off()  # no restart-ms: off until someone restarts the controller
        await asyncio.sleep(1.6)
        # Reopens at +0.1, +0.3, +0.7, +1.1, +1.5 s: the backoff doubles up to reopen_max_ms (400 ms).
        assert 4 <= b.drive.stats().reopens <= 5
        assert b.drive.last_sent == (0.0, 0.0, False)
        assert "bus:bus_off" in b.drive.faults()
        assert b.emulator.wheel_speeds_m_s == (0.0, 0.0)  # the controller's own deadman braked them
        b.emulator.restart()
        t = await wait_for(lambda: b.drive.last_sent == (0.2, 0.2, True), timeout_s=1.0)
        print(f"bus-off ended by a restart: drive resumed {t * 1000:.0f} ms later")
        assert t <= 0.1 + 0.05 + 0.1
        assert b.drive.stats().bus_off_recoveries == 1


async def test_error_frames_are_counted_and_hold_the_wheels_only_from_error_passive(
        caplog: pytest.LogCaptureFixture) -> None:
    kinds = ("error_warning", "bus_error", "protocol_violation", "lost_arbitration", "no_ack", "error_active")
    async with bench(fault_hold_ms=300.0) as b, keep_driving(b, 0.2, 0.2):
        await wait_for(lambda: b.drive.faults() == () and b.drive.last_sent == (0.2, 0.2, True), timeout_s=1.0)
        caplog.clear()
        for _ in range(20):
            for kind in kinds:
                b.emulator.send_error_frame(kind)
            await asyncio.sleep(0.02)
            assert b.drive.last_sent == (0.2, 0.2, True)
            assert b.drive.faults() == ()
        assert b.drive.stats().error_frames == dict.fromkeys(kinds, 20)
        logged = [r.getMessage() for r in caplog.records if "error frame" in r.getMessage()]
        assert sorted(logged) == sorted(f"can bus: error frame {kind}" for kind in kinds)  # once a kind
        assert b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.2)
        # Error-passive holds the wheels for fault_hold_ms (300 ms) and until the controller is heard.
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        b.emulator.send_error_frame("error_passive")
        await wait_for(lambda: b.drive.last_sent == (0.0, 0.0, False), timeout_s=0.2)
        assert "bus:error_passive" in b.drive.faults()
        await wait_for(lambda: b.drive.last_sent == (0.2, 0.2, True), timeout_s=1.0)
        assert 0.3 <= loop.time() - t0 <= 0.3 + 0.15
        assert b.drive.stats().error_frames["error_passive"] == 1


async def test_emulator_fault_injection_refuses_bad_input() -> None:
    async with bench() as b:
        with pytest.raises(ValueError, match=r"^stick duration_s must be > 0 \(got 0\.0\)$"):
            b.emulator.stick(0.0)
        with pytest.raises(ValueError, match=r"^bus_off duration_s must be > 0 \(got nan\)$"):
            b.emulator.bus_off(float("nan"))
        with pytest.raises(ValueError, match=r"^unknown error-frame condition\(s\) \['melted'\]; known: "):
            b.emulator.send_error_frame("error_warning", "melted")
        assert not b.emulator.is_bus_off


async def test_corrupted_frames_are_counted_and_skipped() -> None:
    async with bench() as b:
        await drive_for(b, 0.1, 0.1, 0.3)
        b.emulator.corrupt_next(6)
        await drive_for(b, 0.1, 0.1, 0.4)
        stats = b.drive.stats()
        assert stats.frames_bad == 6
        odo = b.drive.odometry()
        assert odo.faults == ()
        assert odo.left_m == pytest.approx(b.emulator.travel_m[0], abs=0.004)


async def test_a_changed_command_goes_out_at_once_while_driving() -> None:
    async with bench() as b:
        await drive_for(b, 0.2, 0.2, 0.3)
        accepted = b.emulator.commands_accepted
        await b.drive.send(DriveCommand(b.clock.now_s(), 0.0, 0.0))
        assert b.drive.last_sent == (0.0, 0.0, True)  # not at the periodic task's next turn
        for _ in range(5):
            await asyncio.sleep(0)  # the frame's delivery and the controller's handling, no time
        assert b.emulator.commands_accepted == accepted + 1
        sent = b.drive.stats().frames_sent
        await b.drive.send(DriveCommand(b.clock.now_s(), 0.0, 0.0))
        assert b.drive.stats().frames_sent == sent  # an unchanged command is the task's to repeat


def test_virtual_bus_frames_reach_the_loop_before_virtual_time_moves() -> None:
    from marted import clock
    from marted.drivers.can.bus import BusPort

    async def main() -> list[tuple[float, int]]:
        loop = asyncio.get_running_loop()
        cfg = make_config().can
        rx_bus, tx_bus = open_bus(cfg), open_bus(cfg)
        early = can.Message(arbitration_id=0x181, data=b"\xff", is_extended_id=False)
        tx_bus.send(early)  # sent before the port took the bus over: delivered first
        port = BusPort(rx_bus, loop)

        async def ticking() -> None:  # a timer always pending: a loop waiting for a thread jumps to it
            for _ in range(100_000):
                await asyncio.sleep(0.001)

        ticker = asyncio.create_task(ticking())
        got: list[tuple[float, int]] = []
        try:
            first = await port.queue.get()
            assert isinstance(first, can.Message) and first.data == b"\xff"
            for k in range(100):
                t0 = loop.time()
                tx_bus.send(can.Message(arbitration_id=0x181, data=bytes([k]), is_extended_id=False))
                msg = await port.queue.get()
                assert isinstance(msg, can.Message)
                got.append((loop.time() - t0, msg.data[0]))
        finally:
            ticker.cancel()
            port.close()
            tx_bus.shutdown()
        return got

    got = clock.run(main(), virtual=True, real_io_grace_s=0.0)
    assert [k for _, k in got] == list(range(100))
    assert max(dt for dt, _ in got) == 0.0


async def test_non_finite_command_is_refused_and_the_deadman_takes_over() -> None:
    async with bench() as b:
        await drive_for(b, 0.2, 0.2, 0.3)
        with pytest.raises(ValueError, match=r"drive command right_m_s must be finite \(got nan\)"):
            await b.drive.send(DriveCommand(b.clock.now_s(), 0.2, float("nan")))
        await wait_for(lambda: b.emulator.wheel_speeds_m_s == (0.0, 0.0), timeout_s=1.0)


async def test_controller_reboot_keeps_travel_continuous() -> None:
    async with bench() as b:
        await drive_for(b, 0.3, 0.3, 0.6)
        before = b.drive.odometry().left_m
        # Power-cycle: a fresh node (travel from zero) announces BOOTUP on the same bus.
        await b.emulator.stop()
        b.emulator.model = WheelModel(0.8, 0.4)
        await b.emulator.start()
        await drive_for(b, 0.3, 0.3, 0.6)
        after = b.drive.odometry().left_m
        assert after > before + 0.05  # no jump back to zero
        assert after - before == pytest.approx(b.emulator.travel_m[0], abs=0.01)


def test_open_errors_name_the_fix() -> None:
    with pytest.raises(DeviceNotFound, match=r"can: cannot open slcan bus '/dev/ttyMARTED-NONE'.*plug in"):
        open_bus(make_config(interface="slcan", channel="/dev/ttyMARTED-NONE").can)
    if not _has_af_can():
        with pytest.raises(DeviceNotFound, match=r"can: .*socketcan.*ip link set can0 up type can bitrate 500000"):
            open_bus(make_config(interface="socketcan", channel="can0").can)


async def test_start_fails_cleanly_without_a_bus() -> None:
    config = make_config(interface="slcan", channel="socket://127.0.0.1:1")
    drive = CanDrive(config, LoopClock(asyncio.get_running_loop()))
    with pytest.raises(DeviceNotFound, match="slcan"):
        await drive.start()
    await drive.stop()


async def test_slcan_over_tcp_through_the_adapter_emulator_and_reconnect() -> None:
    config = make_config()
    clock = LoopClock(asyncio.get_running_loop())
    emu_bus, adapter_bus = open_bus(config.can), open_bus(config.can)
    emulator = MotorControllerEmulator(emu_bus, DriveCodec.from_file(DBC), clock)
    adapter = SlcanAdapter(adapter_bus)
    await adapter.start()
    await emulator.start()
    slcan_config = config.with_updates(can={"interface": "slcan", "channel": adapter.url, "reopen_initial_ms": 50.0})
    b = Bench(slcan_config, clock, CanDrive(slcan_config, clock), emulator, adapter_bus)
    try:
        await b.drive.start()
        await drive_for(b, 0.25, 0.25, 1.0)
        assert b.emulator.wheel_speeds_m_s[0] == pytest.approx(0.25)
        assert b.drive.odometry().faults == ()
        assert b.drive.odometry().left_m_s == pytest.approx(0.25, abs=0.002)
        # Pull the cable: the reader dies, the drive holds, reopens with backoff and resumes.
        adapter.drop_connections()
        await drive_for(b, 0.25, 0.25, 0.15)
        assert any(f.startswith("bus:") for f in b.drive.faults())
        await drive_until(b, 0.25, 0.25, lambda: b.drive.stats().reopens >= 1, timeout_s=3.0)
        await drive_until(b, 0.25, 0.25, lambda: b.drive.last_sent == (0.25, 0.25, True), timeout_s=3.0)
        assert b.drive.odometry().faults == ()
        assert adapter.bad_lines == 0
    finally:
        await b.drive.stop()
        await emulator.stop()
        await adapter.stop()
        emu_bus.shutdown()
        adapter_bus.shutdown()


async def test_slcan_bus_off_is_seen_as_silence_the_wheels_stop_and_a_reopen_recovers() -> None:
    """python-can's slcan backend drops the adapter's status lines, so a bus-off there can only be
    seen as silence: the drive holds within 0.5 s, reopens (C, O re-initialise the adapter's
    controller) and resumes."""
    config = make_config()
    clock = LoopClock(asyncio.get_running_loop())
    emu_bus, adapter_bus = open_bus(config.can), open_bus(config.can)
    emulator = MotorControllerEmulator(emu_bus, DriveCodec.from_file(DBC), clock)
    adapter = SlcanAdapter(adapter_bus)
    await adapter.start()
    await emulator.start()
    slcan_config = config.with_updates(can={"interface": "slcan", "channel": adapter.url, "reopen_initial_ms": 50.0})
    b = Bench(slcan_config, clock, CanDrive(slcan_config, clock), emulator, adapter_bus)
    try:
        await b.drive.start()
        await drive_for(b, 0.25, 0.25, 1.0)
        assert b.drive.odometry().faults == () and b.drive.last_sent == (0.25, 0.25, True)
        adapter.bus_off()
        off_s = clock.now_s()
        await drive_until(b, 0.25, 0.25, lambda: b.drive.last_sent[2] is False, timeout_s=1.0)
        assert clock.now_s() - off_s <= 0.5  # odometry stale: the wheels are stopped
        await drive_until(b, 0.25, 0.25, lambda: b.drive.stats().silence_recoveries >= 1, timeout_s=5.0)
        outage_s = clock.now_s() - off_s
        assert outage_s <= 1.5, outage_s  # 0.5 s to call it silence, then one reopen
        assert emulator.deadman_trips >= 1  # cut off from the host too, the controller braked by itself
        stats = b.drive.stats()
        assert stats.silences == 1 and adapter.reinitialisations == 1 and stats.reopens >= 1
        assert 0.0 < stats.last_silence_s <= outage_s, stats
        await drive_until(b, 0.25, 0.25, lambda: b.drive.last_sent == (0.25, 0.25, True), timeout_s=3.0)
        # The controller's status reports its deadman trip until the next fresh command is taken.
        await drive_until(b, 0.25, 0.25, lambda: b.drive.odometry().faults == (), timeout_s=1.0)
        assert adapter.bad_lines == 0
    finally:
        await b.drive.stop()
        await emulator.stop()
        await adapter.stop()
        emu_bus.shutdown()
        adapter_bus.shutdown()


async def test_emulator_cli_injects_a_stuck_sender_the_driver_faults_on() -> None:
    """``marted can-emulator --slcan-port 0 --stuck-at-s 1.5 --stuck-for-s 1`` in another process."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "marted.cli", "can-emulator", "--slcan-port", "0", "--stuck-at-s", "1.5",
        "--stuck-for-s", "1.0", "--duration-s", "6", "--config", str(ROOT / "configs" / "sim.toml"),
        cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), timeout=8.0)).decode()
        if '"event": "listening"' not in line:
            raise AssertionError(f"emulator did not start: {line!r} {(await proc.stderr.read()).decode()}")
        started = asyncio.get_running_loop().time()
        config = make_config(interface="slcan", channel=json.loads(line)["slcan_url"], dbc_path=DBC)
        clock = LoopClock(asyncio.get_running_loop())
        drive = CanDrive(config, clock)
        await drive.start()
        try:
            b = Bench(config, clock, drive, None, None)  # type: ignore[arg-type]
            await drive_until(b, 0.1, 0.1, lambda: drive.last_sent == (0.1, 0.1, True), timeout_s=1.5)
            await drive_until(b, 0.1, 0.1, lambda: "odometry_counter_stuck" in drive.faults(), timeout_s=2.0)
            assert clock.now_s() - started >= 1.5 - 0.1  # not before the emulator stuck
            await drive_for(b, 0.1, 0.1, 0.1)
            assert drive.last_sent == (0.0, 0.0, False)
            await drive_until(b, 0.1, 0.1, lambda: drive.last_sent == (0.1, 0.1, True), timeout_s=2.0)
            assert drive.stats().frames_repeated > 30
        finally:
            await drive.stop()
    finally:
        if proc.returncode is None:
            proc.terminate()
        await asyncio.wait_for(proc.wait(), timeout=5.0)


@pytest.mark.parametrize(("args", "message"), [
    (["--stuck-for-s", "1"], "marted can-emulator: --stuck-for-s needs --stuck-at-s and must be > 0 (got 1.0)"),
    (["--bus-off-at-s", "-1"], "marted can-emulator: --bus-off-at-s must be >= 0 (got -1.0)"),
    (["--bus-off-at-s", "1", "--bus-off-for-s", "0"],
     "marted can-emulator: --bus-off-for-s needs --bus-off-at-s and must be > 0 (got 0.0)"),
])
def test_emulator_cli_refuses_bad_fault_options(args: list[str], message: str) -> None:
    out = subprocess.run([sys.executable, "-m", "marted.cli", "can-emulator", *args, "--config",
                          str(ROOT / "configs" / "sim.toml")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1] == message


def _has_af_can() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


@pytest.mark.skipif(not _has_af_can(), reason="no AF_CAN in this kernel (no vcan): socketcan runs on the rover")
async def test_socketcan_vcan0() -> None:
    async with bench(interface="socketcan", channel="vcan0") as b:
        await drive_for(b, 0.2, 0.2, 0.5)
        assert b.drive.odometry().faults == ()


def _multicast_works(group: str, port: int) -> bool:
    try:
        a = can.Bus(interface="udp_multicast", channel=group, port=port)
    except (can.CanError, OSError):
        return False
    try:
        a.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
        return a.recv(0.5) is not None  # multicast loopback delivers our own frame when routing works
    finally:
        a.shutdown()


async def test_udp_multicast_across_two_processes() -> None:
    group, port = "239.74.163.7", 43000 + uuid.uuid4().int % 2000
    if not _multicast_works(group, port):
        pytest.skip("IPv4 multicast on loopback is not routed on this machine")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "marted.cli", "can-emulator", "--interface", "udp_multicast", "--channel", group,
        "--udp-port", str(port), "--duration-s", "8", "--config", str(ROOT / "configs" / "sim.toml"),
        cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), timeout=8.0)).decode()
        if '"event": "listening"' not in line:
            raise AssertionError(f"emulator did not start: {line!r} {(await proc.stderr.read()).decode()}")
        assert json.loads(line) == {"event": "listening", "node_id": 16, "interface": "udp_multicast",
                                    "channel": group}
        config = make_config(interface="udp_multicast", channel=group, udp_port=port)
        clock = LoopClock(asyncio.get_running_loop())
        drive = CanDrive(config, clock)
        await drive.start()
        try:
            await wait_for(lambda: drive.odometry().faults == ("command_stale",), timeout_s=3.0)
            for _ in range(60):
                await drive.send(DriveCommand(clock.now_s(), 0.3, 0.1))
                await asyncio.sleep(0.02)
            odo = drive.odometry()
            assert odo.faults == ()
            assert odo.left_m_s == pytest.approx(0.3, abs=0.002)
            assert odo.right_m_s == pytest.approx(0.1, abs=0.002)
            assert odo.left_m > 0.15
        finally:
            await drive.stop()
    finally:
        if proc.returncode is None:
            proc.terminate()
        await asyncio.wait_for(proc.wait(), timeout=5.0)
