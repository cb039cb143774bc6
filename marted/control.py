"""Waypoint following for a skid-steer rover: turn in place, then drive straight legs (pure).

The planner's paths are zero-point turns and straight lines (thesis 5.2), so the follower has
two modes. ``turn``: spin in place toward the next leg's heading until within a tolerance.
``drive``: follow the straight leg with a speed profile that can still stop at the waypoint
(v = sqrt(2 a s)) and a steering term on heading error and cross-track error, so odometry
drift is corrected toward the planned line rather than accumulated.

A leg can also be driven in **reverse**: the rover keeps its back to the leg's direction and
moves backwards along it (backing out along the path just driven, where there is no room to
turn). A skid-steer rover is a unicycle, symmetric in the direction of travel: with the motion
direction (yaw + pi) in place of the yaw, the same heading and cross-track law steers it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from marted.geometry import wrap_pi

if TYPE_CHECKING:
    from marted.config import RoverConfig


# The largest turn at a waypoint flown as an arc (the planner's lattice turns by 45 deg steps).
MAX_ARC_TURN_RAD = math.radians(45.0)
# Heading error beyond which a leg turns in place again; a leg entered on an arc allows its turn.
SPIN_ABOVE_RAD = math.radians(30.0)
ARC_SPIN_ABOVE_RAD = MAX_ARC_TURN_RAD + math.radians(5.0)
# A spin decelerates at this fraction of the wheels' yaw acceleration (margin for the drive's lag).
SPIN_DECEL_FRACTION = 0.6


@dataclass(frozen=True, slots=True)
class FollowParams:
    max_speed_m_s: float
    max_accel_m_s2: float
    max_turn_rate_rad_s: float
    track_m: float
    heading_tolerance_rad: float = math.radians(1.5)
    arrive_tolerance_m: float = 0.03
    k_heading: float = 2.5  # 1/s: heading error -> turn rate while driving
    k_cross: float = 3.0  # 1/(m s): cross-track error -> turn rate while driving
    min_turn_rate_rad_s: float = math.radians(4.0)
    min_speed_m_s: float = 0.03
    # Backing up the LIDAR sees nothing ahead of the motion: slower, over ground already driven.
    reverse_speed_m_s: float = 0.2

    @classmethod
    def from_config(cls, rover: RoverConfig) -> FollowParams:
        """The rover's limits and track; the controller gains keep their defaults."""
        return cls(rover.max_speed_m_s, rover.max_accel_m_s2, math.radians(rover.max_turn_rate_dps), rover.track_m)


@dataclass(frozen=True, slots=True)
class FollowCommand:
    left_m_s: float
    right_m_s: float
    mode: Literal["turn", "drive", "arrived"]
    heading_error_rad: float
    cross_track_m: float
    remaining_m: float


def _wheels(v_m_s: float, omega_rad_s: float, track_m: float) -> tuple[float, float]:
    half = 0.5 * track_m * omega_rad_s
    return v_m_s - half, v_m_s + half


def corner(p: FollowParams, turn_rad: float, max_deviation_m: float) -> tuple[float, float]:
    """(speed m/s, handover m) to fly a waypoint where the path turns by ``turn_rad`` as an arc.

    At the turn-rate limit an arc of speed v has radius r = v / omega_max; tangent to both legs
    it starts b = r tan(turn / 2) before the waypoint and passes inside it by
    r (1 / cos(turn / 2) - 1), which ``max_deviation_m`` bounds. (0, 0): stop and turn in place.
    """
    half = 0.5 * abs(turn_rad)
    if half < 1e-6:
        return p.max_speed_m_s, 0.0
    if half >= 0.5 * MAX_ARC_TURN_RAD + 1e-9:
        return 0.0, 0.0
    r_m = max_deviation_m / (1.0 / math.cos(half) - 1.0)
    v = min(p.max_speed_m_s, r_m * p.max_turn_rate_rad_s)
    if v < 2.0 * p.min_speed_m_s:
        return 0.0, 0.0
    return v, v / p.max_turn_rate_rad_s * math.tan(half)


def follow_step(
    x_m: float, y_m: float, yaw_rad: float,
    start_xy: tuple[float, float], goal_xy: tuple[float, float],
    p: FollowParams, turning: bool,
    final_yaw_rad: float | None = None,
    reverse: bool = False,
    exit_speed_m_s: float = 0.0,
    handover_m: float = 0.0,
    spin_above_rad: float = SPIN_ABOVE_RAD,
) -> FollowCommand:
    """One control step toward ``goal_xy`` along the leg from ``start_xy``.

    ``turning`` is the caller's mode memory: True until the heading is within tolerance at the
    start of a leg (hysteresis: a leg is not re-entered into turn mode for small errors).
    With ``final_yaw_rad``, a leg of zero length becomes a pure turn to that yaw.
    With ``reverse`` the rover drives the leg backwards: it aligns its back with the leg
    (heading error against yaw + pi) and commands a negative speed.
    With ``exit_speed_m_s`` (see :func:`corner`) the leg ends ``handover_m`` before its goal at
    that speed, still moving, for the next leg to turn on as an arc: a leg entered moving
    (``turning`` False, ``spin_above_rad`` ``ARC_SPIN_ABOVE_RAD``) steers onto its line at the
    turn-rate limit; otherwise a heading error over ``spin_above_rad`` is a turn in place.
    """
    sx, sy = start_xy
    gx, gy = goal_xy
    dx, dy = gx - sx, gy - sy
    length = math.hypot(dx, dy)
    if length < 1e-6:
        if final_yaw_rad is None:
            return FollowCommand(0.0, 0.0, "arrived", 0.0, 0.0, 0.0)
        e = wrap_pi(final_yaw_rad - yaw_rad)
        if abs(e) <= p.heading_tolerance_rad:
            return FollowCommand(0.0, 0.0, "arrived", e, 0.0, 0.0)
        return _turn(e, p, 0.0, 0.0)
    ux, uy = dx / length, dy / length
    heading = math.atan2(uy, ux)
    # The direction the body must face: the leg's, or its opposite when backing along it.
    facing = wrap_pi(heading + math.pi) if reverse else heading
    # Along-track remaining and cross-track (positive: rover left of the line).
    rx, ry = x_m - sx, y_m - sy
    along = rx * ux + ry * uy
    cross = -rx * uy + ry * ux
    remaining = length - along
    e = wrap_pi(facing - yaw_rad)
    moving_exit = exit_speed_m_s > 0.0 and not reverse
    if remaining <= (max(handover_m, p.arrive_tolerance_m) if moving_exit else p.arrive_tolerance_m):
        if moving_exit:
            left, right = _wheels(exit_speed_m_s * max(0.0, math.cos(e)), 0.0, p.track_m)
            return FollowCommand(left, right, "arrived", e, cross, remaining)
        return FollowCommand(0.0, 0.0, "arrived", e, cross, remaining)
    if (turning or abs(e) > spin_above_rad) and abs(e) > p.heading_tolerance_rad:
        return _turn(e, p, cross, remaining)
    # Steer back to the line: aim at the heading that closes the cross-track error.
    v_max = min(p.max_speed_m_s, p.reverse_speed_m_s) if reverse else p.max_speed_m_s
    v_end = min(exit_speed_m_s, v_max) if moving_exit else 0.0
    to_end = max(remaining - (handover_m if moving_exit else 0.0), 0.0)
    v = min(v_max, math.sqrt(v_end * v_end + 2.0 * p.max_accel_m_s2 * to_end))
    v = max(v, p.min_speed_m_s) * max(0.0, math.cos(e))
    # The motion direction turns with the yaw either way, so the same law closes the error:
    # turning clockwise moves a rover left of the line (cross > 0) back to the right of its
    # motion, forwards or backwards.
    omega = p.k_heading * e - p.k_cross * cross
    if reverse:
        v = -v
    omega = max(-p.max_turn_rate_rad_s, min(p.max_turn_rate_rad_s, omega))
    left, right = _wheels(v, omega, p.track_m)
    return FollowCommand(left, right, "drive", e, cross, remaining)


def _turn(e: float, p: FollowParams, cross: float, remaining: float) -> FollowCommand:
    # The rate that stops at the middle of the tolerance decelerating at SPIN_DECEL_FRACTION of
    # the yaw acceleration the wheels can give (2 a / track): the spin ends at the limit rate
    # instead of closing its last 15 deg exponentially, and stops short of overshooting.
    decel = SPIN_DECEL_FRACTION * 2.0 * p.max_accel_m_s2 / p.track_m
    to_go = max(abs(e) - 0.5 * p.heading_tolerance_rad, 0.0)
    mag = min(p.max_turn_rate_rad_s, max(p.min_turn_rate_rad_s, math.sqrt(2.0 * decel * to_go)))
    omega = math.copysign(mag, e)
    left, right = _wheels(0.0, omega, p.track_m)
    return FollowCommand(left, right, "turn", e, cross, remaining)
