"""Known-answer tests for the drive DBC codec: literal wire bytes for every message."""

from __future__ import annotations

import contextlib
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from marted.drivers.can.codec import (
    CodecError,
    ControllerState,
    ControllerStatusFrame,
    CounterCheck,
    DriveCodec,
    DriveCommandFrame,
    HeartbeatFrame,
    NmtState,
    WheelOdometryFrame,
    WheelSpeedFrame,
    crc8_sae_j1850,
    frame_crc,
    wrap_delta,
)
from marted.drivers.can.errorframes import ERROR_FRAME_CONDITIONS, decode_error_frame, encode_error_frame
from marted.errors import DeviceNotFound, ProtocolError

DBC = Path(__file__).resolve().parents[3] / "configs" / "marted_drive.dbc"
_CODEC = DriveCodec.from_file(DBC)  # for the property tests (no function-scoped fixtures there)


@pytest.fixture(scope="module")
def codec() -> DriveCodec:
    return DriveCodec.from_file(DBC)


def test_crc8_sae_j1850_check_value() -> None:
    # The catalogue check value of CRC-8/SAE-J1850 over "123456789".
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"") == 0x00


def test_drive_command_known_answer(codec: DriveCodec) -> None:
    data = codec.encode_command(0.3, -0.3, True, 5)
    # 300 = 0x012C, -300 = 0xFED4 (int16 LE, 1 mm/s); enable bit 32; counter 5 in byte 6.
    assert data == bytes.fromhex("2c01d4fe0100058b")
    assert struct.unpack_from("<hhB", data) == (300, -300, 1)
    assert data[7] == frame_crc(0x100, data)
    assert codec.decode(0x100, data) == DriveCommandFrame(0.3, -0.3, True, 5)


def test_drive_command_clamps_to_signal_range_and_wraps_counter(codec: DriveCodec) -> None:
    data = codec.encode_command(9.0, -9.0, False, 17)
    assert data == bytes.fromhex("dc0524fa00000101")  # +-1500 mm/s: the DBC range, counter 17 % 16
    assert codec.decode(0x100, data) == DriveCommandFrame(1.5, -1.5, False, 1)


def test_wheel_odometry_known_answer_and_wrap(codec: DriveCodec) -> None:
    data = codec.encode_odometry(12.345, -8388.609, 3)
    # 12345 mm = 0x003039 (int24 LE); -8388609 mm wraps to +8388607 = 0x7FFFFF.
    assert data == bytes.fromhex("393000ffff7f03d4")
    assert codec.decode(0x181, data) == WheelOdometryFrame(12.345, 8388.607, 3)


def test_wheel_speed_known_answer(codec: DriveCodec) -> None:
    data = codec.encode_speed(0.25, -0.1, 3.5, 70.0, 15)
    # 250, -100 mm/s; 3.5 A / 0.25 = 14; 70 A clamps to 63.75 A = 255.
    assert data == bytes.fromhex("fa009cff0eff0f82")
    assert codec.decode(0x182, data) == WheelSpeedFrame(0.25, -0.1, 3.5, 63.75, 15)


def test_controller_status_known_answer(codec: DriveCodec) -> None:
    data = codec.encode_status(ControllerState.RUNNING, ("overcurrent_left", "command_invalid"), 24.5, 41.4,
                               300, 2)
    # state 2; fault bits 8 and 15 -> 0x81; 2450 cV = 0x0992; 41 degC; rx errors saturate at 255.
    assert data == bytes.fromhex("0281920929ff0241")
    assert codec.decode(0x190, data) == ControllerStatusFrame(
        ControllerState.RUNNING, ("overcurrent_left", "command_invalid"), 24.5, 41.0, 255, 2)


def test_heartbeat_known_answer(codec: DriveCodec) -> None:
    assert codec.heartbeat_id(16) == 0x710
    assert codec.encode_heartbeat(NmtState.OPERATIONAL) == b"\x05"
    assert codec.decode(0x710, b"\x05") == HeartbeatFrame(16, NmtState.OPERATIONAL)
    assert codec.decode(0x701, b"\x00") == HeartbeatFrame(1, NmtState.BOOTUP)


def test_cycle_times_come_from_the_dbc(codec: DriveCodec) -> None:
    assert codec.cycle_time_ms(0x100) == 50.0
    assert codec.cycle_time_ms(0x181) == 20.0
    assert codec.cycle_time_ms(0x190) == 100.0


def test_bad_crc_is_refused(codec: DriveCodec) -> None:
    data = bytearray(codec.encode_command(0.1, 0.1, True, 1))
    data[0] ^= 0x01
    with pytest.raises(CodecError, match=r"frame 0x100: CRC 0x[0-9A-F]{2}, expected 0x[0-9A-F]{2}"):
        codec.decode(0x100, bytes(data))


def test_crc_covers_the_id(codec: DriveCodec) -> None:
    # The same payload under another protected ID must not pass (a frame cannot be misrouted).
    data = codec.encode_speed(0.0, 0.0, 0.0, 0.0, 1)
    with pytest.raises(CodecError, match="CRC"):
        codec.decode(0x181, data)


@pytest.mark.parametrize(("frame_id", "data", "message"), [
    (0x100, b"\x00" * 7, "frame 0x100: length 7, expected 8"),
    (0x181, b"", "frame 0x181: length 0, expected 8"),
    (0x123, b"\x00" * 8, "frame 0x123 is not a drive frame"),
    (0x710, b"\x05\x00", "heartbeat 0x710: length 2, expected 1"),
    (0x710, b"\x09", "heartbeat 0x710: unknown NMT state 9"),
])
def test_malformed_frames(codec: DriveCodec, frame_id: int, data: bytes, message: str) -> None:
    with pytest.raises(CodecError, match=message):
        codec.decode(frame_id, data)


def test_unknown_state_in_status(codec: DriveCodec) -> None:
    data = bytearray(8)
    data[0] = 9
    data[7] = frame_crc(0x190, bytes(data))
    with pytest.raises(CodecError, match="controller status: unknown state 9"):
        codec.decode(0x190, bytes(data))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(codec: DriveCodec, bad: float) -> None:
    with pytest.raises(ValueError, match="left_m_s must be a finite number"):
        codec.encode_command(bad, 0.0, True, 0)
    with pytest.raises(ValueError, match="right_m must be a finite number"):
        codec.encode_odometry(0.0, bad, 0)


def test_unknown_fault_name_is_refused(codec: DriveCodec) -> None:
    with pytest.raises(ValueError, match=r"unknown controller fault\(s\) \['melted'\]"):
        codec.encode_status(ControllerState.FAULT, ("melted",), 24.0, 20.0, 0, 0)


def test_missing_and_broken_dbc(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match=r"DBC file .* not found: set can\.dbc_path"):
        DriveCodec.from_file(tmp_path / "absent.dbc")
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ 256 Oops: 8 X\n SG_ A : 0|16@1- (0.001,0) [-1|1] \"\" Y\nnot dbc at all {{{\n")
    with pytest.raises(ProtocolError, match="does not parse"):
        DriveCodec.from_file(broken)


def test_wrap_delta_across_the_24_bit_boundary() -> None:
    assert wrap_delta(-8388.600, 8388.600) == pytest.approx(0.016)
    assert wrap_delta(8388.600, -8388.600) == pytest.approx(-0.016)
    assert wrap_delta(1.250, 1.000) == pytest.approx(0.250)


def test_counter_check() -> None:
    check = CounterCheck()
    assert [check.check(c) for c in (14, 15, 0, 0, 3)] == [0, 0, 0, -1, 2]
    assert (check.repeated, check.lost) == (1, 2)
    check.reset()
    assert check.check(7) == 0


def test_socketcan_error_frames() -> None:
    # CAN_ERR_BUSOFF; CAN_ERR_CRTL with TX passive in data[1]; CAN_ERR_RESTARTED.
    assert decode_error_frame(0x040, bytes(8)) == ("bus_off",)
    assert decode_error_frame(0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0])) == ("error_passive",)
    assert decode_error_frame(0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0])) == ("error_warning",)
    assert decode_error_frame(0x100, b"") == ("restarted",)
    assert decode_error_frame(0x0A0, bytes(8)) == ("no_ack", "bus_error")
    # CAN_ERR_CRTL_ACTIVE (0x40): back to error-active.
    assert decode_error_frame(0x004, bytes([0, 0x40, 0, 0, 0, 0, 0, 0])) == ("error_active",)


def test_error_frames_as_the_kernel_builds_them() -> None:
    assert encode_error_frame("bus_off") == (0x040, bytes(8))
    assert encode_error_frame("error_passive") == (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
    assert encode_error_frame("no_ack", "bus_error") == (0x0A0, bytes(8))
    for name in ERROR_FRAME_CONDITIONS:
        assert decode_error_frame(*encode_error_frame(name)) == (name,)
    with pytest.raises(ValueError, match=r"^unknown error-frame condition\(s\) \['bus_of'\]; known: \['tx_timeout', "):
        encode_error_frame("bus_off", "bus_of")
    with pytest.raises(ValueError, match=r"^an error frame reports at least one condition$"):
        encode_error_frame()


@given(left=st.floats(-3, 3), right=st.floats(-3, 3), enable=st.booleans(), counter=st.integers(0, 1000))
def test_command_round_trip(left: float, right: float, enable: bool, counter: int) -> None:
    codec = _CODEC
    frame = codec.decode(0x100, codec.encode_command(left, right, enable, counter))
    assert isinstance(frame, DriveCommandFrame)
    assert frame.left_m_s == pytest.approx(min(1.5, max(-1.5, left)), abs=0.0005 + 1e-12)
    assert frame.right_m_s == pytest.approx(min(1.5, max(-1.5, right)), abs=0.0005 + 1e-12)
    assert (frame.enable, frame.counter) == (enable, counter % 16)


@given(frame_id=st.sampled_from([0x100, 0x181, 0x182, 0x190, 0x701, 0x710, 0x555]),
       data=st.binary(max_size=9))
def test_arbitrary_bytes_only_raise_codec_error(frame_id: int, data: bytes) -> None:
    codec = _CODEC
    with contextlib.suppress(CodecError):
        codec.decode(frame_id, data)
