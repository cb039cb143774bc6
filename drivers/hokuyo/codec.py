"""SCIP 2.0, the Hokuyo UTM-30LX-EW protocol: commands and encoding as pure functions over bytes.

Wire facts (hardware.md section 3; SCIP 2.0 specification):

* host -> sensor: ``CMD + params [+ ";" + tag of at most 16 chars] + LF`` (CR or CRLF accepted);
* sensor -> host: echo line, status line (2 chars + sum char), data lines (each with a sum char),
  then one blank line, so every reply ends in two LFs;
* sum char: ``chr((sum(line) & 0x3F) + 0x30)``; in ``KEY:VALUE;S`` info lines it covers ``KEY:VALUE``;
* numbers: 6 bits a char (``ord(c) - 0x30``), big-endian, 2, 3 or 4 chars wide;
* data: the encoded string cut into lines of 64 chars + sum + LF (a value may straddle two lines).

Replies are in :mod:`.replies`, scan payloads in :mod:`.scans`, time stamps in :mod:`.timesync`.
Every error raised here is a :class:`ScipError` (a :class:`marted.errors.ProtocolError`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.errors import ProtocolError
from marted.geometry import LIDAR_FRONT_STEP, LIDAR_STEP_RAD, LIDAR_STEPS, LIDAR_STEPS_PER_REV

LF = 0x0A
CR = 0x0D
CHAR_BASE = 0x30
LINE_CHARS = 64
TAG_MAX_CHARS = 16
TIMESTAMP_BITS = 24
TIMESTAMP_MODULUS = 1 << TIMESTAMP_BITS  # the sensor's ms counter wraps every 2^24 ms (~4.66 h)
DMIN_MM = 23  # distances below DMIN are error codes (PP ``DMIN:23``)
STEP_COUNT = LIDAR_STEPS  # AMIN 0 .. AMAX 1080
FRONT_STEP = LIDAR_FRONT_STEP
STEPS_PER_REV = LIDAR_STEPS_PER_REV
STEP_RAD = LIDAR_STEP_RAD

UInt32Array = npt.NDArray[np.uint32]

STATUS_MEANINGS: dict[str, str] = {
    "00": "ok",
    "99": "data follows",
    "01": "bad start step",
    "02": "bad end step (or: already in that state)",
    "03": "bad cluster count",
    "04": "end step out of range",
    "05": "end step below start step",
    "06": "bad skip count",
    "07": "bad scan count",
    "0A": "command error",
    "0B": "command error",
    "0C": "command error",
    "0D": "undefined command",
    "0E": "undefined command",
    "0F": "command error",
    "0G": "string of more than 16 chars",
    "0H": "string with invalid chars",
    "0I": "command error",
    "10": "denied (laser off or device state)",
}


class ScipError(ProtocolError):
    """Bytes that do not follow SCIP 2.0."""


class ChecksumError(ScipError):
    """A line whose sum char does not match its bytes."""

    def __init__(self, line: bytes, expected: int, got: int) -> None:
        self.line = line
        self.expected = expected
        self.got = got
        super().__init__(f"bad sum char {chr(got)!r} (expected {chr(expected)!r}) on line {line[:24]!r}")


class FramingError(ScipError):
    """A reply with the wrong structure: missing lines, wrong lengths, an unknown echo."""


class EncodingError(ScipError):
    """A char outside the 6-bit alphabet, or a value that does not fit its width."""


class ScipStatusError(ScipError):
    """The sensor answered a command with an error status."""

    def __init__(self, command: str, status: str) -> None:
        self.command = command
        self.status = status
        meaning = STATUS_MEANINGS.get(status, "unknown status")
        super().__init__(f"{command!r} refused with status {status!r} ({meaning})")


# ---------------------------------------------------------------------------------------------
# Sum chars and 6-bit numbers
# ---------------------------------------------------------------------------------------------


def sum_char(data: bytes) -> int:
    """The sum char of ``data``: the low 6 bits of the byte sum, plus 0x30."""
    return (sum(data) & 0x3F) + CHAR_BASE


def check_sum(line: bytes) -> bytes:
    """The content of ``line`` (its last byte is the sum char); raises ChecksumError."""
    if len(line) < 2:
        raise FramingError(f"line too short for a sum char: {line!r}")
    content, got = line[:-1], line[-1]
    expected = sum_char(content)
    if got != expected:
        raise ChecksumError(line, expected, got)
    return content


def encode_int(value: int, width: int) -> bytes:
    """``value`` in ``width`` chars of 6 bits, big-endian (1234 -> ``CB``)."""
    if width < 1:
        raise EncodingError(f"width must be positive (got {width})")
    if not 0 <= value < 1 << (6 * width):
        raise EncodingError(f"{value} does not fit {width} chars (0..{(1 << (6 * width)) - 1})")
    out = bytearray(width)
    for i in range(width - 1, -1, -1):
        out[i] = (value & 0x3F) + CHAR_BASE
        value >>= 6
    return bytes(out)


def decode_int(chars: bytes) -> int:
    """The number encoded in ``chars`` (``1Dh`` -> 5432)."""
    if not chars:
        raise EncodingError("no chars to decode")
    value = 0
    for c in chars:
        d = c - CHAR_BASE
        if not 0 <= d <= 0x3F:
            raise EncodingError(f"char {chr(c)!r} (0x{c:02x}) is outside the SCIP alphabet 0x30..0x6f")
        value = (value << 6) | d
    return value


def encode_values(values: npt.ArrayLike, width: int) -> bytes:
    """Many values, each in ``width`` chars, concatenated (vectorized)."""
    v = np.asarray(values)
    if v.ndim != 1:
        raise EncodingError(f"values must be one-dimensional (got shape {v.shape})")
    if v.size and (not np.issubdtype(v.dtype, np.integer)):
        raise EncodingError(f"values must be integers (got {v.dtype})")
    v = v.astype(np.int64)
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * width)):
        raise EncodingError(f"a value does not fit {width} chars (range {v.min()}..{v.max()})")
    shifts = np.arange(width - 1, -1, -1, dtype=np.int64) * 6
    chars = ((v[:, None] >> shifts[None, :]) & 0x3F) + CHAR_BASE
    return bytes(chars.astype(np.uint8).tobytes())


def decode_values(payload: bytes | npt.NDArray[np.uint8], width: int) -> UInt32Array:
    """The values of a single-echo payload (concatenated data without sums or LFs)."""
    buf = np.frombuffer(payload, dtype=np.uint8) if isinstance(payload, bytes | bytearray) else payload
    if buf.size % width:
        raise FramingError(f"{buf.size} data chars is not a multiple of the value width {width}")
    digits = buf - np.uint8(CHAR_BASE)  # wraps below 0x30 to > 0x3F
    if digits.size and digits.max() > 0x3F:
        bad = int(buf[int(np.argmax(digits > 0x3F))])
        raise EncodingError(f"char {chr(bad)!r} (0x{bad:02x}) is outside the SCIP alphabet 0x30..0x6f")
    d = digits.astype(np.uint32).reshape(-1, width)
    out = d[:, 0].copy()
    for k in range(1, width):
        out = (out << np.uint32(6)) | d[:, k]
    return out


# ---------------------------------------------------------------------------------------------
# Data lines
# ---------------------------------------------------------------------------------------------


def encode_data_lines(payload: bytes) -> bytes:
    """Cut ``payload`` into lines of 64 chars + sum char + LF (the last line holds the rest)."""
    out = bytearray()
    for i in range(0, len(payload), LINE_CHARS):
        chunk = payload[i:i + LINE_CHARS]
        out += chunk
        out.append(sum_char(chunk))
        out.append(LF)
    return bytes(out)


def join_data_lines(block: bytes) -> npt.NDArray[np.uint8]:
    """Check the sum char of every line of ``block`` (lines ending in LF) and concatenate them.

    Vectorized: one byte sum per line with ``np.add.reduceat``, so a 51-line scan costs a few
    microseconds instead of a Python loop over lines.
    """
    buf = np.frombuffer(block, dtype=np.uint8)
    if buf.size == 0:
        return buf
    if buf[-1] != LF:
        raise FramingError("data block does not end in LF")
    ends = np.flatnonzero(buf == LF)
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    lengths = ends - starts  # content + sum char
    if lengths.min() < 2:
        raise FramingError("empty data line inside a reply")
    if lengths.max() > LINE_CHARS + 1:
        raise FramingError(f"data line longer than {LINE_CHARS} chars + sum")
    sums = np.add.reduceat(buf, starts, dtype=np.int64)
    got = buf[ends - 1].astype(np.int64)
    expected = ((sums - got - LF) & 0x3F) + CHAR_BASE
    bad = np.flatnonzero(expected != got)
    if bad.size:
        k = int(bad[0])
        line = bytes(buf[starts[k]:ends[k]])
        raise ChecksumError(line, int(expected[k]), int(got[k]))
    keep = np.ones(buf.size, dtype=np.bool_)
    keep[ends] = False
    keep[ends - 1] = False
    return buf[keep]


# ---------------------------------------------------------------------------------------------
# Commands (host -> sensor)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    """One host command line: ``code`` (2 letters), ``params`` and an optional ``tag``."""

    code: str
    params: str = ""
    tag: str | None = None

    @property
    def text(self) -> str:
        return self.code + self.params + ("" if self.tag is None else ";" + self.tag)


def _check_tag(tag: str) -> None:
    if len(tag) > TAG_MAX_CHARS:
        raise EncodingError(f"tag {tag!r} is longer than {TAG_MAX_CHARS} chars")
    if any(not 0x20 <= ord(c) <= 0x7E or c == ";" for c in tag):
        raise EncodingError(f"tag {tag!r} must be printable ASCII without ';'")


def encode_command(code: str, params: str = "", tag: str | None = None) -> bytes:
    """``code + params [+ ';' + tag] + LF`` as bytes."""
    if len(code) != 2 or not code.isascii() or not code.isalpha() or not code.isupper():
        raise EncodingError(f"command code must be two capital letters (got {code!r})")
    if not params.isascii() or any(not 0x21 <= ord(c) <= 0x7E or c == ";" for c in params):
        raise EncodingError(f"command parameters must be printable ASCII without ';' (got {params!r})")
    if tag is not None:
        _check_tag(tag)
    return (Command(code, params, tag).text + "\n").encode("ascii")


def parse_command(line: bytes) -> Command:
    """A host command line as the sensor reads it (the line ending may be LF, CR or CRLF)."""
    text = line.rstrip(b"\r\n")
    if b"\n" in text or b"\r" in text:
        raise FramingError(f"more than one command in {line!r}")
    try:
        s = text.decode("ascii")
    except UnicodeDecodeError as err:
        raise EncodingError(f"command is not ASCII: {line[:24]!r}") from err
    if len(s) < 2:
        raise FramingError(f"command too short: {s!r}")
    body, sep, tag = s.partition(";")
    if sep:
        _check_tag(tag)
    return Command(body[:2], body[2:], tag if sep else None)


def md_params(first_step: int, last_step: int, cluster: int = 0, skip: int = 0, scans: int = 0) -> str:
    """Parameters of ``MDssssEEEEccSNN`` (``scans`` 0 streams until QT)."""
    for name, value, hi in (("first_step", first_step, 9999), ("last_step", last_step, 9999),
                            ("cluster", cluster, 99), ("skip", skip, 9), ("scans", scans, 99)):
        if not 0 <= value <= hi:
            raise EncodingError(f"{name} must be in 0..{hi} (got {value})")
    return f"{first_step:04d}{last_step:04d}{cluster:02d}{skip:01d}{scans:02d}"


def gd_params(first_step: int, last_step: int, cluster: int = 0) -> str:
    """Parameters of ``GDssssEEEEcc``."""
    return md_params(first_step, last_step, cluster)[:10]
