"""AHRS state, parameters and the pieces shared with zeroing: gravity roll/pitch, sample checks.

Our attitude is the rotation body -> arena, ``R = Rz(yaw) Ry(pitch) Rx(roll)``
(:mod:`marted.messages`). The thesis' eqs. (16)-(17) are the transposes of our ``Ry(pitch)``
and ``Rx(roll)``, so its DCM of eqs. (19) and (23) is ``R^T`` (arena -> body):
``DCM_ij = R_ji``. Eq. (20) right-multiplies by the body-rate increment, the update of a
body -> arena matrix, so we apply it to ``R`` (``R(t1) = R(t0) Exp(B)``) and read eqs.
(24)-(26) through the transpose (:func:`marted.attitude.rotation.to_euler`). The Phidget
accelerometer reports the gravity direction, in our body frame
``(sin p, -cos p sin r, -cos p cos r)``: eq. (15) ``pitch = asin(X)`` holds as written and
eq. (14) becomes ``roll = asin(-Y)`` (the thesis omits the ``cos(pitch)`` factor; thesis mode
keeps that approximation, fused mode does not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from marted.attitude import rotation as rot
from marted.attitude.rotation import Mat3, Vec3
from marted.geometry import rot_x, rot_y, rot_z
from marted.messages import Attitude, ImuSample

if TYPE_CHECKING:
    from marted.config import AttitudeConfig

Mode = Literal["fused", "thesis"]

RAD_PER_DEG = math.pi / 180.0
# Plausibility limits of a 1044 sample: the backup gyro range and twice the backup accel range.
_GYRO_LIMIT_DPS = 2000.0
_ACCEL_LIMIT_G = 16.0
# A floor under the gravity-window variance: accelerometer misalignment that averaging cannot remove.
_TILT_FLOOR_RAD = 0.01 * RAD_PER_DEG


@dataclass(frozen=True, slots=True)
class AhrsParams:
    """Everything the step functions need, in SI units (built once from config).

    The fused gate: a driving rover's accelerations last about ``drive_accel_corr_s`` and are
    rejected when the innovation leaves ``accel_gate`` sigmas of ``drive_accel_sigma_g`` (1 mg).
    That tight gate suits the simulated 1044 (white accelerometer noise only); on the rover,
    chassis vibration raises the floor and ``drive_accel_sigma_g`` must be set from a recording
    (``marted attitude`` on a logged drive).
    """

    mode: Mode = "fused"
    dt_min_s: float = 0.001
    dt_max_s: float = 0.100
    nominal_dt_s: float = 0.016
    still_gyro_rad_s: float = 0.6 * RAD_PER_DEG
    still_rate_mean_rad_s: float = 0.1 * RAD_PER_DEG
    still_accel_g: float = 0.01
    still_min_s: float = 0.5
    gyro_noise_rad_s: float = 0.095 * RAD_PER_DEG
    bias_walk_rad_s: float = 0.0042 * RAD_PER_DEG  # per sqrt(s)
    bias_init_rad_s: float = 0.05 * RAD_PER_DEG
    accel_noise_g: float = 280e-6
    still_accel_sigma_g: float = 0.002
    drive_accel_sigma_g: float = 0.001
    accel_gate: float = 2.0
    centripetal_speed_m_s: float = 0.4
    drive_accel_corr_s: float = 0.1
    speed_error_frac: float = 0.05
    speed_error_m_s: float = 0.02

    @classmethod
    def from_config(cls, cfg: AttitudeConfig, data_interval_ms: float, mode: Mode | None = None,
                    max_speed_m_s: float = 0.4) -> AhrsParams:
        return cls(
            mode=cfg.mode if mode is None else mode,
            dt_min_s=cfg.dt_min_ms / 1000.0,
            dt_max_s=cfg.dt_max_ms / 1000.0,
            nominal_dt_s=data_interval_ms / 1000.0,
            still_gyro_rad_s=cfg.still_gyro_dps * RAD_PER_DEG,
            still_rate_mean_rad_s=cfg.still_rate_mean_dps * RAD_PER_DEG,
            still_accel_g=cfg.still_accel_g,
            still_min_s=cfg.still_min_s,
            gyro_noise_rad_s=cfg.gyro_noise_dps * RAD_PER_DEG,
            bias_walk_rad_s=cfg.gyro_bias_walk_dps * RAD_PER_DEG,
            bias_init_rad_s=cfg.gyro_bias_init_dps * RAD_PER_DEG,
            accel_noise_g=cfg.accel_noise_g,
            still_accel_sigma_g=cfg.still_accel_sigma_g,
            drive_accel_sigma_g=cfg.drive_accel_sigma_g,
            accel_gate=cfg.accel_gate,
            drive_accel_corr_s=cfg.drive_accel_corr_s,
            centripetal_speed_m_s=max_speed_m_s,
            speed_error_frac=cfg.speed_error_frac,
            speed_error_m_s=cfg.speed_error_m_s,
        )


@dataclass(frozen=True, slots=True)
class AhrsState:
    """Attitude, gyro bias and their uncertainty. ``reason`` says why the last step was not clean."""

    r: Mat3  # body -> arena
    bias_rad_s: Vec3  # body axes; subtracted from the gyro
    # Two-state (angle, bias) covariance of each horizontal axis (rad^2, rad^2/s, rad^2/s^2).
    p_tilt: float
    p_tilt_bias: float
    p_bias: float
    # The same for yaw and the z-axis bias.
    p_yaw: float
    p_yaw_bias: float
    p_bias_z: float
    last_device_t_ms: float | None
    accel_mean_g: Vec3  # running mean for the stillness test
    still_s: float  # how long the samples have been quiet
    rate_rad_s: Vec3 = (0.0, 0.0, 0.0)  # last bias-corrected body rate
    rate_mean_rad_s: Vec3 = (0.0, 0.0, 0.0)  # its running mean, for the stillness test
    # Raw gyro readings (rad/s) of the current quiet streak not yet confirmed as still.
    pending_rad_s: tuple[Vec3, ...] = ()
    samples: int = 0
    rejected: int = 0
    clamped: int = 0
    reason: str = ""

    @property
    def roll_pitch_yaw_rad(self) -> tuple[float, float, float]:
        return rot.to_euler(self.r)

    @property
    def tilt_sigma_rad(self) -> float:
        return math.sqrt(self.p_tilt)

    @property
    def yaw_sigma_rad(self) -> float:
        return math.sqrt(self.p_yaw)


def gravity_roll_pitch(gravity_g: Vec3, mode: Mode = "fused") -> tuple[float, float]:
    """(roll, pitch) of a still body from its gravity reading (Phidget signs: flat is (0, 0, -1)).

    thesis: eqs. (13)-(15) on the unit gravity vector, mapped to our signs (module docstring).
    fused: the exact inverse of ``g_body = (sin p, -cos p sin r, -cos p cos r)``.
    """
    gx, gy, gz = gravity_g
    n = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"gravity vector {gravity_g!r} has no direction")
    x, y, z = gx / n, gy / n, gz / n  # eq. (13)
    if mode == "thesis":
        return math.asin(max(-1.0, min(1.0, -y))), math.asin(max(-1.0, min(1.0, x)))  # eqs. (14), (15)
    return math.atan2(-y, -z), math.atan2(x, math.sqrt(y * y + z * z))


def initial_state(
    params: AhrsParams,
    gravity_g: Vec3,
    gyro_mean_dps: Vec3 = (0.0, 0.0, 0.0),
    window_samples: int = 1,
    window_s: float = 0.0,
    yaw_rad: float = 0.0,
    device_t_ms: float | None = None,
) -> AhrsState:
    """The state at the end of a still zeroing window.

    thesis: DCM from eqs. (16)-(19) (as ``R = Ry(pitch) Rx(roll)``, yaw unknown so identity:
    eq. 18); the gyro is trusted as zeroed by the device. fused: exact roll/pitch and the
    window's mean gyro reading as the initial bias estimate.
    """
    roll, pitch = gravity_roll_pitch(gravity_g, params.mode)
    # eq. (19), transposed
    r = rot.mul(rot.from_array(rot_z(yaw_rad)), rot.mul(rot.from_array(rot_y(pitch)), rot.from_array(rot_x(roll))))
    n = max(1, window_samples)
    p_tilt = (params.accel_noise_g * params.accel_noise_g) / n + _TILT_FLOOR_RAD * _TILT_FLOOR_RAD
    if params.mode == "thesis":
        bias: Vec3 = (0.0, 0.0, 0.0)
        p_bias = params.bias_init_rad_s * params.bias_init_rad_s
    else:
        bias = (gyro_mean_dps[0] * RAD_PER_DEG, gyro_mean_dps[1] * RAD_PER_DEG, gyro_mean_dps[2] * RAD_PER_DEG)
        p_bias = (params.gyro_noise_rad_s ** 2) / n + params.bias_walk_rad_s ** 2 * max(window_s, 1.0)
    for v in (*bias, p_tilt, p_bias, yaw_rad):
        if not math.isfinite(v):
            raise ValueError("initial state must be finite (gyro mean, yaw)")
    return AhrsState(
        r=r, bias_rad_s=bias,
        p_tilt=p_tilt, p_tilt_bias=0.0, p_bias=p_bias,
        p_yaw=0.0, p_yaw_bias=0.0, p_bias_z=p_bias,
        last_device_t_ms=device_t_ms,
        accel_mean_g=(float(gravity_g[0]), float(gravity_g[1]), float(gravity_g[2])),
        still_s=0.0,
    )


def check_sample(sample: ImuSample) -> str:
    """Why ``sample`` cannot be used ('' when it can): NaN, infinity or an impossible value."""
    ax, ay, az = sample.accel_g
    gx, gy, gz = sample.gyro_dps
    t = sample.device_t_ms
    # One comparison chain rejects NaN too (every comparison with NaN is false).
    if not (-_ACCEL_LIMIT_G <= ax <= _ACCEL_LIMIT_G and -_ACCEL_LIMIT_G <= ay <= _ACCEL_LIMIT_G
            and -_ACCEL_LIMIT_G <= az <= _ACCEL_LIMIT_G):
        return f"accel {sample.accel_g!r} g is not finite or beyond +-{_ACCEL_LIMIT_G:g} g"
    if not (-_GYRO_LIMIT_DPS <= gx <= _GYRO_LIMIT_DPS and -_GYRO_LIMIT_DPS <= gy <= _GYRO_LIMIT_DPS
            and -_GYRO_LIMIT_DPS <= gz <= _GYRO_LIMIT_DPS):
        return f"gyro {sample.gyro_dps!r} deg/s is not finite or beyond +-{_GYRO_LIMIT_DPS:g} deg/s"
    if not math.isfinite(t):
        return f"device timestamp {t!r} ms is not finite"
    if ax * ax + ay * ay + az * az < 1e-6:
        return "accel reads zero: no gravity direction"
    return ""


def sample_dt(last_device_t_ms: float | None, device_t_ms: float, params: AhrsParams) -> tuple[float, str]:
    """dt (s) between device timestamps, clamped to [dt_min, dt_max] like PX4, and why it was clamped."""
    if last_device_t_ms is None:
        return params.nominal_dt_s, ""
    dt_s = (device_t_ms - last_device_t_ms) / 1000.0
    if dt_s < params.dt_min_s:
        what = "repeats" if dt_s == 0.0 else f"went back {-dt_s * 1000.0:g} ms"
        return params.dt_min_s, f"timestamp {what}; dt clamped to {params.dt_min_s * 1000.0:g} ms"
    if dt_s > params.dt_max_s:
        return params.dt_max_s, (f"timestamp jumped {dt_s * 1000.0:g} ms; "
                                 f"dt clamped to {params.dt_max_s * 1000.0:g} ms")
    return dt_s, ""


def to_attitude(state: AhrsState, t_s: float, params: AhrsParams) -> Attitude:
    roll, pitch, yaw = rot.to_euler(state.r)
    bx, by, bz = state.bias_rad_s
    return Attitude(
        t_s=t_s, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
        gyro_bias_dps=(bx / RAD_PER_DEG, by / RAD_PER_DEG, bz / RAD_PER_DEG),
        tilt_sigma_rad=math.sqrt(state.p_tilt),
        still=params.mode == "fused" and state.still_s >= params.still_min_s,
    )
