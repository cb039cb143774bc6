"""Which echo of a UTM-30LX-EW step belongs to a surface: seeing through the dust of digging.

Thesis 4.2: dust is suspended during operation, and stray points are left to Euclidean
clustering; here they are dropped before. A surface's apparent reflectance ``a = I max(r,
r_near)^2 / I1`` is ``rho cos(incidence)``; a dust cloud, however thick, stays below ``pi / (2 S)``
(lidar ratio S >= 40 sr for mineral dust: 0.04), comes early, and scatters in range from step
to step, while a surface lies on a continuous profile. Per step:

1. the first echo with ``a >= dust_max_reflectance`` is the surface (earlier echoes are dust);
2. otherwise the last echo, if on a run of ``run_steps`` chained steps (:func:`run_lengths`) and
   no fainter than the darkest regolith (albedo 0.07) at 85 deg: grazing regolith far out is
   weak but continuous; a lone weak echo is dust and the step has no return.

Rejected first echoes become MEASUREMENT_ERROR. Scans without intensities pass unchanged.
Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from marted.config import LidarConfig
from marted.geometry import LIDAR_STEP_RAD
from marted.messages import LidarScan, RangeCode

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

MAX_INCIDENCE_DEG = 85.0
# The darkest regolith (lunar mare albedo): together with the incidence limit, the faintest
# apparent reflectance a surface can have.
SURFACE_MIN_REFLECTANCE = 0.07
_MAX_SLOPE = math.tan(math.radians(MAX_INCIDENCE_DEG))


@dataclass(frozen=True, slots=True)
class EchoParams:
    intensity_at_1m: float = 4000.0
    near_m: float = 0.3
    dust_max_reflectance: float = 0.04
    run_steps: int = 8
    run_tolerance_m: float = 0.05

    @classmethod
    def from_config(cls, cfg: LidarConfig) -> EchoParams:
        return cls(cfg.echo_intensity_at_1m, cfg.echo_near_m, cfg.echo_dust_max_reflectance,
                   cfg.echo_run_steps, cfg.echo_run_tolerance_m)


@dataclass(frozen=True, slots=True)
class EchoChoice:
    """Per step: the chosen echo's column (-1: none), and which echoes were judged dust."""

    chosen: IntArray
    dust: npt.NDArray[np.bool_]  # (steps, echoes)

    @property
    def dust_echoes(self) -> int:
        return int(np.count_nonzero(self.dust))

    @property
    def dust_first(self) -> int:
        """Steps whose first echo is dust (what a first-echo reader would have taken)."""
        return int(np.count_nonzero(self.dust[:, 0]))


def apparent_reflectance(ranges_m: FloatArray, intensities: FloatArray, params: EchoParams) -> FloatArray:
    """``I * max(r, r_near)^2 / I1``: rho * cos(incidence) for a surface, 0 where there is no echo."""
    r = np.where(np.isfinite(ranges_m), ranges_m, 0.0)
    return np.asarray(np.where(np.isfinite(ranges_m),
                               intensities * np.maximum(r, params.near_m) ** 2 / params.intensity_at_1m, 0.0))


def _echoes(scan: LidarScan) -> tuple[FloatArray, FloatArray] | None:
    if scan.echo_ranges_m is not None and scan.echo_intensities is not None:
        return np.asarray(scan.echo_ranges_m, dtype=np.float64), np.asarray(scan.echo_intensities, dtype=np.float64)
    if scan.intensities is not None:
        r = np.where(scan.codes == RangeCode.VALID, scan.ranges_m, np.nan)
        return r[:, None].astype(np.float64), np.asarray(scan.intensities, dtype=np.float64)[:, None]
    return None


def run_lengths(values_m: FloatArray, tolerance_m: float, step_rad: float) -> IntArray:
    """For each step, how many consecutive steps its value chains with; 0 where there is no value.

    Neighbours chain when their ranges differ by at most ``tolerance_m`` (a surface seen near
    normal incidence: 3.5 sigma of the difference of two ranges with 1 cm noise), or when the
    step continues its neighbour's range slope within twice that (a surface seen obliquely: its
    range changes fast but steadily; 4 sigma of a second difference). No surface is seen beyond
    ``MAX_INCIDENCE_DEG``: a jump over ``tolerance_m + r * step_rad * tan(MAX_INCIDENCE_DEG)``
    never chains (dust near the sensor is scattered over a few decimetres, a surface is not).
    """
    v = np.asarray(values_m, dtype=np.float64)
    if v.size == 0:
        return np.zeros(0, dtype=np.intp)
    d = np.diff(v)
    r = np.fmin(v[:-1], v[1:])
    feasible = np.abs(d) <= tolerance_m + r * step_rad * _MAX_SLOPE  # NaN: never
    link = np.abs(d) <= tolerance_m
    if d.size >= 2:
        bend = np.abs(np.diff(d)) <= 2.0 * tolerance_m  # bend[j]: links j and j + 1 are collinear
        link[:-1] |= bend
        link[1:] |= bend
    link &= feasible
    seg = np.concatenate(([0], np.cumsum(~link)))
    lengths: IntArray = np.bincount(seg)[seg].astype(np.intp)
    return np.where(np.isfinite(v), lengths, 0).astype(np.intp)


def classify(echo_ranges_m: FloatArray, echo_intensities: FloatArray, params: EchoParams,
             step_rad: float = LIDAR_STEP_RAD) -> EchoChoice:
    """Choose each step's surface echo among its echoes (steps x k, nearest first, NaN where none)."""
    r = np.asarray(echo_ranges_m, dtype=np.float64)
    if r.ndim != 2 or r.shape != np.shape(echo_intensities):
        raise ValueError(f"echo ranges and intensities must both be (steps, echoes) (got {r.shape}, "
                         f"{np.shape(echo_intensities)})")
    n, k = r.shape
    present = np.isfinite(r)
    a = apparent_reflectance(r, np.asarray(echo_intensities, dtype=np.float64), params)
    strong = present & (a >= params.dust_max_reflectance)
    any_strong = strong.any(axis=1)
    first_strong = np.argmax(strong, axis=1)
    count = present.sum(axis=1)
    last = np.maximum(count - 1, 0)  # echoes are packed nearest first
    pick = np.where(any_strong, first_strong, np.where(count > 0, last, -1))
    rows = np.arange(n)
    value = np.where(pick >= 0, r[rows, np.maximum(pick, 0)], np.nan)
    weak = (pick >= 0) & ~any_strong
    # Fainter than the darkest regolith at the steepest incidence: no surface at all.
    faint = weak & (a[rows, np.maximum(pick, 0)] < SURFACE_MIN_REFLECTANCE * math.cos(math.radians(MAX_INCIDENCE_DEG)))
    value[faint] = np.nan
    runs = run_lengths(value, params.run_tolerance_m, step_rad)
    chosen = np.where(faint | (weak & (runs < params.run_steps)), -1, pick).astype(np.intp)
    cols = np.arange(k)[None, :]
    limit = np.where(chosen >= 0, chosen, k)[:, None]  # echoes before the chosen one (all if none)
    dust = present & (cols < limit)
    return EchoChoice(chosen, dust)


def surface_scan(scan: LidarScan, params: EchoParams) -> tuple[LidarScan, EchoChoice | None]:
    """The scan with each step's surface echo as its range (see the module docstring)."""
    echoes = _echoes(scan)
    if echoes is None:
        return scan, None
    r, inten = echoes
    choice = classify(r, inten, params, abs(scan.angle_increment_rad))
    rows = np.arange(r.shape[0])
    col = np.maximum(choice.chosen, 0)
    has = choice.chosen >= 0
    ranges = np.where(has, r[rows, col], np.nan)
    codes = np.asarray(scan.codes).copy()
    codes[has] = RangeCode.VALID
    codes[~has & (codes == RangeCode.VALID)] = RangeCode.MEASUREMENT_ERROR
    intensities = np.where(has, inten[rows, col], 0.0)
    return replace(scan, ranges_m=ranges, codes=codes, intensities=intensities), choice


class EchoFilter:
    """The daemon's echo choice (``lidar.echo``) with its counts of dust echoes seen and rejected.

    ``"first"`` keeps the first echo (it still counts the dust it sees, rejecting none).
    """

    def __init__(self, cfg: LidarConfig) -> None:
        self.mode = cfg.echo
        self.params = EchoParams.from_config(cfg)
        self.seen = 0
        self.rejected = 0

    def __call__(self, scan: LidarScan) -> LidarScan:
        surface, choice = surface_scan(scan, self.params)
        if choice is None:
            return scan
        self.seen += choice.dust_echoes
        if self.mode == "first":
            return scan
        self.rejected += choice.dust_first
        return surface
