"""Scan replies of SCIP 2.0 (UTM-30LX-EW): the GD/GS/GE/HD/HE and MD/MS/ME/ND/NE payloads.

Every scan command sends a timestamp line, then the payload cut into data lines (:mod:`.codec`).
A step is one value of 2 or 3 chars (GS/MS: 2); intensity commands (GE/ME, HE/NE) send each echo
as distance then intensity; multi-echo commands (HD/HE, ND/NE) follow a step's first echo with
``&`` + echo for each extra one, up to three a step (UTM-30LX-EW communication protocol
specification, the GE/ME, HD/HE and ND/NE commands). Distances below DMIN are error codes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.messages import LidarScan, RangeCode

from .codec import (
    DMIN_MM,
    FRONT_STEP,
    LF,
    STEPS_PER_REV,
    EncodingError,
    FramingError,
    UInt32Array,
    check_sum,
    decode_int,
    decode_values,
    encode_data_lines,
    encode_int,
    join_data_lines,
)
from .replies import Reply, check_status, encode_timestamp_line

ECHO_MARK = 0x26  # '&': an extra echo of the same step (multi-echo)
MAX_ECHOES = 3  # the UTM-30LX-EW reports up to three echoes a step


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



def to_lidar_scan(data: ScanData, t_s: float, *, steps_per_rev: int = STEPS_PER_REV, front_step: int = FRONT_STEP,
                  dmin_mm: int = DMIN_MM, scan_period_s: float = 0.025) -> LidarScan:
    """A decoded reply as a :class:`LidarScan` at host time ``t_s``, with the sensor's PP geometry.

    A cluster of c steps is reported at its middle; every echo is kept (``echo_ranges_m``, NaN
    where a step has fewer than three), intensities as reported.
    """
    step_rad = 2.0 * math.pi / steps_per_rev
    req = data.request
    cluster = max(1, req.cluster)
    ranges_m, codes = distances_to_ranges(data.values, dmin_mm)
    intensities = None if data.intensities is None else data.intensities.astype(np.float64)
    echo_ranges_m = echo_intensities = None
    if data.echoes is not None:
        echo_mm = np.zeros((len(data.echoes), MAX_ECHOES), dtype=np.uint32)
        for k, step in enumerate(data.echoes):
            echo_mm[k, :len(step)] = step
        echo_ranges_m = np.where(echo_mm >= dmin_mm, echo_mm * 1e-3, np.nan)
        if data.echo_intensities is not None:
            echo_intensities = np.zeros(echo_mm.shape, dtype=np.float64)
            for k, step in enumerate(data.echo_intensities):
                echo_intensities[k, :len(step)] = step
    return LidarScan(
        t_s=t_s,
        device_t_ms=data.timestamp_ms,
        first_step=req.first_step,
        angle_min_rad=(req.first_step + 0.5 * (cluster - 1) - front_step) * step_rad,
        angle_increment_rad=cluster * step_rad,
        ranges_m=ranges_m,
        codes=codes,
        scan_period_s=scan_period_s,
        intensities=intensities,
        echo_ranges_m=echo_ranges_m,
        echo_intensities=echo_intensities,
    )
