"""SCIP 2.0 replies (sensor -> host) as pure functions over bytes: building, parsing, framing.

A reply is the echo line, the status line (2 chars + sum char), data lines and one blank line
(SCIP 2.0 specification; hardware.md section 3). :class:`ReplyFramer` cuts a byte stream into
replies at the blank lines.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .codec import (
    TIMESTAMP_MODULUS,
    ChecksumError,
    EncodingError,
    FramingError,
    ScipStatusError,
    check_sum,
    encode_int,
    sum_char,
)


def status_line(status: str) -> bytes:
    raw = status.encode("ascii")
    if len(raw) != 2:
        raise EncodingError(f"status must be 2 chars (got {status!r})")
    return raw + bytes([sum_char(raw)]) + b"\n"


def encode_reply(echo: bytes, status: str, data: bytes = b"") -> bytes:
    """A whole reply: echo LF, status + sum LF, ``data`` (lines ending in LF), LF."""
    if b"\n" in echo:
        raise EncodingError("echo must be a single line")
    return echo + b"\n" + status_line(status) + data + b"\n"


def encode_info_lines(items: Iterable[tuple[str, str]]) -> bytes:
    """``KEY:VALUE;S`` lines (the sum covers ``KEY:VALUE``)."""
    out = bytearray()
    for key, value in items:
        content = f"{key}:{value}".encode("ascii")
        out += content + b";" + bytes([sum_char(content)]) + b"\n"
    return bytes(out)


def encode_timestamp_line(timestamp_ms: int) -> bytes:
    raw = encode_int(timestamp_ms % TIMESTAMP_MODULUS, 4)
    return raw + bytes([sum_char(raw)]) + b"\n"


@dataclass(frozen=True, slots=True)
class Reply:
    """One framed reply: the echo, the status (checked) and the raw data block."""

    echo: bytes
    status: str
    data: bytes  # data lines, each ending in its sum char and LF; sums not yet checked

    @property
    def code(self) -> str:
        return self.echo[:2].decode("ascii", errors="replace")

    def lines(self) -> list[bytes]:
        return self.data.split(b"\n")[:-1] if self.data else []


def parse_reply(raw: bytes) -> Reply:
    """Split one reply (ending in two LFs) into echo, status and data; the status sum is checked."""
    if not raw.endswith(b"\n\n"):
        raise FramingError("reply does not end in two LFs")
    first = raw.find(b"\n")
    second = raw.find(b"\n", first + 1)
    if second < 0 or second == len(raw) - 1:
        raise FramingError(f"reply without a status line: {raw[:32]!r}")
    echo = raw[:first]
    if len(echo) < 2:
        raise FramingError(f"echo line too short: {echo!r}")
    status_raw = raw[first + 1:second]
    if len(status_raw) != 3:
        raise FramingError(f"status line must be 2 chars + sum (got {status_raw!r})")
    status = check_sum(status_raw)
    try:
        status_text = status.decode("ascii")
    except UnicodeDecodeError as err:
        raise EncodingError(f"status is not ASCII: {status!r}") from err
    data = raw[second + 1:-1]
    if b"\n\n" in data:
        raise FramingError("blank line inside a reply")
    return Reply(echo=echo, status=status_text, data=data)


def check_status(reply: Reply, ok: Iterable[str] = ("00",)) -> str:
    """The status if it is one of ``ok``; otherwise raise ScipStatusError."""
    if reply.status not in tuple(ok):
        raise ScipStatusError(reply.echo.decode("ascii", errors="replace"), reply.status)
    return reply.status


def parse_info(reply: Reply) -> dict[str, str]:
    """The ``KEY:VALUE`` pairs of a VV, PP or II reply (each line's sum checked)."""
    info: dict[str, str] = {}
    for line in reply.lines():
        if len(line) < 3 or line[-2] != ord(";"):
            raise FramingError(f"info line is not KEY:VALUE;S: {line[:32]!r}")
        content, got = line[:-2], line[-1]
        expected = sum_char(content)
        if got != expected:
            raise ChecksumError(line, expected, got)
        key, sep, value = content.partition(b":")
        if not sep or not key:
            raise FramingError(f"info line without KEY: {line[:32]!r}")
        try:
            info[key.decode("ascii")] = value.decode("ascii")
        except UnicodeDecodeError as err:
            raise EncodingError(f"info line is not ASCII: {line[:32]!r}") from err
    return info



class ReplyFramer:
    """Cuts a byte stream into replies at each blank line (two LFs in a row).

    A stream that never produces a blank line (garbage, a cut cable) would grow without bound:
    past ``max_reply_bytes`` the buffer is discarded and a FramingError is returned in its place
    (errors are items of the result, in stream order, so replies around them are not lost); the
    next blank line resynchronizes the stream.
    """

    def __init__(self, max_reply_bytes: int = 16384) -> None:
        self.max_reply_bytes = max_reply_bytes
        self._buf = bytearray()

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes | FramingError]:
        self._buf += data
        items: list[bytes | FramingError] = []
        start = 0
        # The buffer always begins at a reply boundary, and a reply never starts with LF: stray
        # blank lines between replies are dropped.
        while self._buf[start:start + 1] == b"\n":
            start += 1
        while True:
            end = self._buf.find(b"\n\n", start)
            if end < 0:
                break
            if end + 2 - start > self.max_reply_bytes:
                items.append(FramingError(f"{end + 2 - start} bytes without a blank line: discarded"))
            else:
                items.append(bytes(self._buf[start:end + 2]))
            start = end + 2
            while self._buf[start:start + 1] == b"\n":
                start += 1
        del self._buf[:start]
        if len(self._buf) > self.max_reply_bytes:
            items.append(FramingError(f"{len(self._buf)} bytes without a blank line: discarded"))
            self._buf.clear()
        return items
