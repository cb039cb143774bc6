"""Offline AHRS over a recorded IMU CSV (``marted attitude --imu FILE.csv``); parsing and the run.

Input: the header ``t_ms,ax_g,ay_g,az_g,gx_dps,gy_dps,gz_dps`` then one sample a row in Phidget
units and signs (flat at rest about 0, 0, -1 g; IMU axes are the body axes). The first
``zeroing_window_s`` of samples is the still zeroing window. Output: ``t_ms,roll_deg,pitch_deg,
yaw_deg``, one row per input sample (window rows carry the calibrated start attitude).

Bad input never stops the run and never reaches the filter state: a row with the wrong number
of fields or a field that is not a number is skipped (no sample, so no output row); a sample
with NaN or impossible values is rejected by the AHRS and its row repeats the held estimate;
timestamp repeats and jumps are clamped. Each case is reported through ``report(line, reason)``.
A file that cannot be used at all raises :class:`ImuCsvError`: no or a wrong header, no usable
sample, a log shorter than the zeroing window, or time going backwards inside that window (the
calibration would average a spliced or corrupt log; after it the AHRS clamps and reports).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from marted.attitude import ahrs
from marted.attitude.zeroing import RoverMoving, calibrate
from marted.errors import BadInput
from marted.messages import ImuSample

if TYPE_CHECKING:
    from marted.config import AttitudeConfig

HEADER = ("t_ms", "ax_g", "ay_g", "az_g", "gx_dps", "gy_dps", "gz_dps")
OUTPUT_HEADER = "t_ms,roll_deg,pitch_deg,yaw_deg"


class ImuCsvError(BadInput):
    """The file cannot be used at all (no header, wrong header, no samples)."""


@dataclass(frozen=True, slots=True)
class CsvRow:
    line: int
    t_text: str  # the t_ms field as written (echoed in the output)
    sample: ImuSample | None  # None: malformed row
    reason: str = ""


def parse(lines: Iterable[str]) -> Iterator[CsvRow]:
    """Rows of an IMU CSV; raises :class:`ImuCsvError` for a missing or wrong header."""
    it = iter(lines)
    header_seen = False
    for number, raw in enumerate(it, start=1):
        text = raw.strip()
        if not text:
            continue
        fields = [f.strip() for f in text.split(",")]
        if not header_seen:
            if tuple(fields) != HEADER:
                raise ImuCsvError(f"line {number}: header must be {','.join(HEADER)!r} (got {text[:80]!r})")
            header_seen = True
            continue
        if len(fields) != len(HEADER):
            yield CsvRow(number, "", None, f"expected {len(HEADER)} fields, got {len(fields)}")
            continue
        values: list[float] = []
        bad = ""
        for name, f in zip(HEADER, fields, strict=True):
            try:
                values.append(float(f))
            except ValueError:
                bad = f"{name} is not a number ({f[:20]!r})"
                break
        if bad:
            yield CsvRow(number, "", None, bad)
            continue
        t_ms = values[0]
        if not math.isfinite(t_ms):
            yield CsvRow(number, "", None, f"t_ms is not finite ({fields[0]!r})")
            continue
        sample = ImuSample(t_s=t_ms / 1000.0, device_t_ms=t_ms, accel_g=(values[1], values[2], values[3]),
                           gyro_dps=(values[4], values[5], values[6]))
        yield CsvRow(number, fields[0], sample)
    if not header_seen:
        raise ImuCsvError("empty file: no header")


def _format(t_text: str, state: ahrs.AhrsState) -> str:
    roll, pitch, yaw = state.roll_pitch_yaw_rad
    return f"{t_text},{math.degrees(roll):.4f},{math.degrees(pitch):.4f},{math.degrees(yaw):.4f}"


def run(rows: Iterable[CsvRow], cfg: AttitudeConfig, data_interval_ms: float, mode: ahrs.Mode,
        report: Callable[[int, str], None], max_speed_m_s: float = 0.4) -> Iterator[str]:
    """Output lines (header first) for ``rows``; the zeroing window must show a still rover.

    Raises :class:`marted.attitude.zeroing.RoverMoving` if the window is not still and
    :class:`ImuCsvError` if there are no usable samples.
    """
    params = ahrs.AhrsParams.from_config(cfg, data_interval_ms, mode, max_speed_m_s)
    window: list[CsvRow] = []
    rest = iter(rows)
    t_first: float | None = None
    pending: CsvRow | None = None
    last_t_ms = -math.inf
    for row in rest:
        if row.sample is None:
            report(row.line, row.reason)
            continue
        t_ms = row.sample.device_t_ms
        if t_ms < last_t_ms:
            raise ImuCsvError(f"line {row.line}: t_ms {row.t_text} is before the previous sample's {last_t_ms:g} "
                              "in the zeroing window: time goes backwards")
        last_t_ms = t_ms
        if t_first is None and not ahrs.check_sample(row.sample):
            t_first = row.sample.device_t_ms
        if t_first is not None and row.sample.device_t_ms - t_first >= cfg.zeroing_window_s * 1000.0:
            pending = row
            break
        window.append(row)
    if not window:
        raise ImuCsvError("no usable samples")
    if t_first is None:
        first = next(r.sample for r in window if r.sample is not None)
        raise ImuCsvError(f"no usable samples: every sample is rejected (line {window[0].line}: "
                          f"{ahrs.check_sample(first)})")
    if pending is None:
        last = window[-1].sample
        span_s = 0.0 if last is None else (last.device_t_ms - t_first) / 1000.0
        raise ImuCsvError(f"the log holds {span_s:.3f} s of samples, shorter than the zeroing window "
                          f"(attitude.zeroing_window_s = {cfg.zeroing_window_s:g} s)")
    try:
        cal = calibrate([r.sample for r in window if r.sample is not None], cfg, 0.0, device_zeroed=False)
    except RoverMoving as err:
        raise RoverMoving(f"in the zeroing window (first {cfg.zeroing_window_s:g} s) {err.reason}") from err
    state = ahrs.initial_state(params, cal.gravity_g, cal.gyro_bias_dps, cal.samples, cal.window_s,
                               device_t_ms=cal.last_device_t_ms)
    yield OUTPUT_HEADER
    for row in window:
        if row.sample is not None and ahrs.check_sample(row.sample):
            report(row.line, f"sample rejected: {ahrs.check_sample(row.sample)}")
        yield _format(row.t_text, state)

    def remaining() -> Iterator[CsvRow]:
        if pending is not None:
            yield pending
        yield from rest

    for row in remaining():
        if row.sample is None:
            report(row.line, row.reason)
            continue
        rejected = state.rejected
        state = ahrs.update(state, row.sample, params)
        if state.rejected > rejected:
            report(row.line, f"sample rejected: {state.reason}")
        elif state.reason:
            report(row.line, state.reason)
        yield _format(row.t_text, state)
