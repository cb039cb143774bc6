"""The sensor's 24-bit ms counter on the host clock: unwrapping, the TM sync, and clock drift.

Pure arithmetic over (host seconds, counter ms) pairs; the client feeds it (SCIP 2.0 TM command,
time-adjust mode).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .codec import TIMESTAMP_MODULUS, EncodingError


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
