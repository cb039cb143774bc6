"""Pose tracking between LIDAR fixes: an EKF on wheel odometry, AHRS yaw and landmark fixes.

Thesis 3.1: dead reckoning carries the pose between the (slower, exact) landmark fixes, and
each fix removes the error it has accumulated. The state is the BODY pose in the arena frame
and the offset of the AHRS heading against the arena, ``s = (x_m, y_m, yaw_rad, ahrs_offset_rad)``:

* **predict** from the wheel travel of both sides (skid steer: the wheel turn rate is poor, so
  it carries a large variance), a midpoint arc model;
* **AHRS yaw** measures ``yaw + ahrs_offset`` (a random walk the fixes make observable);
* **LIDAR fix** measures the body pose (the fix's sensor pose moved back by the mount lever
  arm). A fix whose Mahalanobis distance exceeds the gate is flagged and not applied; when
  several rejected fixes in a row agree with each other the filter re-initializes from the
  latest one (the rover was moved, or dead reckoning failed).

The step functions are pure; :class:`PoseTracker` only keeps the latest state and odometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marted.config import LocalizationConfig, RoverConfig
from marted.geometry import wrap_pi
from marted.localization.result import Fix, PosePrior
from marted.messages import Attitude, FloatArray, Pose2D, WheelOdometry

_DT_MAX_S = 1.0  # a late odometry sample never feeds a longer step to the drift model
_ODOMETRY_SLACK_M = 0.02  # wheel travel allowed beyond twice the top speed (quantization, jitter)
_H_FIX = np.hstack([np.eye(3), np.zeros((3, 1))])
_H_YAW = np.array([[0.0, 0.0, 1.0, 1.0]])


@dataclass(frozen=True, slots=True)
class TrackState:
    """Filter state: mean ``(x_m, y_m, yaw_rad, ahrs_offset_rad)`` and its 4x4 covariance."""

    t_s: float
    mean: FloatArray = field(compare=False)
    cov: FloatArray = field(compare=False)
    rejected_streak: int = 0
    # Innovation of the last rejected fix: the next one must agree with it to count a streak.
    last_rejected: FloatArray | None = field(default=None, compare=False)


@dataclass(frozen=True, slots=True)
class FixDecision:
    """What the tracker did with a fix."""

    accepted: bool
    reset: bool
    mahalanobis2: float
    reason: str


def body_from_sensor(fix: Fix, lidar_forward_m: float) -> tuple[FloatArray, FloatArray]:
    """Body pose and covariance from a fix of the sensor pose (sensor ``lidar_forward_m`` ahead)."""
    c, s = math.cos(fix.yaw_rad), math.sin(fix.yaw_rad)
    z = np.array([fix.x_m - lidar_forward_m * c, fix.y_m - lidar_forward_m * s, fix.yaw_rad])
    J = np.array([[1.0, 0.0, lidar_forward_m * s], [0.0, 1.0, -lidar_forward_m * c], [0.0, 0.0, 1.0]])
    return z, J @ fix.cov @ J.T


def initial_state(fix: Fix, t_s: float, cfg: LocalizationConfig, lidar_forward_m: float,
                  ahrs_yaw_rad: float | None = None) -> TrackState:
    """Start tracking from an accepted fix; the AHRS offset from the AHRS yaw when given."""
    if not fix.ok:
        raise ValueError(f"cannot start tracking from a failed fix: {fix.reason}")
    z, R = body_from_sensor(fix, lidar_forward_m)
    mean = np.zeros(4)
    mean[:3] = z
    P = np.zeros((4, 4))
    P[:3, :3] = R
    sigma_b = math.radians(cfg.ahrs_offset_sigma_deg)
    if ahrs_yaw_rad is not None and math.isfinite(ahrs_yaw_rad):
        mean[3] = wrap_pi(ahrs_yaw_rad - z[2])
        # The offset inherits the fix's yaw error (fully correlated) plus the AHRS noise.
        P[3, 3] = R[2, 2] + math.radians(cfg.ahrs_yaw_sigma_deg) ** 2
        P[3, :3] = P[:3, 3] = -R[2, :3]
    else:
        P[3, 3] = sigma_b**2
    return TrackState(t_s, mean, P)


def predict(state: TrackState, ds_m: float, dyaw_rad: float, t_s: float, cfg: LocalizationConfig,
            yaw_sigma_frac: float | None = None) -> TrackState:
    """Dead reckoning over a wheel-travel step ``ds_m`` with turn ``dyaw_rad`` ending at ``t_s``.

    The turn comes from the wheels (``yaw_sigma_frac`` None: ``cfg.wheel_yaw_sigma_frac``) or
    from the AHRS yaw increment, which a skid-steer rover measures far better than its wheels.
    """
    dt_s = min(max(t_s - state.t_s, 0.0), _DT_MAX_S)
    x, y, yaw, b = state.mean
    mid = yaw + 0.5 * dyaw_rad  # midpoint heading of the arc
    c, s = math.cos(mid), math.sin(mid)
    mean = np.array([x + ds_m * c, y + ds_m * s, wrap_pi(yaw + dyaw_rad), b])
    F = np.eye(4)
    F[0, 2] = -ds_m * s
    F[1, 2] = ds_m * c
    # Noise of (along-track, lateral slip, turn) mapped into the state; the travel errors are
    # random walks over the distance (variance proportional to |ds|).
    var_along = cfg.odometry_sigma_m_sqrt_m**2 * abs(ds_m)
    var_lat = cfg.lateral_sigma_m_sqrt_m**2 * abs(ds_m)
    frac = cfg.wheel_yaw_sigma_frac if yaw_sigma_frac is None else yaw_sigma_frac
    var_turn = (frac * dyaw_rad) ** 2
    G = np.array([[c, -s, -0.5 * ds_m * s], [s, c, 0.5 * ds_m * c], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    Q = G @ np.diag([var_along, var_lat, var_turn]) @ G.T
    Q[3, 3] += math.radians(cfg.ahrs_offset_walk_deg_sqrt_s) ** 2 * dt_s
    P = F @ state.cov @ F.T + Q
    return TrackState(max(t_s, state.t_s), mean, P, state.rejected_streak, state.last_rejected)


def _update(state: TrackState, nu: FloatArray, H: FloatArray, R: FloatArray) -> TrackState:
    P = state.cov
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    mean = state.mean + K @ nu
    mean[2] = wrap_pi(float(mean[2]))
    mean[3] = wrap_pi(float(mean[3]))
    IKH = np.eye(4) - K @ H
    cov = IKH @ P @ IKH.T + K @ R @ K.T  # Joseph form keeps P symmetric positive
    return TrackState(state.t_s, mean, 0.5 * (cov + cov.T), state.rejected_streak, state.last_rejected)


def update_ahrs_yaw(state: TrackState, ahrs_yaw_rad: float, cfg: LocalizationConfig) -> TrackState:
    """Apply one AHRS yaw (the arena-frame yaw the AHRS reports); non-finite input is ignored."""
    if not math.isfinite(ahrs_yaw_rad):
        return state
    nu = np.array([wrap_pi(ahrs_yaw_rad - float(state.mean[2] + state.mean[3]))])
    R = np.array([[math.radians(cfg.ahrs_yaw_sigma_deg) ** 2]])
    return _update(state, nu, _H_YAW, R)


def update_fix(state: TrackState, fix: Fix, cfg: LocalizationConfig, lidar_forward_m: float,
               at: tuple[float, float, float] | None = None) -> tuple[TrackState, FixDecision]:
    """Gate and apply one LIDAR fix.

    ``at``: the tracked body pose at the scan's time, for a fix from a scan taken on the move
    (a delayed measurement): the innovation is taken against it and the correction applied to
    the state now. Over the scan's latency (tens of ms) the motion's own correction is second
    order (the displacement since the scan times the yaw correction: under 0.1 mm).
    """
    if not fix.ok:
        return state, FixDecision(False, False, math.nan, f"no fix: {fix.reason}")
    z, R = body_from_sensor(fix, lidar_forward_m)
    nu = z - (state.mean[:3] if at is None else np.asarray(at, dtype=float))
    nu[2] = wrap_pi(float(nu[2]))
    S = _H_FIX @ state.cov @ _H_FIX.T + R
    d2 = float(nu @ np.linalg.solve(S, nu))
    if d2 <= cfg.gate_chi2:
        new = _update(state, nu, _H_FIX, R)
        return (TrackState(new.t_s, new.mean, new.cov, 0, None),
                FixDecision(True, False, d2, ""))
    # Rejected. Consecutive rejected fixes that agree (same innovation: the truth jumped) count.
    agree = (state.last_rejected is not None
             and float((nu - state.last_rejected) @ np.linalg.solve(2.0 * S, nu - state.last_rejected))
             <= cfg.gate_chi2)
    streak = state.rejected_streak + 1 if agree else 1
    if streak >= cfg.reset_after_rejections:
        P = state.cov.copy()
        P[:3, :] = 0.0
        P[:, :3] = 0.0
        P[:3, :3] = R
        P[3, 3] = state.cov[3, 3] + R[2, 2]
        mean = state.mean.copy()
        mean[:3] = z
        return (TrackState(state.t_s, mean, P, 0, None),
                FixDecision(True, True, d2, f"reset after {streak} consistent rejected fixes"))
    return (TrackState(state.t_s, state.mean, state.cov, streak, nu),
            FixDecision(False, False, d2, f"gated: Mahalanobis^2 {d2:.1f} > {cfg.gate_chi2:g}"))


class PoseTracker:
    """Keeps the latest :class:`TrackState` and odometry sample; feeds the pure step functions."""

    def __init__(self, rover: RoverConfig, localization: LocalizationConfig) -> None:
        self.cfg = localization
        self.lidar_forward_m = rover.lidar_forward_m
        self.track_m = rover.track_m
        self.max_speed_m_s = rover.max_speed_m_s
        self.state: TrackState | None = None
        self._odom: WheelOdometry | None = None
        self._ahrs_yaw_rad: float | None = None
        self.ignored_inputs = 0  # odometry or attitude samples that could not be used

    def initialize(self, fix: Fix, t_s: float, ahrs_yaw_rad: float | None = None) -> None:
        """Start from an accepted fix; the AHRS offset from the given (or the latest) AHRS yaw."""
        yaw = self._ahrs_yaw_rad if ahrs_yaw_rad is None else ahrs_yaw_rad
        self.state = initial_state(fix, t_s, self.cfg, self.lidar_forward_m, yaw)

    def on_odometry(self, odom: WheelOdometry, ahrs_yaw_rad: float | None = None) -> bool:
        """Predict with the wheel travel since the previous sample; False when the sample is unusable.

        With ``ahrs_yaw_rad`` (the AHRS heading at the same time) the turn is the AHRS yaw
        increment instead of the wheels' (skid steer slips most when it turns).
        """
        values = (odom.t_s, odom.left_m, odom.right_m)
        if not all(math.isfinite(v) for v in values):
            self.ignored_inputs += 1
            return False
        if ahrs_yaw_rad is not None and not math.isfinite(ahrs_yaw_rad):
            ahrs_yaw_rad = None
        prev, self._odom = self._odom, odom
        prev_yaw, self._ahrs_yaw_rad = self._ahrs_yaw_rad, ahrs_yaw_rad
        if prev is None or self.state is None:
            return True
        if odom.t_s < prev.t_s:
            self.ignored_inputs += 1
            return False
        dl = odom.left_m - prev.left_m
        dr = odom.right_m - prev.right_m
        # More travel than the rover can make in the interval: a counter reset or a corrupt
        # frame. Skip it (the next sample is measured from this one).
        limit_m = 2.0 * self.max_speed_m_s * (odom.t_s - prev.t_s) + _ODOMETRY_SLACK_M
        if abs(dl) > limit_m or abs(dr) > limit_m:
            self.ignored_inputs += 1
            return False
        if ahrs_yaw_rad is not None and prev_yaw is not None:
            dyaw, frac = wrap_pi(ahrs_yaw_rad - prev_yaw), self.cfg.gyro_yaw_sigma_frac
        else:
            dyaw, frac = (dr - dl) / self.track_m, None
        self.state = predict(self.state, 0.5 * (dl + dr), dyaw, odom.t_s, self.cfg, frac)
        return True

    def on_attitude(self, attitude: Attitude) -> bool:
        if not math.isfinite(attitude.yaw_rad):
            self.ignored_inputs += 1
            return False
        self._ahrs_yaw_rad = attitude.yaw_rad
        if self.state is None:
            return True
        self.state = update_ahrs_yaw(self.state, attitude.yaw_rad, self.cfg)
        return True

    def on_fix(self, fix: Fix, t_s: float, at: tuple[float, float, float] | None = None) -> FixDecision:
        """Apply a fix; ``at`` is the tracked body pose at the scan's time (see :func:`update_fix`)."""
        if self.state is None:
            if not fix.ok:
                return FixDecision(False, False, math.nan, f"no fix: {fix.reason}")
            self.initialize(fix, t_s)
            return FixDecision(True, True, 0.0, "first fix starts tracking")
        self.state, decision = update_fix(self.state, fix, self.cfg, self.lidar_forward_m, at)
        return decision

    def pose(self) -> Pose2D | None:
        """Body pose with its 3x3 covariance (None before the first fix)."""
        if self.state is None:
            return None
        m = self.state.mean
        return Pose2D(self.state.t_s, float(m[0]), float(m[1]), float(m[2]), self.state.cov[:3, :3].copy())

    def sensor_prior(self, at: tuple[float, float, float] | None = None) -> PosePrior | None:
        """The tracked SENSOR pose as a localizer prior (None before the first fix).

        Sigmas: the larger principal position sigma and the yaw sigma, with the fix floor under
        them so a converged filter does not reject the fix that refines it. ``at``: the body
        pose at an earlier time (a scan taken on the move) in place of the latest mean.
        """
        if self.state is None:
            return None
        x, y, yaw = (float(v) for v in (self.state.mean[:3] if at is None else at))
        c, s = math.cos(yaw), math.sin(yaw)
        J = np.array([[1.0, 0.0, -self.lidar_forward_m * s], [0.0, 1.0, self.lidar_forward_m * c], [0.0, 0.0, 1.0]])
        P = J @ self.state.cov[:3, :3] @ J.T
        sigma_m = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (P[:2, :2] + P[:2, :2].T)).max()), 0.0))
        sigma_yaw = math.sqrt(max(float(P[2, 2]), 0.0))
        return PosePrior(x + self.lidar_forward_m * c, y + self.lidar_forward_m * s, yaw,
                         max(sigma_m, 10.0 * self.cfg.fix_sigma_floor_m),
                         max(sigma_yaw, math.radians(10.0 * self.cfg.fix_sigma_floor_deg)))

    def yaw_hint_rad(self, at: tuple[float, float, float] | None = None) -> float | None:
        """The sensor yaw to give the localizer (the LIDAR mount has no yaw of its own)."""
        if self.state is None:
            return None
        return float(self.state.mean[2] if at is None else at[2])
