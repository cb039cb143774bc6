"""Operator wire format: literal bytes, authentication, replay protection, key files."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import math
import os
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from marted.operator import protocol as p

KEY = bytes(range(32))
WALL_S = 1_800_000_000.0


def test_command_frame_literal_bytes() -> None:
    frame = p.encode_command(KEY, 0x0102030405060708, p.Command.ESTOP)
    head = b"MT\x01\x01\x01\x02\x03\x04\x05\x06\x07\x08\x05"
    assert frame == head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]
    assert len(frame) == p.FRAME_BYTES[p.Kind.COMMAND] == 29
    decoded = p.decode(KEY, frame)
    assert (decoded.kind, decoded.counter, decoded.command) == (p.Kind.COMMAND, 0x0102030405060708, p.Command.ESTOP)


def test_telemetry_roundtrip_and_size() -> None:
    t = p.Telemetry(mission_s=123.456, state="drive", x_m=3.217, y_m=1.894, yaw_rad=-2.5, progress=0.4567,
                    loads=2, pose_valid=True, estopped=False, paused=True, recording=True)
    frame = p.encode_telemetry(KEY, 7, t)
    assert len(frame) == p.FRAME_BYTES[p.Kind.TELEMETRY] == 43
    back = p.decode(KEY, frame).telemetry
    assert back is not None
    assert back.state == "drive" and back.loads == 2 and back.paused and back.recording and not back.estopped
    assert back.mission_s == pytest.approx(123.456, abs=1e-3)
    assert (back.x_m, back.y_m) == pytest.approx((3.217, 1.894), abs=1e-3)
    assert back.yaw_rad == pytest.approx(-2.5, abs=math.radians(0.01))
    assert back.progress == pytest.approx(0.457, abs=1e-3)


def test_telemetry_survives_bad_numbers() -> None:
    t = p.Telemetry(mission_s=float("nan"), state="warp_drive", x_m=float("nan"), y_m=99.0, yaw_rad=float("inf"),
                    progress=7.0, loads=1000)
    back = p.decode(KEY, p.encode_telemetry(KEY, 1, t)).telemetry
    assert back is not None
    assert back.state == "other" and not back.pose_valid
    assert back.y_m == pytest.approx(32.767) and back.progress == 1.0 and back.loads == 255 and back.mission_s == 0.0


def test_ack_roundtrip() -> None:
    f = p.decode(KEY, p.encode_ack(KEY, 10, 9, p.Outcome.REFUSED, "safe_stop"))
    assert (f.kind, f.acked_counter, f.outcome, f.state) == (p.Kind.ACK, 9, p.Outcome.REFUSED, "safe_stop")


@pytest.mark.parametrize(("data", "reason"), [
    (b"", "truncated"),
    (b"MT\x01", "truncated"),
    (p.encode_command(KEY, 5, p.Command.START)[:-1], "truncated"),
    (p.encode_command(KEY, 5, p.Command.START) + b"\x00", "garbage"),
    (b"XX" + p.encode_command(KEY, 5, p.Command.START)[2:], "garbage"),
    (b"MT\x02" + p.encode_command(KEY, 5, p.Command.START)[3:], "version"),
    (b"MT\x01\x09" + p.encode_command(KEY, 5, p.Command.START)[4:], "garbage"),
    (p.encode_command(bytes(32), 5, p.Command.START), "bad_tag"),
    (p.encode_command(KEY, 5, p.Command.START)[:12] + b"\x05" + p.encode_command(KEY, 5, p.Command.START)[13:],
     "bad_tag"),
])
def test_bad_frames_rejected_with_reason(data: bytes, reason: str) -> None:
    with pytest.raises(p.FrameRejected) as info:
        p.decode(KEY, data)
    assert info.value.reason == reason


def test_authentic_frame_with_unknown_command_is_garbage() -> None:
    head = struct.pack(">2sBBQB", b"MT", 1, 1, 5, 99)
    frame = head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]
    with pytest.raises(p.FrameRejected, match="unknown command 99"):
        p.decode(KEY, frame)


@given(st.binary(max_size=80))
def test_random_bytes_never_escape_as_other_errors(data: bytes) -> None:
    with contextlib.suppress(p.FrameRejected):
        p.decode(KEY, data)


def test_replay_guard() -> None:
    g = p.ReplayGuard(max_skew_s=30.0)
    c = p.CounterSource()
    first = c.next(WALL_S)
    g.check(first, WALL_S)
    g.accept(first)
    with pytest.raises(p.FrameRejected, match="replayed"):
        g.check(first, WALL_S)
    second = c.next(WALL_S)  # same wall time: the source still moves forward
    assert second == first + 1
    g.check(second, WALL_S)
    g = p.ReplayGuard(max_skew_s=30.0)
    with pytest.raises(p.FrameRejected, match=r"stale: counter is -31.0 s from this clock \(limit 30 s\)"):
        g.check(int((WALL_S - 31.0) * 1e6), WALL_S)
    with pytest.raises(p.FrameRejected, match="stale"):
        g.check(int((WALL_S + 40) * 1e6), WALL_S)


def test_key_file_rules(tmp_path: Path) -> None:
    path = tmp_path / "operator.key"
    p.write_new_key(path)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert len(p.load_key(path)) == 32
    with pytest.raises(p.KeyFileError, match="exists already"):
        p.write_new_key(path)
    os.chmod(path, 0o640)
    with pytest.raises(p.KeyFileError, match=r"mode 0640 lets group or others in; run chmod 600"):
        p.load_key(path)
    os.chmod(path, 0o604)
    with pytest.raises(p.KeyFileError, match="mode 0604"):
        p.load_key(path)
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    os.chmod(short, 0o600)
    with pytest.raises(p.KeyFileError, match="key has 2 bytes, needs at least 32"):
        p.load_key(short)
    bad = tmp_path / "bad.key"
    bad.write_text("not hex at all\n")
    os.chmod(bad, 0o600)
    with pytest.raises(p.KeyFileError, match="expected the key as hex digits"):
        p.load_key(bad)
    with pytest.raises(p.KeyFileError, match="cannot read"):
        p.load_key(tmp_path / "missing.key")
