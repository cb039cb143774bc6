"""Gyro zeroing: the stillness statistics and the gravity calibration (thesis section 2.3.1).

Pure: samples in, a :class:`Calibration` or the reason there is none out. The procedure that
drives the device (pre-check, device zeroing, window, retries) is :mod:`marted.zeroing`; the
calibration file is :mod:`marted.io.calibration` (hardware.md section 4).

Stillness is judged from the window's statistics: the largest deviation of any sample from the
window mean, for the gyro (deg/s, vector norm) and the accelerometer (g, vector norm). Noise of
a still 1044 stays an order of magnitude below the thresholds; a rover that drives, turns or
is being bumped does not. A steady turn at constant rate would pass the deviation test, so the
gyro mean must also be small once the device has zeroed. Roll and pitch follow from the mean
gravity vector (eqs. 13-15).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from marted.attitude.ahrs import check_sample, gravity_roll_pitch
from marted.attitude.rotation import Vec3
from marted.errors import MartedError
from marted.messages import ImuSample

if TYPE_CHECKING:
    from marted.config import AttitudeConfig

CALIBRATION_VERSION = 1
# A still accelerometer must read gravity: a mean far from 1 g means a broken or mis-scaled device.
_GRAVITY_NORM_TOLERANCE_G = 0.05
# The pre-check before the device zeroes: its power-on bias may be large (sigma 0.3 deg/s), so
# the mean is only checked against this bound; the deviations are checked as in the window.
_PRECHECK_GYRO_MEAN_DPS = 3.0
PRECHECK_S = 1.0
MIN_SAMPLES = 10


class ZeroingError(MartedError):
    """The zeroing could not produce a calibration; the message says why."""


class RoverMoving(ZeroingError):
    """The rover moved during the stillness check or the zeroing window; ``reason`` says how
    (the last reason when ``attempts`` tries all failed)."""

    def __init__(self, reason: str, attempts: int = 1) -> None:
        self.reason = reason
        self.attempts = attempts
        tried = f" (tried {attempts} times)" if attempts > 1 else ""
        super().__init__(f"rover is not still, refusing to zero: {reason}{tried}")

    def __reduce__(self) -> tuple[type[RoverMoving], tuple[str, int]]:
        return type(self), (self.reason, self.attempts)


@dataclass(frozen=True, slots=True)
class WindowStats:
    samples: int
    rejected: int
    duration_s: float
    accel_mean_g: Vec3
    accel_max_dev_g: float
    gyro_mean_dps: Vec3
    gyro_max_dev_dps: float


@dataclass(frozen=True, slots=True)
class Calibration:
    """The gravity calibration of one zeroing."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    gravity_g: Vec3
    gravity_norm_g: float
    gyro_bias_dps: Vec3  # window mean after the device zeroed: the fused filter's initial bias
    samples: int
    window_s: float
    accel_max_dev_g: float
    gyro_max_dev_dps: float
    device_zeroed: bool
    last_device_t_ms: float

    def to_json(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["version"] = CALIBRATION_VERSION
        doc["roll_deg"] = math.degrees(self.roll_rad)
        doc["pitch_deg"] = math.degrees(self.pitch_rad)
        return doc

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Calibration:
        if doc.get("version") != CALIBRATION_VERSION:
            raise ZeroingError(f"calibration version {doc.get('version')!r} is not {CALIBRATION_VERSION}")
        try:
            cal = cls(
                t_s=float(doc["t_s"]), roll_rad=float(doc["roll_rad"]), pitch_rad=float(doc["pitch_rad"]),
                gravity_g=_vec3(doc["gravity_g"]), gravity_norm_g=float(doc["gravity_norm_g"]),
                gyro_bias_dps=_vec3(doc["gyro_bias_dps"]), samples=int(doc["samples"]),
                window_s=float(doc["window_s"]), accel_max_dev_g=float(doc["accel_max_dev_g"]),
                gyro_max_dev_dps=float(doc["gyro_max_dev_dps"]), device_zeroed=bool(doc["device_zeroed"]),
                last_device_t_ms=float(doc["last_device_t_ms"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ZeroingError(f"calibration is malformed: {err!r}") from err
        values = (cal.t_s, cal.roll_rad, cal.pitch_rad, *cal.gravity_g, *cal.gyro_bias_dps)
        if not all(math.isfinite(v) for v in values):
            raise ZeroingError("calibration holds non-finite numbers")
        return cal


def _vec3(v: Any) -> Vec3:
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ValueError(f"expected 3 numbers, got {v!r}")
    return float(v[0]), float(v[1]), float(v[2])


def window_stats(samples: Sequence[ImuSample]) -> WindowStats:
    """Means and largest deviations over the valid samples (invalid ones are counted, not used)."""
    good = [s for s in samples if not check_sample(s)]
    rejected = len(samples) - len(good)
    if len(good) < MIN_SAMPLES:
        raise ZeroingError(f"only {len(good)} valid IMU samples in the window ({rejected} rejected); "
                           f"need at least {MIN_SAMPLES}")
    n = float(len(good))
    am = (sum(s.accel_g[0] for s in good) / n, sum(s.accel_g[1] for s in good) / n,
          sum(s.accel_g[2] for s in good) / n)
    gm = (sum(s.gyro_dps[0] for s in good) / n, sum(s.gyro_dps[1] for s in good) / n,
          sum(s.gyro_dps[2] for s in good) / n)
    a_dev = max(math.dist(s.accel_g, am) for s in good)
    g_dev = max(math.dist(s.gyro_dps, gm) for s in good)
    duration_s = (good[-1].device_t_ms - good[0].device_t_ms) / 1000.0
    return WindowStats(len(good), rejected, duration_s, am, a_dev, gm, g_dev)


def stillness_problem(stats: WindowStats, still_gyro_dps: float, still_accel_g: float,
                      gyro_mean_limit_dps: float | None = None) -> str:
    """Why the window does not show a still rover ('' when it does)."""
    if stats.gyro_max_dev_dps > still_gyro_dps:
        return (f"gyro varies by up to {stats.gyro_max_dev_dps:.3f} deg/s "
                f"(still below {still_gyro_dps:g} deg/s)")
    if stats.accel_max_dev_g > still_accel_g:
        return (f"accelerometer varies by up to {stats.accel_max_dev_g:.4f} g "
                f"(still below {still_accel_g:g} g)")
    limit = still_gyro_dps if gyro_mean_limit_dps is None else gyro_mean_limit_dps
    mean = math.sqrt(sum(g * g for g in stats.gyro_mean_dps))
    if mean > limit:
        return f"gyro reads a steady {mean:.3f} deg/s (turning? still below {limit:g} deg/s)"
    norm = math.sqrt(sum(a * a for a in stats.accel_mean_g))
    if abs(norm - 1.0) > _GRAVITY_NORM_TOLERANCE_G:
        return f"accelerometer reads {norm:.4f} g on average, not gravity (1 g)"
    return ""


def precheck_problem(stats: WindowStats, cfg: AttitudeConfig) -> str:
    """The stillness pre-check before the device zeroes ('' when the rover is still): the
    deviations as in the window, the gyro mean only against the power-on bias bound."""
    return stillness_problem(stats, cfg.still_gyro_dps, cfg.still_accel_g, _PRECHECK_GYRO_MEAN_DPS)


def calibrate(samples: Sequence[ImuSample], cfg: AttitudeConfig, t_s: float,
              device_zeroed: bool) -> Calibration:
    """The calibration from a zeroing window; :class:`RoverMoving` if the window is not still."""
    stats = window_stats(samples)
    problem = stillness_problem(stats, cfg.still_gyro_dps, cfg.still_accel_g)
    if problem:
        raise RoverMoving(problem)
    roll, pitch = gravity_roll_pitch(stats.accel_mean_g, "fused")
    norm = math.sqrt(sum(a * a for a in stats.accel_mean_g))
    last_t = max(s.device_t_ms for s in samples if not check_sample(s))
    return Calibration(
        t_s=t_s, roll_rad=roll, pitch_rad=pitch, gravity_g=stats.accel_mean_g, gravity_norm_g=norm,
        gyro_bias_dps=stats.gyro_mean_dps, samples=stats.samples, window_s=stats.duration_s,
        accel_max_dev_g=stats.accel_max_dev_g, gyro_max_dev_dps=stats.gyro_max_dev_dps,
        device_zeroed=device_zeroed, last_device_t_ms=last_t,
    )
