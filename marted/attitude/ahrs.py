"""The AHRS as pure step functions: ``(state, sample, dt) -> state``, no I/O (thesis section 2.3.1).

Two modes share one state type (:mod:`marted.attitude.ahrs_state`, frames and sign conventions):

* **thesis**: the gravity vector averaged in the zeroing window gives roll and pitch
  (eqs. 13-15), the initial DCM (eqs. 16-19), then every gyro sample rotates it (Rodrigues,
  eqs. 20-22) with nothing to stop the drift; angles per eqs. (24)-(26). It reproduces the
  thesis' failure: the error passes 1.07 deg within minutes.
* **fused** (default): the same propagation with the gyro bias subtracted, plus two scalar
  two-state Kalman filters (angle error, gyro bias): one shared by the two horizontal axes and
  corrected by the gravity direction, one for yaw corrected only by an external heading
  (:func:`correct_yaw`). Whenever the rover is still the gyro reading *is* the bias, so all
  three biases are tracked; while driving, the gravity reference is down-weighted and gated
  against linear accelerations (and, given the odometry speed, the centripetal term removed).
"""

from __future__ import annotations

import math
from dataclasses import replace

from marted.attitude import rotation as rot
from marted.attitude.ahrs_state import (
    RAD_PER_DEG,
    AhrsParams,
    AhrsState,
    Mode,
    check_sample,
    gravity_roll_pitch,
    initial_state,
    sample_dt,
    to_attitude,
)
from marted.attitude.rotation import Vec3
from marted.geometry import rot_z, wrap_pi
from marted.messages import ImuSample

__all__ = ["AhrsParams", "AhrsState", "Mode", "check_sample", "correct_yaw", "gravity_roll_pitch",
           "initial_state", "sample_dt", "step", "to_attitude", "update"]

_DEG = RAD_PER_DEG
G0_M_S2 = 9.80665
# The gravity reference is not used at all outside this specific-force band (impacts, free fall).
_ACCEL_NORM_BAND_G = (0.7, 1.3)
# Weight of the specific-force norm's deviation from 1 g (bumps heave the body vertically; a
# norm off by d g comes with accelerations of that order in other directions too).
_NORM_TO_HORIZONTAL = 10.0
# The stillness detector compares each accel sample with a running mean of this time constant.
_STILL_MEAN_TAU_S = 0.25
# A still sample teaches the bias only after this many quiet samples followed it (16 ms each).
_BIAS_CONFIRM_SAMPLES = 16
# How much more a turn's centripetal bound weighs than a passing acceleration.
_CENTRIPETAL_WEIGHT = 2.0
# A forward speed beyond this is no rover's (odometry glitch): the sample is used without it.
_SPEED_LIMIT_M_S = 10.0


def _rejected(state: AhrsState, reason: str) -> AhrsState:
    return replace(state, rejected=state.rejected + 1, reason=reason)


def _advanced(state: AhrsState, r: rot.Mat3, bias_rad_s: Vec3, cov: tuple[float, float, float, float, float, float],
              sample: ImuSample, accel_mean_g: Vec3, still_s: float, rate_rad_s: Vec3, rate_mean_rad_s: Vec3,
              pending_rad_s: tuple[Vec3, ...], reason: str) -> AhrsState:
    """The state after one used sample (positional: this runs every 16 ms)."""
    p11, p12, p22, y11, y12, y22 = cov
    return AhrsState(r, bias_rad_s, p11, p12, p22, y11, y12, y22, sample.device_t_ms, accel_mean_g, still_s,
                     rate_rad_s, rate_mean_rad_s, pending_rad_s, state.samples + 1, state.rejected, state.clamped,
                     reason)


def step(state: AhrsState, sample: ImuSample, dt_s: float, params: AhrsParams,
         speed_m_s: float | None = None) -> AhrsState:
    """One sample integrated over ``dt_s`` (already clamped); a bad sample leaves the estimate alone.

    ``speed_m_s`` is the forward speed along body x (wheel odometry, signed), used by fused mode
    to remove the accelerations of the motion from the gravity reference (thesis mode ignores
    it). A non-finite or impossible speed is ignored for this sample, with the reason kept; the
    IMU sample itself is still used.
    """
    reason = check_sample(sample)
    if not reason and not (params.dt_min_s * 0.999 <= dt_s <= params.dt_max_s * 1.001):
        reason = f"dt {dt_s!r} s is outside [{params.dt_min_s:g}, {params.dt_max_s:g}] s"
    if reason:
        return _rejected(state, reason)
    if params.mode == "thesis":
        return _step_thesis(state, sample, dt_s, params)
    speed_reason = ""
    # One comparison rejects NaN too.
    if speed_m_s is not None and not -_SPEED_LIMIT_M_S <= speed_m_s <= _SPEED_LIMIT_M_S:
        speed_reason = (f"speed {speed_m_s!r} m/s is not finite or beyond +-{_SPEED_LIMIT_M_S:g} m/s; "
                        "sample used without it")
        speed_m_s = None
    return _step_fused(state, sample, dt_s, params, speed_m_s, speed_reason)


def update(state: AhrsState, sample: ImuSample, params: AhrsParams,
           speed_m_s: float | None = None) -> AhrsState:
    """The sample's dt from the device timestamps (clamped, with the reason kept), then :func:`step`.

    A rejected sample does not move ``last_device_t_ms``: the next good sample then spans the
    gap, so no interval of motion is dropped. ``speed_m_s``: see :func:`step`.
    """
    reason = check_sample(sample)
    if reason:
        return _rejected(state, reason)
    dt_s, dt_reason = sample_dt(state.last_device_t_ms, sample.device_t_ms, params)
    new = step(state, sample, dt_s, params, speed_m_s)
    if dt_reason:
        if new.reason:
            dt_reason = f"{dt_reason}; {new.reason}"
        return replace(new, clamped=new.clamped + 1, reason=dt_reason)
    return new


def _predict_covariance(state: AhrsState, dt_s: float,
                        p: AhrsParams) -> tuple[float, float, float, float, float, float]:
    """Predict both two-state (angle, bias) filters, tilt and yaw: angle' = gyro - bias, the bias
    a random walk. Returns (tilt P11, P12, P22, yaw P11, P12, P22)."""
    q_angle = (p.gyro_noise_rad_s * dt_s) ** 2
    q_bias = p.bias_walk_rad_s * p.bias_walk_rad_s * dt_s
    p11, p12, p22 = state.p_tilt, state.p_tilt_bias, state.p_bias
    y11, y12, y22 = state.p_yaw, state.p_yaw_bias, state.p_bias_z
    return (p11 - 2.0 * dt_s * p12 + dt_s * dt_s * p22 + q_angle, p12 - dt_s * p22, p22 + q_bias,
            y11 - 2.0 * dt_s * y12 + dt_s * dt_s * y22 + q_angle, y12 - dt_s * y22, y22 + q_bias)


def _step_thesis(state: AhrsState, sample: ImuSample, dt_s: float, params: AhrsParams) -> AhrsState:
    gx, gy, gz = sample.gyro_dps
    wx, wy, wz = gx * _DEG, gy * _DEG, gz * _DEG
    # eqs. (20)-(22); the product's rounding is repaired every step.
    r = rot.orthonormalize(rot.mul(state.r, rot.rodrigues(wx * dt_s, wy * dt_s, wz * dt_s)))
    # No correction ever: the covariance only grows (what the mission's recalibration stops watch).
    cov = _predict_covariance(state, dt_s, params)
    return _advanced(state, r, state.bias_rad_s, cov, sample, sample.accel_g, 0.0, (wx, wy, wz),
                     state.rate_mean_rad_s, (), "")


def _step_fused(state: AhrsState, sample: ImuSample, dt_s: float, p: AhrsParams,
                speed_m_s: float | None, speed_reason: str) -> AhrsState:
    bx, by, bz = state.bias_rad_s
    gx, gy, gz = sample.gyro_dps
    wx, wy, wz = gx * _DEG - bx, gy * _DEG - by, gz * _DEG - bz
    tx, ty, tz = wx * dt_s, wy * dt_s, wz * dt_s
    inc = rot.rodrigues(tx, ty, tz)  # eqs. (20)-(22)
    # Only the predicted third row is needed before the correction: R_31..R_33 of R(t0) Exp(B).
    a6, a7, a8 = state.r[6], state.r[7], state.r[8]
    r6 = a6 * inc[0] + a7 * inc[3] + a8 * inc[6]
    r7 = a6 * inc[1] + a7 * inc[4] + a8 * inc[7]
    r8 = a6 * inc[2] + a7 * inc[5] + a8 * inc[8]

    p11, p12, p22, y11, y12, y22 = _predict_covariance(state, dt_s, p)

    # The gravity innovation: the small body-frame rotation that turns the predicted gravity
    # direction R^T (0, 0, -1) onto the measured one.
    raw_x, raw_y, raw_z = ax, ay, az = sample.accel_g
    if speed_m_s is not None:
        # The motion's own acceleration, removed before the tilt correction (what ArduPilot does
        # with airspeed). The 1044 reads R^T (g_vec - a) / g0, i.e. gravity minus a_body / g0,
        # so the gravity direction is the reading PLUS a_body / g0. The wheels carry the body
        # along its x axis: v_body = (v, 0, 0), and in the rotating body frame
        # a_body = dv/dt + omega x v_body = (dv/dt, v w_z, -v w_y). A left turn (w_z > 0)
        # accelerates toward +y (left) and reads -v w_z / g0 on y, which alone looks like a
        # positive roll (g_body y = -cos p sin r): adding v w_z / g0 cancels it. The -v w_y
        # term (riding over a crest or into a dip) moves the specific-force norm off 1 g and,
        # on a slope, the gravity direction too. dv/dt is left to the acceleration gate:
        # differenced odometry (held 20-50 ms updates, a few % of slip noise each) is noisier
        # and later than the gate is good, and speed-ups and brakes are short.
        ay = ay + speed_m_s * wz / G0_M_S2
        az = az - speed_m_s * wy / G0_M_S2
    n2 = ax * ax + ay * ay + az * az
    lo, hi = _ACCEL_NORM_BAND_G
    in_band = lo * lo < n2 < hi * hi
    ex = ey = ez = e2 = n = 0.0
    if in_band:
        n = math.sqrt(n2)
        ux, uy, uz = ax / n, ay / n, az / n
        px, py, pz = -r6, -r7, -r8
        ex, ey, ez = uy * pz - uz * py, uz * px - ux * pz, ux * py - uy * px
        e2 = 0.5 * (ex * ex + ey * ey + ez * ez)  # per-axis innovation power
    still_sig = p.still_accel_sigma_g if p.still_accel_sigma_g > p.accel_noise_g else p.accel_noise_g

    # Stillness: no rotation beyond noise, an accel steady against its running mean and
    # consistent with the predicted gravity (the slow tail of a deceleration passes the first
    # two tests), for a while.
    mx, my, mz = state.accel_mean_g
    dx, dy, dz = raw_x - mx, raw_y - my, raw_z - mz
    alpha = dt_s / _STILL_MEAN_TAU_S
    alpha = 1.0 if alpha > 1.0 else alpha
    accel_mean: Vec3 = (mx + alpha * dx, my + alpha * dy, mz + alpha * dz)
    # The mean rate catches a turn or bump starting slowly, long before one sample passes the
    # per-sample limit; bias tracking on such a sample would learn the motion as bias. Its
    # limit widens by three sigma of the bias estimate, so an uncertain bias still gets learnt.
    ox, oy, oz = state.rate_mean_rad_s
    ox, oy, oz = ox + alpha * (wx - ox), oy + alpha * (wy - oy), oz + alpha * (wz - oz)
    mean_limit2 = p.still_rate_mean_rad_s * p.still_rate_mean_rad_s + 9.0 * (2.0 * p22 + y22)
    quiet = (wx * wx + wy * wy + wz * wz < p.still_gyro_rad_s * p.still_gyro_rad_s
             and ox * ox + oy * oy + oz * oz < mean_limit2
             and dx * dx + dy * dy + dz * dz < p.still_accel_g * p.still_accel_g
             and in_band and e2 < p.accel_gate * p.accel_gate * (p11 + still_sig * still_sig))
    still_s = state.still_s + dt_s if quiet else 0.0
    still = still_s >= p.still_min_s

    # Bias learning runs a quarter second behind: a reading counts once the samples after it
    # stayed quiet too, so the first, still small rates of a turn that is starting are never
    # learnt as bias.
    confirmed: Vec3 | None = None
    if quiet:
        pending = (*state.pending_rad_s, (gx * _DEG, gy * _DEG, gz * _DEG))
        if len(pending) > _BIAS_CONFIRM_SAMPLES:
            confirmed, pending = pending[0], pending[1:]
    else:
        pending = ()

    cx = cy = cz = 0.0  # correction rotation (body frame, rad)
    if still and confirmed is not None:
        # The true rate was zero: the gyro reading measures the bias directly (H = [0, 1]).
        qx, qy, qz = confirmed[0] - bx, confirmed[1] - by, confirmed[2] - bz
        s_b = p22 + p.gyro_noise_rad_s * p.gyro_noise_rad_s
        k_angle, k_bias = p12 / s_b, p22 / s_b
        bx, by = bx + k_bias * qx, by + k_bias * qy
        cx, cy = k_angle * qx, k_angle * qy
        p11, p12, p22 = p11 - k_angle * p12, p12 - k_angle * p22, p22 - k_bias * p22
        s_z = y22 + p.gyro_noise_rad_s * p.gyro_noise_rad_s
        k_bz = y22 / s_z
        bz = bz + k_bz * qz
        # The heading is left alone (a consider-state update): its error is correlated with
        # the z-bias error, but after minutes without a heading fix that link is too loose for
        # one sample to turn the yaw by degrees. Headings come from correct_yaw.
        y12, y22 = (1.0 - k_bz) * y12, (1.0 - k_bz) * y22

    if in_band:
        if still:
            s_a = s_x = p11 + still_sig * still_sig
        else:
            r_drive = p.drive_accel_sigma_g * p.drive_accel_sigma_g
            s_gate = p11 + r_drive
            # Driving accelerations are not white: they last about drive_accel_corr_s, so one
            # sample carries only dt / corr of an independent measurement's information.
            corr = p.drive_accel_corr_s / dt_s
            s_a = p11 + r_drive * (corr if corr > 1.0 else 1.0)
            gate2 = p.accel_gate * p.accel_gate
            if e2 > gate2 * s_gate:
                # Acceleration rejection: an innovation the gyro-propagated tilt cannot explain
                # is linear acceleration (speeding up, braking, bumps). Its weight falls with the
                # square of the excess, so large ones have almost no pull; a real tilt error
                # that large widens the gate as the covariance grows, and the next stop
                # corrects it.
                excess = e2 / (gate2 * s_gate)
                s_a = s_a * excess * excess
            # Accelerations the gate cannot see also lower the weight (not the gate): a norm
            # off 1 g betrays some of them.
            d = _NORM_TO_HORIZONTAL * (n - 1.0)
            s_a = s_a + d * d
            # A turn at body rate w_z carries up to v_max * w_z of centripetal acceleration along
            # body y (without a speed input the IMU cannot see v; the rover's top speed bounds
            # it). It lasts the whole arc, so it weighs like drive_accel_corr_s of correlated
            # error, and it only tilts the reading about body x: roll loses weight in turns,
            # pitch keeps it. With the speed removed only the speed's own error is left.
            if speed_m_s is None:
                c = p.centripetal_speed_m_s * wz / G0_M_S2
            else:
                v_err = p.speed_error_frac * abs(speed_m_s) + p.speed_error_m_s
                c = v_err * wz / G0_M_S2
            s_x = s_a + c * c * (corr if corr > 1.0 else 1.0) * _CENTRIPETAL_WEIGHT
        k_x, k_angle, k_bias = p11 / s_x, p11 / s_a, p12 / s_a
        k_bias_x = p12 / s_x
        cx, cy, cz = cx + k_x * ex, cy + k_angle * ey, cz + k_angle * ez
        bx, by = bx + k_bias_x * ex, by + k_bias * ey
        # One covariance serves both axes: update it with the mean gain.
        k_angle = 0.5 * (k_x + k_angle)
        k_bias = 0.5 * (k_bias_x + k_bias)
        p22 = p22 - k_bias * p12
        p11, p12 = p11 - k_angle * p11, p12 - k_angle * p12

    if cx != 0.0 or cy != 0.0 or cz != 0.0:
        # Exp(B) Exp(c) = Exp(B + c) up to B x c / 2: below 1e-6 rad for a 40 deg/s sample.
        inc = rot.rodrigues(tx + cx, ty + cy, tz + cz)
    r = rot.orthonormalize(rot.mul(state.r, inc))
    return _advanced(state, r, (bx, by, bz), (p11, p12, p22, y11, y12, y22), sample, accel_mean, still_s,
                     (gx * _DEG - bx, gy * _DEG - by, gz * _DEG - bz), (ox, oy, oz), pending, speed_reason)


def correct_yaw(state: AhrsState, yaw_rad: float, weight: float) -> AhrsState:
    """Pull the heading toward an external one (LIDAR localization) by ``weight`` in [0, 1].

    ``weight`` acts as the Kalman gain of the yaw filter; the z-axis gyro bias moves with it
    through the yaw/bias covariance, so a stream of headings also stops the yaw drift.
    """
    if not math.isfinite(yaw_rad):
        raise ValueError(f"external yaw must be finite (got {yaw_rad!r})")
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"yaw weight must be in [0, 1] (got {weight!r})")
    _, _, yaw_est = rot.to_euler(state.r)
    innov = wrap_pi(yaw_rad - yaw_est)
    k_yaw = weight
    k_bz = weight * state.p_yaw_bias / state.p_yaw if state.p_yaw > 0.0 else 0.0
    # Rotate about the arena z axis: roll and pitch stay untouched.
    r = rot.orthonormalize(rot.mul(rot.from_array(rot_z(k_yaw * innov)), state.r))
    bx, by, bz = state.bias_rad_s
    # k_bz is negative (angle and bias errors anti-correlate): a heading behind the truth means
    # the bias was over-estimated.
    bz = bz + k_bz * innov
    y11 = (1.0 - k_yaw) * state.p_yaw
    y12 = (1.0 - k_yaw) * state.p_yaw_bias
    y22 = max(state.p_bias_z - k_bz * state.p_yaw_bias, 0.0)
    return replace(state, r=r, bias_rad_s=(bx, by, bz), p_yaw=y11, p_yaw_bias=y12, p_bias_z=y22, reason="")
