"""CanDrive freshness rules on replayed frames, in manual time: only an advancing counter is fresh.

No bus: frames go straight into :meth:`CanDrive.handle_frame` and the faults are read back.
"""

from __future__ import annotations

import types
from pathlib import Path

import can
import pytest

from marted.clock import ManualClock
from marted.config import Config
from marted.drivers.can.codec import ControllerState, DriveCodec, NmtState
from marted.drivers.can.driver import CanDrive
from marted.drivers.can.errorframes import encode_error_frame

DBC = str(Path(__file__).resolve().parents[3] / "configs" / "marted_drive.dbc")
CODEC = DriveCodec.from_file(DBC)


def frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def odometry(left_m: float, counter: int) -> can.Message:
    return frame(0x181, CODEC.encode_odometry(left_m, left_m, counter))


def speed(v_m_s: float, counter: int) -> can.Message:
    return frame(0x182, CODEC.encode_speed(v_m_s, v_m_s, 1.0, 1.0, counter))


def status(counter: int) -> can.Message:
    return frame(0x190, CODEC.encode_status(ControllerState.RUNNING, (), 24.0, 30.0, 0, counter))


def stream_faults(drive: CanDrive) -> set[str]:
    return {f for f in drive.faults() if f != "command_stale"}


@pytest.fixture
def rig() -> tuple[CanDrive, ManualClock]:
    clock = ManualClock(100.0)
    return CanDrive(Config().with_updates(can={"dbc_path": DBC}), clock), clock


def run_controller(drive: CanDrive, clock: ManualClock, steps: int, start: int = 0) -> None:
    """``steps`` cycles of 20 ms: odometry and speed every cycle, status every fifth, counters advancing."""
    for i in range(start, start + steps):
        drive.handle_frame(odometry(0.001 * i, i))
        drive.handle_frame(speed(0.05, i))
        if i % 5 == 0:
            drive.handle_frame(status(i // 5))
        clock.advance(0.02)


def test_repeated_counters_do_not_refresh_and_stuck_is_told_from_silent(rig: tuple[CanDrive, ManualClock]) -> None:
    drive, clock = rig
    assert stream_faults(drive) == {"odometry_stale", "speed_stale", "status_stale"}
    run_controller(drive, clock, 20)
    assert stream_faults(drive) == set()
    last_fresh_s = drive.odometry().t_s
    travel_m = drive.odometry().left_m
    stuck_odometry, stuck_speed = odometry(0.019, 19), speed(0.05, 19)
    # The same two frames every 20 ms: still arriving, never fresh.
    while clock.now_s() - last_fresh_s <= 0.2:
        assert stream_faults(drive) == set()
        drive.handle_frame(stuck_odometry)
        drive.handle_frame(stuck_speed)
        clock.advance(0.02)
    drive.handle_frame(stuck_odometry)
    assert {"odometry_counter_stuck", "speed_counter_stuck"} <= stream_faults(drive)
    assert "odometry_stale" not in stream_faults(drive)
    assert drive.odometry().t_s == last_fresh_s and drive.odometry().left_m == travel_m
    assert drive.stats().frames_repeated >= 20
    # The repeats stop too: after a timeout of nothing at all it is plain silence.
    clock.advance(0.25)
    assert {"odometry_stale", "speed_stale"} <= stream_faults(drive)
    # An advancing counter is fresh again at once.
    drive.handle_frame(odometry(0.030, 20))
    drive.handle_frame(speed(0.05, 20))
    assert {"odometry_stale", "speed_stale", "odometry_counter_stuck"}.isdisjoint(stream_faults(drive))
    assert drive.odometry().left_m == pytest.approx(0.030)


def test_a_repeated_boot_heartbeat_does_not_reset_the_counter_checks(rig: tuple[CanDrive, ManualClock]) -> None:
    drive, clock = rig
    boot = frame(0x710, CODEC.encode_heartbeat(NmtState.BOOTUP))
    drive.handle_frame(boot)
    run_controller(drive, clock, 10)
    for _ in range(20):  # stuck right after boot: odometry, speed and the boot heartbeat repeated
        drive.handle_frame(boot)
        drive.handle_frame(odometry(0.009, 9))
        drive.handle_frame(speed(0.05, 9))
        clock.advance(0.02)
    assert "odometry_counter_stuck" in stream_faults(drive)


def test_only_bus_off_and_error_passive_hold_the_wheels(rig: tuple[CanDrive, ManualClock]) -> None:
    drive, clock = rig
    run_controller(drive, clock, 10)
    for name in ("error_warning", "bus_error", "no_ack", "restarted", "error_active", "lost_arbitration"):
        arbitration_id, data = encode_error_frame(name)
        drive.handle_frame(can.Message(arbitration_id=arbitration_id, data=data, is_error_frame=True))
    assert stream_faults(drive) == set()
    arbitration_id, data = encode_error_frame("error_passive")
    drive.handle_frame(can.Message(arbitration_id=arbitration_id, data=data, is_error_frame=True))
    assert stream_faults(drive) == {"bus:error_passive"}
    arbitration_id, data = encode_error_frame("bus_off")
    drive.handle_frame(can.Message(arbitration_id=arbitration_id, data=data, is_error_frame=True))
    assert stream_faults(drive) == {"bus:error_passive", "bus:bus_off"}
    clock.advance(0.3)
    run_controller(drive, clock, 30, start=10)  # heard again, and past fault_hold_ms (500 ms)
    assert stream_faults(drive) == set()
    stats = drive.stats()
    assert stats.bus_offs == 1 and stats.bus_off_recoveries == 1
    assert stats.last_bus_off_s == pytest.approx(0.3)
    assert stats.error_frames == {"error_warning": 1, "bus_error": 1, "no_ack": 1, "restarted": 1,
                                  "error_active": 1, "lost_arbitration": 1, "error_passive": 1, "bus_off": 1}


class _FullTxQueueBus(can.BusABC):
    """A bus whose every send fails as socketcan's does while the interface is bus-off."""

    def __init__(self) -> None:
        super().__init__(channel="full")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_failed_sends_during_bus_off_do_not_extend_the_hold(rig: tuple[CanDrive, ManualClock]) -> None:
    drive, clock = rig
    run_controller(drive, clock, 10)
    bus = _FullTxQueueBus()
    drive._port = types.SimpleNamespace(bus=bus)  # type: ignore[assignment]
    try:
        arbitration_id, data = encode_error_frame("bus_off")
        drive.handle_frame(can.Message(arbitration_id=arbitration_id, data=data, is_error_frame=True))
        for _ in range(5):
            drive._send_command(0.0, 0.0, enable=False)
        assert drive.stats().sends_failed == 5
        assert stream_faults(drive) == {"bus:bus_off"}
        clock.advance(0.1)
        run_controller(drive, clock, 1, start=10)
        assert stream_faults(drive) == set()  # resumed as soon as heard: no fault_hold_ms after the failures
        drive._send_command(0.0, 0.0, enable=False)  # outside bus-off a failed send holds the wheels
        assert stream_faults(drive) == {"bus:send_failed"}
    finally:
        bus.shutdown()
