"""SCIP 2.0, the Hokuyo UTM-30LX-EW protocol, as pure functions over bytes (no I/O).

Wire facts (hardware.md section 3):

* host -> sensor: ``CMD + params [+ ";" + tag of at most 16 chars] + LF`` (CR or CRLF accepted);
* sensor -> host: echo line, status line (2 chars + sum char), data lines (each with a sum char),
  then one blank line, so every reply ends in two LFs;
* sum char: ``chr((sum(line) & 0x3F) + 0x30)``; in ``KEY:VALUE;S`` info lines it covers
  ``KEY:VALUE``;
* numbers: 6 bits a char (``ord(c) - 0x30``), big-endian, 2, 3 or 4 chars wide;
* data: the encoded string cut into lines of 64 chars + sum + LF (a value may straddle two lines);
  multi-echo steps (HD/HE/ND/NE) carry extra echoes prefixed by ``&``;
* intensity commands (GE/ME, HE/NE) send every echo as distance then intensity, 3 chars each
  (UTM-30LX-EW communication protocol specification, the GE/ME and HE/NE commands).

Every error raised here is a :class:`ScipError` (a :class:`marted.errors.ProtocolError`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.errors import ProtocolError
from marted.messages import RangeCode

LF = 0x0A
CR = 0x0D
ECHO_MARK = 0x26  # '&': an extra echo of the same step (multi-echo, ND)
CHAR_BASE = 0x30
LINE_CHARS = 64
TAG_MAX_CHARS = 16
TIMESTAMP_BITS = 24
TIMESTAMP_MODULUS = 1 << TIMESTAMP_BITS  # the sensor's ms counter wraps every 2^24 ms (~4.66 h)
DMIN_MM = 23  # distances below DMIN are error codes (PP ``DMIN:23``)
STEP_COUNT = 1081  # AMIN 0 .. AMAX 1080
FRONT_STEP = 540
STEPS_PER_REV = 1440
STEP_RAD = 2.0 * math.pi / STEPS_PER_REV

MAX_ECHOES = 3  # the UTM-30LX-EW reports up to three echoes a step

UInt32Array = npt.NDArray[np.uint32]


@dataclass(frozen=True, slots=True)
class ScanFormat:
    """How one scan command encodes a step: chars a value, intensity, extra echoes, streaming."""

    width: int
    intensity: bool = False  # every echo is a distance followed by its intensity
    multi_echo: bool = False  # extra echoes follow, each prefixed by '&'
    stream: bool = False  # MD-like (status 99 per scan, repeated) rather than GD-like (one reply)

    @property
    def values_per_echo(self) -> int:
        return 2 if self.intensity else 1


SCAN_FORMATS: dict[str, ScanFormat] = {
    "GD": ScanFormat(3), "GS": ScanFormat(2), "GE": ScanFormat(3, intensity=True),
    "HD": ScanFormat(3, multi_echo=True), "HE": ScanFormat(3, intensity=True, multi_echo=True),
    "MD": ScanFormat(3, stream=True), "MS": ScanFormat(2, stream=True),
    "ME": ScanFormat(3, intensity=True, stream=True),
    "ND": ScanFormat(3, multi_echo=True, stream=True),
    "NE": ScanFormat(3, intensity=True, multi_echo=True, stream=True),
}
# Commands whose data lines carry distances, and the width of one value in chars.
SCAN_WIDTH: dict[str, int] = {code: f.width for code, f in SCAN_FORMATS.items()}
STREAM_CODES = frozenset(code for code, f in SCAN_FORMATS.items() if f.stream)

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


def encode_multi_echo(steps: Sequence[Sequence[int]], width: int, values_per_echo: int = 1) -> bytes:
    """Multi-echo payload: each step's first echo, then ``&`` + echo for every extra echo.

    An echo is ``values_per_echo`` values (2 for HE/NE: distance, intensity); a step lists the
    values of all its echoes one after the other.
    """
    out = bytearray()
    k = values_per_echo
    for values in steps:
        if not values or len(values) % k:
            raise EncodingError(f"every step needs whole echoes of {k} value(s) (got {len(values)} values)")
        for e in range(0, len(values), k):
            if e:
                out.append(ECHO_MARK)
            for v in values[e:e + k]:
                out += encode_int(int(v), width)
    return bytes(out)


def decode_multi_echo(payload: bytes, width: int, values_per_echo: int = 1) -> tuple[tuple[int, ...], ...]:
    """Steps of a multi-echo payload, each a tuple of the values of its echoes (first echo first)."""
    steps: list[tuple[int, ...]] = []
    current: list[int] = []
    chars = width * values_per_echo
    i, n = 0, len(payload)
    while i < n:
        extra = payload[i] == ECHO_MARK
        if extra:
            if not current:
                raise FramingError("'&' before the first echo of any step")
            i += 1
        if i + chars > n:
            raise FramingError(f"multi-echo data ends inside an echo ({n - i} of {chars} chars)")
        values = [decode_int(payload[j:j + width]) for j in range(i, i + chars, width)]
        i += chars
        if extra:
            current.extend(values)
        else:
            if current:
                steps.append(tuple(current))
            current = values
    if current:
        steps.append(tuple(current))
    return tuple(steps)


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


# ---------------------------------------------------------------------------------------------
# Replies (sensor -> host)
# ---------------------------------------------------------------------------------------------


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


@dataclass(frozen=True, slots=True)
class ScanRequest:
    """The parameters of an MD/MS/ND/GD/GS command as echoed by the sensor."""

    code: str
    first_step: int
    last_step: int
    cluster: int
    skip: int = 0
    scans: int = 0  # in a data reply's echo: the scans still to come (0 with "until QT")
    tag: str | None = None

    @property
    def step_count(self) -> int:
        c = max(1, self.cluster)
        return (self.last_step - self.first_step) // c + 1

    @property
    def width(self) -> int:
        return SCAN_WIDTH[self.code]

    @property
    def format(self) -> ScanFormat:
        return SCAN_FORMATS[self.code]


def parse_scan_request(echo: bytes | str) -> ScanRequest:
    """Decode ``MDssssEEEEccSNN`` / ``GDssssEEEEcc`` (with an optional ``;tag``)."""
    text = echo.decode("ascii", errors="replace") if isinstance(echo, bytes) else echo
    body, sep, tag = text.partition(";")
    code, params = body[:2], body[2:]
    if code not in SCAN_FORMATS:
        raise FramingError(f"not a scan command: {text[:24]!r}")
    need = 13 if code in STREAM_CODES else 10
    if len(params) != need or not params.isdigit() or not params.isascii():
        raise FramingError(f"{code} needs {need} digits of parameters (got {params!r})")
    first, last, cluster = int(params[0:4]), int(params[4:8]), int(params[8:10])
    skip = int(params[10]) if need == 13 else 0
    scans = int(params[11:13]) if need == 13 else 0
    if last < first:
        raise FramingError(f"end step {last} below start step {first}")
    return ScanRequest(code, first, last, cluster, skip, scans, tag if sep else None)


@dataclass(frozen=True, slots=True)
class ScanData:
    """A decoded scan reply: sensor timestamp (24-bit ms) and one value per (clustered) step."""

    request: ScanRequest
    timestamp_ms: int
    values: UInt32Array  # first echo of every step
    echoes: tuple[tuple[int, ...], ...] | None = None  # distances of all echoes, multi-echo replies only
    intensities: UInt32Array | None = None  # of the first echo, intensity replies only
    echo_intensities: tuple[tuple[int, ...], ...] | None = None  # of all echoes (HE/NE)


def decode_scan(reply: Reply) -> ScanData:
    """Decode the timestamp and data of a streamed (status 99) or single (status 00) scan reply."""
    request = parse_scan_request(reply.echo)
    fmt = request.format
    check_status(reply, ("99" if fmt.stream else "00",))
    data = reply.data
    if len(data) < 6 or data[5] != LF:
        raise FramingError("scan reply without a 4-char timestamp line")
    timestamp_ms = decode_int(check_sum(data[:5]))
    payload = join_data_lines(data[6:])
    n = request.step_count
    k = fmt.values_per_echo
    if fmt.multi_echo:
        steps = decode_multi_echo(payload.tobytes(), fmt.width, k)
        if len(steps) != n:
            raise FramingError(f"expected {n} steps, got {len(steps)}")
        echoes = tuple(s[0::k] for s in steps)
        if max((len(e) for e in echoes), default=0) > MAX_ECHOES:
            raise FramingError(f"a step with more than {MAX_ECHOES} echoes")
        values = np.fromiter((e[0] for e in echoes), dtype=np.uint32, count=n)
        if not fmt.intensity:
            return ScanData(request, timestamp_ms, values, echoes)
        strengths = tuple(s[1::k] for s in steps)
        first = np.fromiter((e[0] for e in strengths), dtype=np.uint32, count=n)
        return ScanData(request, timestamp_ms, values, echoes, first, strengths)
    if payload.size != n * k * fmt.width:
        raise FramingError(f"expected {n * k} values ({n * k * fmt.width} chars), got {payload.size} chars")
    decoded = decode_values(payload, fmt.width)
    if not fmt.intensity:
        return ScanData(request, timestamp_ms, decoded)
    pairs = decoded.reshape(n, 2)
    return ScanData(request, timestamp_ms, pairs[:, 0].copy(), intensities=pairs[:, 1].copy())


def encode_scan_data(timestamp_ms: int, payload: bytes) -> bytes:
    """The data block of a scan reply: timestamp line, then the payload cut into lines."""
    return encode_timestamp_line(timestamp_ms) + encode_data_lines(payload)


def distances_to_ranges(values_mm: npt.NDArray[np.integer], dmin_mm: int = DMIN_MM
                        ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint8]]:
    """Metres (NaN where invalid) and :class:`RangeCode` per step from SCIP distances in mm.

    Values below DMIN are error codes, not distances: 1..5 keep their meaning, any other value
    below DMIN (0, 6..22) is reported as OTHER.
    """
    v = np.asarray(values_mm)
    invalid = v < dmin_mm
    codes = np.where(invalid, np.where((v >= 1) & (v <= 5), v, RangeCode.OTHER), RangeCode.VALID)
    ranges_m = np.where(invalid, np.nan, v * 1e-3)
    return ranges_m.astype(np.float64), codes.astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# Streaming: framing and the 24-bit timestamp
# ---------------------------------------------------------------------------------------------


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


class TimestampUnwrapper:
    """Turns the sensor's 24-bit ms counter into a monotonic ms count (handles the wrap).

    Successive timestamps are close together (25 ms a scan), so the shortest signed distance
    modulo 2^24 is the true step; a jump of more than half the range is taken as going back.
    """

    def __init__(self, first_raw_ms: int) -> None:
        if not 0 <= first_raw_ms < TIMESTAMP_MODULUS:
            raise EncodingError(f"timestamp {first_raw_ms} outside the 24-bit counter range")
        self._last_raw = first_raw_ms
        self._last = first_raw_ms

    def unwrap(self, raw_ms: int) -> int:
        if not 0 <= raw_ms < TIMESTAMP_MODULUS:
            raise EncodingError(f"timestamp {raw_ms} outside the 24-bit counter range")
        delta = (raw_ms - self._last_raw) % TIMESTAMP_MODULUS
        if delta >= TIMESTAMP_MODULUS // 2:
            delta -= TIMESTAMP_MODULUS
        self._last_raw = raw_ms
        self._last += delta
        return self._last


@dataclass(frozen=True, slots=True)
class TimeSync:
    """Offset between host seconds and the sensor counter: ``host_s = offset_s + unwrapped_ms/1000``."""

    offset_s: float
    sensor_ms: int  # raw counter of the best sample
    round_trip_s: float  # of the best sample: the offset is good to half of it
    samples: int


def estimate_time_offset(samples: Sequence[tuple[float, int, float]]) -> TimeSync:
    """Offset from TM1 samples ``(host_send_s, sensor_ms, host_receive_s)``.

    The counter was read somewhere between send and receive; the sample with the shortest round
    trip bounds that best, and its midpoint is the estimate (as NTP does). The counter truncates
    to whole ms, so the true sensor time is on average half a ms later than its reading.
    """
    if not samples:
        raise EncodingError("time sync needs at least one TM1 sample")
    best = min(samples, key=lambda s: s[2] - s[0])
    send_s, sensor_ms, recv_s = best
    if recv_s < send_s or not 0 <= sensor_ms < TIMESTAMP_MODULUS:
        raise EncodingError(f"impossible time sample {best}")
    mid_s = 0.5 * (send_s + recv_s)
    return TimeSync(offset_s=mid_s - (sensor_ms + 0.5) * 1e-3, sensor_ms=sensor_ms,
                    round_trip_s=recv_s - send_s, samples=len(samples))


class SensorTimeMapper:
    """Host seconds of the sensor's 24-bit stamps: the TM sync, the wrap, and clock drift.

    The sync fixes the offset once; the sensor's crystal then drifts against the host's (tens of
    ppm: 30 ms over a 10-minute run at 50 ppm). Transport delay is never negative and its
    minimum is steady, so the smallest ``arrival - stamp`` over each window of scans measures
    the drift: the offset is moved to keep that minimum where it was in the first window after
    the sync. A stamp later than its arrival is impossible and pulls the offset back at once.
    """

    def __init__(self, sync: TimeSync, window_scans: int = 40) -> None:
        if window_scans < 1:
            raise EncodingError(f"window_scans must be positive (got {window_scans})")
        self.offset_s = sync.offset_s
        self._unwrap = TimestampUnwrapper(sync.sensor_ms)
        self._window = window_scans
        self._base_lag_s: float | None = None
        self._window_min_s = math.inf
        self._in_window = 0
        self.corrections = 0

    def to_host_s(self, raw_ms: int, arrival_s: float) -> float:
        # The counter truncates: a stamp of n ms was latched anywhere in [n, n + 1), as the sync
        # assumes of its TM1 readings, so the stamp stands for n + 0.5.
        t_s = self.offset_s + (self._unwrap.unwrap(raw_ms) + 0.5) * 1e-3
        if t_s > arrival_s:
            self.offset_s -= t_s - arrival_s
            self.corrections += 1
            t_s = arrival_s
        self._window_min_s = min(self._window_min_s, arrival_s - t_s)
        self._in_window += 1
        if self._in_window >= self._window:
            if self._base_lag_s is None:
                self._base_lag_s = self._window_min_s
            else:
                self.offset_s += self._window_min_s - self._base_lag_s
            self._window_min_s = math.inf
            self._in_window = 0
        return t_s
