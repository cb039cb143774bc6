"""The sensor's 24-bit ms counter on the host clock: unwrapping, the TM sync, and clock drift.

Pure arithmetic over (host seconds, counter ms) pairs, fed by the client (SCIP 2.0 TM command,
time-adjust mode). The TM sync bounds the offset by intersecting, over its samples, the interval
each TM1 reading allows (read between send and receive, counter truncated to whole ms), as
Marzullo's algorithm does. The drift rate comes from the stream, as in minimum-delay skew
estimation (Moon, Skelly and Towsley, "Estimation and removal of clock skew from network delay
measurements", 1999): transport delay is never negative and its minimum is steady, so the least
``arrival - stamp`` of each window of scans lies on a line whose slope is the drift; the line is
fitted by least squares over those minima, which averages out the counter's 1 ms staircase.
"""

from __future__ import annotations

import math
from collections import deque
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
    """Offset between host seconds and the sensor counter: ``host_s = offset_s + sensor_ms/1000``."""

    offset_s: float
    sensor_ms: int  # raw counter of the best (shortest round trip) sample
    round_trip_s: float  # of the best sample
    samples: int
    bound_s: float = math.nan  # the offset is good to this (half the intersection of the samples)


def estimate_time_offset(samples: Sequence[tuple[float, int, float]]) -> TimeSync:
    """Offset from TM1 samples ``(host_send_s, sensor_ms, host_receive_s)``.

    A reading of n ms was latched between send and receive, while the sensor's time was in
    [n, n + 1) ms: the offset lies in ``[send - (n + 1) ms, receive - n ms]``. The intersection
    of these intervals over all samples is the estimate's range, its middle the estimate; when
    they do not intersect (a clock stepped during the sync) the shortest round trip's midpoint,
    as NTP takes, stands alone.
    """
    if not samples:
        raise EncodingError("time sync needs at least one TM1 sample")
    for sample in samples:
        send_s, sensor_ms, recv_s = sample
        if recv_s < send_s or not 0 <= sensor_ms < TIMESTAMP_MODULUS:
            raise EncodingError(f"impossible time sample {sample}")
    best = min(samples, key=lambda s: s[2] - s[0])
    base_ms = best[1]

    def unwrapped_s(sensor_ms: int) -> float:
        delta = (sensor_ms - base_ms) % TIMESTAMP_MODULUS
        return (base_ms + (delta - TIMESTAMP_MODULUS if delta >= TIMESTAMP_MODULUS // 2 else delta)) * 1e-3

    lo_s = max(send_s - unwrapped_s(n) - 1e-3 for send_s, n, _ in samples)
    hi_s = min(recv_s - unwrapped_s(n) for _, n, recv_s in samples)
    if lo_s <= hi_s:
        offset_s, bound_s = 0.5 * (lo_s + hi_s), 0.5 * (hi_s - lo_s)
    else:
        send_s, sensor_ms, recv_s = best
        offset_s = 0.5 * (send_s + recv_s) - (sensor_ms + 0.5) * 1e-3
        bound_s = 0.5 * (recv_s - send_s) + 0.5e-3
    return TimeSync(offset_s=offset_s, sensor_ms=base_ms, round_trip_s=best[2] - best[0],
                    samples=len(samples), bound_s=bound_s)


def fit_slope(points: Sequence[tuple[float, float]]) -> float:
    """Least-squares slope of ``(x, y)`` points; 0 with fewer than two distinct x."""
    n = len(points)
    if n < 2:
        return 0.0
    mean_x = sum(x for x, _ in points) / n
    mean_y = sum(y for _, y in points) / n
    sxx = sum((x - mean_x) ** 2 for x, _ in points)
    return sum((x - mean_x) * (y - mean_y) for x, y in points) / sxx if sxx > 0.0 else 0.0


# A fit over less sensor time than this is ruled by the counter's 1 ms steps (1 ms over 1 s is
# 1000 ppm), not by the drift.
MIN_FIT_SPAN_S = 10.0
MAX_DRIFT = 200e-6  # a fitted rate is held to a crystal's +-200 ppm (the staircase can fake more)


class SensorTimeMapper:
    """Host seconds of the sensor's 24-bit stamps: the TM sync, the wrap, and clock drift.

    The sync fixes the offset at its own sensor time; the crystal then drifts against the host's
    (tens of ppm: 30 ms over a 10-minute run at 50 ppm). Each window of ``window_scans`` scans
    gives one point, its least ``arrival - stamp``; the line fitted to the last ``fit_windows``
    points gives the rate, applied from the sync on. A stamp of n ms stands for n + 0.5 (the
    counter truncates). A scan cannot arrive before sensor time n ms: when the sync's offset
    would say so for any point under the current rate, the offset is taken that much earlier
    (each scan so limited is counted in ``corrections``).
    """

    def __init__(self, sync: TimeSync, window_scans: int = 40, fit_windows: int = 1800) -> None:
        if window_scans < 1 or fit_windows < 2:
            raise EncodingError(f"window_scans must be >= 1 and fit_windows >= 2 (got {window_scans}, {fit_windows})")
        self._sync_ms = sync.sensor_ms
        self._origin_s = sync.offset_s + sync.sensor_ms * 1e-3  # host time of the sync's sensor time
        self._unwrap = TimestampUnwrapper(sync.sensor_ms)
        self._window = window_scans
        self._points: deque[tuple[float, float]] = deque(maxlen=fit_windows)
        self._window_min: tuple[float, float] = (math.nan, math.inf)
        self._in_window = 0
        self._ceiling_s = math.inf  # the latest origin every point allows under the current rate
        self.rate = 0.0  # host seconds per sensor second, minus 1
        self.corrections = 0

    @property
    def offset_s(self) -> float:
        """``host_s = offset_s + sensor_ms/1000`` now (the sync's offset, drift and limit applied)."""
        return min(self._origin_s, self._ceiling_s) - self._sync_ms * 1e-3

    def to_host_s(self, raw_ms: int, arrival_s: float) -> float:
        x_s = (self._unwrap.unwrap(raw_ms) - self._sync_ms) * 1e-3  # sensor seconds since the sync
        lag_s = arrival_s - x_s
        if lag_s < self._window_min[1]:
            self._window_min = (x_s, lag_s)
        self._in_window += 1
        if self._in_window >= self._window:
            self._points.append(self._window_min)
            if self._points[-1][0] - self._points[0][0] >= MIN_FIT_SPAN_S:
                rate = fit_slope(self._points)
                self.rate = max(-MAX_DRIFT, min(MAX_DRIFT, rate))
            self._ceiling_s = min(y - self.rate * x for x, y in self._points)
            self._window_min = (math.nan, math.inf)
            self._in_window = 0
        else:
            self._ceiling_s = min(self._ceiling_s, lag_s - self.rate * x_s)
        if self._ceiling_s < self._origin_s:
            self.corrections += 1
        origin_s = min(self._origin_s, self._ceiling_s)
        return min(origin_s + (x_s + 0.5e-3) * (1.0 + self.rate), arrival_s)
