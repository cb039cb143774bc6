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


def test_command_frame_literal_bytes() -> None:
    frame = p.encode_command(KEY, 0x0A0B0C0D, 0x01020304, p.Command.ESTOP)
    head = b"MT\x02\x01\x0a\x0b\x0c\x0d\x01\x02\x03\x04\x05"
    assert frame == head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]
    assert len(frame) == p.FRAME_BYTES[p.Kind.COMMAND] == 29
    decoded = p.decode(KEY, frame)
    assert (decoded.kind, decoded.session, decoded.counter, decoded.command) == (
        p.Kind.COMMAND, 0x0A0B0C0D, 0x01020304, p.Command.ESTOP)


def test_hello_and_challenge_literal_bytes() -> None:
    hello = p.encode_hello(KEY, 0x1122334455667788)
    head = b"MT\x02\x04" + bytes(8) + b"\x11\x22\x33\x44\x55\x66\x77\x88"
    assert hello == head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]
    assert len(hello) == p.FRAME_BYTES[p.Kind.HELLO] == 36
    assert p.decode(KEY, hello).nonce == 0x1122334455667788
    challenge = p.encode_challenge(KEY, 0xCAFE0001, 1, 0x0A0B0C0D, 7, p.Reason.UNKNOWN_SESSION)
    head = (b"MT\x02\x05\xca\xfe\x00\x01\x00\x00\x00\x01" + b"\x0a\x0b\x0c\x0d"
            + b"\x00\x00\x00\x00\x00\x00\x00\x07\x01")
    assert challenge == head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]
    assert len(challenge) == p.FRAME_BYTES[p.Kind.CHALLENGE] == 41
    f = p.decode(KEY, challenge)
    assert (f.session, f.counter, f.echo_session, f.echo, f.reason) == (
        0xCAFE0001, 1, 0x0A0B0C0D, 7, p.Reason.UNKNOWN_SESSION)


def test_telemetry_roundtrip_and_size() -> None:
    t = p.Telemetry(mission_s=123.456, state="drive", x_m=3.217, y_m=1.894, yaw_rad=-2.5, progress=0.4567,
                    loads=2, pose_valid=True, estopped=False, paused=True, recording=True)
    frame = p.encode_telemetry(KEY, 9, 7, t)
    assert len(frame) == p.FRAME_BYTES[p.Kind.TELEMETRY] == 43
    decoded = p.decode(KEY, frame)
    assert (decoded.session, decoded.counter) == (9, 7)
    back = decoded.telemetry
    assert back is not None
    assert back.state == "drive" and back.loads == 2 and back.paused and back.recording and not back.estopped
    assert back.mission_s == pytest.approx(123.456, abs=1e-3)
    assert (back.x_m, back.y_m) == pytest.approx((3.217, 1.894), abs=1e-3)
    assert back.yaw_rad == pytest.approx(-2.5, abs=math.radians(0.01))
    assert back.progress == pytest.approx(0.457, abs=1e-3)


def test_telemetry_survives_bad_numbers() -> None:
    t = p.Telemetry(mission_s=float("nan"), state="warp_drive", x_m=float("nan"), y_m=99.0, yaw_rad=float("inf"),
                    progress=7.0, loads=1000)
    back = p.decode(KEY, p.encode_telemetry(KEY, 1, 1, t)).telemetry
    assert back is not None
    assert back.state == "other" and not back.pose_valid
    assert back.y_m == pytest.approx(32.767) and back.progress == 1.0 and back.loads == 255 and back.mission_s == 0.0


def test_ack_roundtrip() -> None:
    f = p.decode(KEY, p.encode_ack(KEY, 3, 10, 9, p.Outcome.REFUSED, "safe_stop"))
    assert len(p.encode_ack(KEY, 3, 10, 9, p.Outcome.REFUSED, "safe_stop")) == p.FRAME_BYTES[p.Kind.ACK] == 34
    assert (f.kind, f.session, f.acked_counter, f.outcome, f.state) == (p.Kind.ACK, 3, 9, p.Outcome.REFUSED,
                                                                        "safe_stop")


def _sealed(fmt: str, *fields: object) -> bytes:
    head = struct.pack(fmt, *fields)
    return head + hmac.new(KEY, head, hashlib.sha256).digest()[:16]


GOOD = p.encode_command(KEY, 3, 5, p.Command.START)


@pytest.mark.parametrize(("data", "reason", "detail"), [
    (b"", "truncated", "0 bytes"),
    (b"MT\x02", "truncated", "3 bytes"),
    (GOOD[:-1], "truncated", "command frame of 28 bytes, expected 29"),
    (GOOD + b"\x00", "garbage", "command frame of 30 bytes, expected 29"),
    (b"XX" + GOOD[2:], "garbage", "bad magic"),
    (b"MT\x01" + GOOD[3:], "version", "version 1, expected 2"),
    (b"MT\x02\x09" + GOOD[4:], "garbage", "unknown kind 9"),
    (p.encode_command(bytes(32), 3, 5, p.Command.START), "bad_tag", "authentication failed"),
    (GOOD[:12] + b"\x05" + GOOD[13:], "bad_tag", "authentication failed"),  # START altered to ESTOP
    (GOOD[:7] + b"\x04" + GOOD[8:], "bad_tag", "authentication failed"),  # another session
    (_sealed(">2sBBIIB", b"MT", 2, 1, 3, 5, 99), "garbage", "unknown command 99"),
    (_sealed(">2sBBIIB", b"MT", 2, 1, 0, 5, 5), "garbage", "command frame outside a session"),
    (_sealed(">2sBBIIB", b"MT", 2, 1, 3, 0, 5), "garbage", "command frame outside a session"),
    (_sealed(">2sBBIIQ", b"MT", 2, 4, 3, 0, 1), "garbage", "hello frame with a session or counter"),
    (_sealed(">2sBBIIIQB", b"MT", 2, 5, 3, 1, 0, 1, 9), "garbage", "unknown challenge reason 9"),
    (_sealed(">2sBBIIIBB", b"MT", 2, 2, 3, 1, 1, 7, 0), "garbage", "unknown outcome 7"),
])
def test_bad_frames_rejected_with_reason(data: bytes, reason: str, detail: str) -> None:
    with pytest.raises(p.FrameRejected) as info:
        p.decode(KEY, data)
    assert info.value.reason == reason
    assert detail in str(info.value)


@given(st.binary(max_size=80))
def test_random_bytes_never_escape_as_other_errors(data: bytes) -> None:
    with contextlib.suppress(p.FrameRejected):
        p.decode(KEY, data)


@given(st.sampled_from(sorted(p.FRAME_BYTES.values())).flatmap(lambda n: st.binary(min_size=n - 16, max_size=n - 16)))
def test_authentic_frames_of_any_content_never_escape_as_other_errors(head: bytes) -> None:
    """Frames with a valid tag over arbitrary headers and bodies: only FrameRejected or a frame."""
    data = b"MT\x02" + head[3:] + hmac.new(KEY, b"MT\x02" + head[3:], hashlib.sha256).digest()[:16]
    with contextlib.suppress(p.FrameRejected):
        p.decode(KEY, data)


def test_session_table_opens_fresh_sessions_and_keeps_active_ones() -> None:
    ids = iter([0, 7, 7, 8, *range(100, 200)])
    table = p.SessionTable(max_active=2, max_pending=3, random_u32=lambda: next(ids))
    first = table.offer((0, 1))
    assert first.id == 7  # 0 is never a session; a duplicate draw is drawn again
    assert table.offer((0, 1)) is first  # a resent (or replayed) HELLO: the same session
    second = table.offer((0, 2))
    assert second.id == 8
    table.accept(first, 5)
    assert first.last_rx == 5 and table.get(7) is first
    table.accept(first, 3)  # an e-stop with an old counter never lowers the mark
    assert first.last_rx == 5
    for nonce in range(10, 20):  # a flood of HELLOs evicts pending sessions, not the active one
        table.offer((0, nonce))
    assert table.get(7) is first and table.get(8) is None and len(table) == 1 + 3
    for nonce in (30, 31):
        table.accept(table.offer((0, nonce)), 1)
    assert table.get(7) is None and len(table) == 2 + 2  # the least recently used active session went
    assert first.next_tx() == 1 and first.next_tx() == 2


def test_session_ids_are_random_per_table() -> None:
    a, b = p.SessionTable(), p.SessionTable()
    ids = {a.offer((0, n)).id for n in range(8)} | {b.offer((0, n)).id for n in range(8)}
    assert len(ids) == 16 and 0 not in ids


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
