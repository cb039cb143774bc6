"""Seeded AHRS and SASS campaigns against ground truth (used by tests, the bench and tools/).

It drives the simulator's IMU model (:mod:`marted.sim.imu_model`) and servo model
(:mod:`marted.sim.servo_model`) with a ground-truth drive (:mod:`marted.attitude.drive_profile`)
and scores the estimates, so it lives with the benchmarks, outside the pure attitude package.
One drive: the device zeroes its gyro at t = 0 while still, the zeroing window averages
accelerometer (and gyro) from the end of the device zeroing to the end of the still start, the
AHRS starts from that calibration and runs every sample; every ``gimbal_period_ms`` the SASS
commands the servos from the AHRS output. Errors are taken at every sample after the window:
roll/pitch against the truth, and the scan-plane tilt from the true attitude and the servos'
actual angles at that instant.

With ``with_speed`` the AHRS also gets the forward speed the daemon takes from wheel odometry
(:func:`odometry_speed`): updated every 50 ms, held in between, over-reading by the skid slip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marted.attitude import ahrs, sass
from marted.attitude.drive_profile import DriveProfile, euler_to_matrices, generate
from marted.attitude.zeroing import calibrate
from marted.config import Config
from marted.geometry import wrap_pi_array
from marted.messages import FloatArray, ImuSample
from marted.sim.imu_model import ImuModel
from marted.sim.servo_model import GimbalServos


@dataclass(frozen=True)
class DriveResult:
    seed: int
    mode: str
    with_speed: bool
    t_s: FloatArray  # times scored (after the zeroing window)
    roll_err_rad: FloatArray
    pitch_err_rad: FloatArray
    yaw_err_rad: FloatArray
    tilt_sigma_rad: FloatArray
    scan_tilt_rad: FloatArray  # empty without the SASS
    moving_fraction: float

    @property
    def tilt_err_rad(self) -> FloatArray:
        out: FloatArray = np.maximum(np.abs(self.roll_err_rad), np.abs(self.pitch_err_rad))
        return out

    def summary(self) -> dict[str, float]:
        deg = 180.0 / math.pi
        out = {
            "roll_rms_deg": float(np.sqrt(np.mean(self.roll_err_rad ** 2)) * deg),
            "pitch_rms_deg": float(np.sqrt(np.mean(self.pitch_err_rad ** 2)) * deg),
            "roll_max_deg": float(np.max(np.abs(self.roll_err_rad)) * deg),
            "pitch_max_deg": float(np.max(np.abs(self.pitch_err_rad)) * deg),
            "yaw_final_deg": float(abs(self.yaw_err_rad[-1]) * deg),
        }
        if self.scan_tilt_rad.size:
            out["scan_tilt_p99_deg"] = float(np.percentile(self.scan_tilt_rad, 99) * deg)
            out["scan_tilt_max_deg"] = float(np.max(self.scan_tilt_rad) * deg)
        return out

    def first_exceed_s(self, limit_rad: float) -> float | None:
        """When the roll or pitch error first passes ``limit_rad`` (None: never)."""
        over = np.nonzero(self.tilt_err_rad > limit_rad)[0]
        return float(self.t_s[over[0]]) if over.size else None


def simulate_samples(profile: DriveProfile, config: Config, seed: int) -> list[ImuSample]:
    """IMU samples for the profile; the device zeroes its gyro right after the first sample."""
    imu = ImuModel(config.sim.imu, np.random.default_rng(seed), config.imu.data_interval_ms)
    out = []
    R, w, a = profile.R, profile.omega_body_rad_s, profile.accel_arena_m_s2
    for k in range(profile.t_s.shape[0]):
        out.append(imu.sample(float(profile.t_s[k]), R[k], w[k], a[k]))
        if k == 0:
            imu.zero_gyro()
    return out


def odometry_speed(profile: DriveProfile, rng: np.random.Generator, period_s: float = 0.05,
                   slip_max: float = 0.05) -> FloatArray:
    """The forward speed wheel odometry reports at each sample time.

    A new reading every ``period_s``: the true speed at that instant times ``1 + slip``, slip
    drawn afresh from U(0, slip_max) for each reading (skid steering over-reads the speed),
    held until the next one.
    """
    if not (period_s > 0.0 and 0.0 <= slip_max < 1.0):
        raise ValueError(f"need period_s > 0 and 0 <= slip_max < 1 (got {period_s}, {slip_max})")
    t = profile.t_s
    n_updates = math.floor(float(t[-1]) / period_s) + 1
    t_update = np.arange(n_updates) * period_s
    reading = np.interp(t_update, t, profile.speed_m_s) * (1.0 + rng.uniform(0.0, slip_max, n_updates))
    k = np.minimum((t / period_s + 1e-9).astype(np.int64), n_updates - 1)
    out: FloatArray = reading[k]
    return out


def run_drive(seed: int, config: Config, mode: ahrs.Mode = "fused", duration_s: float = 600.0,
              with_sass: bool = True, profile: DriveProfile | None = None,
              samples: list[ImuSample] | None = None, with_speed: bool = False) -> DriveResult:
    still_start_s = config.attitude.zeroing_window_s + config.sim.imu.zero_duration_ms / 1000.0
    if profile is None:
        profile = generate(seed, duration_s, config.imu.data_interval_ms / 1000.0, still_start_s)
    if samples is None:
        samples = simulate_samples(profile, config, seed + 7919)
    t = profile.t_s
    window_begin = config.sim.imu.zero_duration_ms / 1000.0
    k_end = int(np.searchsorted(t, still_start_s - 1e-9))
    k_begin = int(np.searchsorted(t, window_begin - 1e-9))
    window = samples[k_begin:k_end]
    cal = calibrate(window, config.attitude, float(t[k_end - 1]), device_zeroed=True)
    params = ahrs.AhrsParams.from_config(config.attitude, config.imu.data_interval_ms, mode,
                                         config.rover.max_speed_m_s)
    state = ahrs.initial_state(params, cal.gravity_g, cal.gyro_bias_dps, cal.samples, cal.window_s,
                               yaw_rad=float(profile.yaw_rad[k_end - 1]), device_t_ms=cal.last_device_t_ms)
    speed: list[float | None] = [None] * t.shape[0]
    if with_speed:
        speed = odometry_speed(profile, np.random.default_rng(seed + 104729)).tolist()
    n = t.shape[0] - k_end
    est = np.empty((n, 3))
    sigma = np.empty(n)
    scan = np.empty(n if with_sass else 0)
    sp = sass.SassParams.from_config(config.gimbal, config.sass)
    limiter = sass.GimbalRateLimiter(sp)
    period_s = config.tasks.gimbal_period_ms / 1000.0
    servos = None
    next_gimbal_s = float(t[k_end])
    if with_sass:
        servos = GimbalServos(config.gimbal, float(t[k_end]))
    for i, k in enumerate(range(k_end, t.shape[0])):
        state = ahrs.update(state, samples[k], params, speed[k])
        roll, pitch, yaw = state.roll_pitch_yaw_rad
        est[i] = roll, pitch, yaw
        sigma[i] = state.tilt_sigma_rad
        tk = float(t[k])
        if servos is not None:
            if tk >= next_gimbal_s - 1e-9:
                cmd = limiter.update(tk, roll, pitch, state.rate_rad_s)
                servos.command(tk, cmd.roll_rad, cmd.pitch_rad)
                next_gimbal_s += period_s
            gr, gp = servos.angles_at(tk)
            scan[i] = sass.residual_tilt(float(profile.roll_rad[k]), float(profile.pitch_rad[k]), gr, gp,
                                         limiter.roll_off_rad, limiter.pitch_off_rad)
    return DriveResult(
        seed=seed, mode=mode, with_speed=with_speed, t_s=t[k_end:],
        roll_err_rad=wrap_pi_array(est[:, 0] - profile.roll_rad[k_end:]),
        pitch_err_rad=wrap_pi_array(est[:, 1] - profile.pitch_rad[k_end:]),
        yaw_err_rad=wrap_pi_array(est[:, 2] - profile.yaw_rad[k_end:]),
        tilt_sigma_rad=sigma, scan_tilt_rad=scan,
        moving_fraction=float(np.mean(profile.moving[k_end:])),
    )


def still_profile(duration_s: float, dt_s: float, roll_rad: float = 0.0, pitch_rad: float = 0.0) -> DriveProfile:
    """A rover standing still at a fixed attitude (the thesis' drift test, section 2.4)."""
    n = round(duration_s / dt_s) + 1
    t = np.arange(n, dtype=np.float64) * dt_s
    roll = np.full(n, roll_rad)
    pitch = np.full(n, pitch_rad)
    yaw = np.zeros(n)
    return DriveProfile(t_s=t, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, R=euler_to_matrices(roll, pitch, yaw),
                        omega_body_rad_s=np.zeros((n, 3)), accel_arena_m_s2=np.zeros((n, 3)),
                        speed_m_s=np.zeros(n), moving=np.zeros(n, dtype=bool))
