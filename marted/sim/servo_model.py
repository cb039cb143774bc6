"""The simulated gimbal servos: two Hitec HS-5645MG on the SPT200TR mount.

Each servo slews toward its commanded angle at a constant rate (``gimbal.rate_dps``, about
60 deg per 0.23 s at 4.8 V, hardware.md section 5) and stops on it. A command that differs from
the current angle by no more than the deadband (``gimbal.deadband_deg``) does not move the
servo, as a servo amplifier ignores errors inside its deadband. Targets are clamped to the
usable travel (``+- gimbal.travel_deg`` about level). The position is a closed-form function of
time, so the angle at any instant (e.g. a LIDAR scan's timestamp) is exact and costs nothing.

Fidelity: no acceleration phase, overshoot or load-dependent speed, no gear backlash, no
position noise or pulse-width quantisation, no stall; a new target while moving starts a new
slew from the current angle at once (no servo frame period latency).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from marted.config import GimbalConfig
from marted.messages import GimbalState


@dataclass(frozen=True, slots=True)
class _Slew:
    t0_s: float
    start_rad: float
    target_rad: float


class ServoModel:
    """One servo: constant-rate slew to a clamped target, with a deadband."""

    def __init__(self, rate_rad_s: float, deadband_rad: float, travel_rad: float, t_s: float = 0.0,
                 angle_rad: float = 0.0) -> None:
        if not rate_rad_s > 0.0 or deadband_rad < 0.0 or not travel_rad > 0.0:
            raise ValueError(f"servo needs rate > 0, deadband >= 0, travel > 0 "
                             f"(got {rate_rad_s}, {deadband_rad}, {travel_rad})")
        self.rate_rad_s = rate_rad_s
        self.deadband_rad = deadband_rad
        self.travel_rad = travel_rad
        a = self.clamp(angle_rad)
        self._slew = _Slew(t_s, a, a)
        self._commanded_rad = a

    def clamp(self, angle_rad: float) -> float:
        return min(self.travel_rad, max(-self.travel_rad, angle_rad))

    @property
    def target_rad(self) -> float:
        """The last commanded angle (clamped to travel)."""
        return self._commanded_rad

    def angle_at(self, t_s: float) -> float:
        s = self._slew
        span = s.target_rad - s.start_rad
        moved = self.rate_rad_s * max(0.0, t_s - s.t0_s)
        if moved >= abs(span) - 1e-12:  # arrival, robust to the rounding of a sleep until arrival_s()
            return s.target_rad
        return s.start_rad + math.copysign(moved, span)

    def arrival_s(self) -> float:
        """When the current slew ends."""
        s = self._slew
        return s.t0_s + abs(s.target_rad - s.start_rad) / self.rate_rad_s

    def command(self, t_s: float, target_rad: float) -> None:
        """A new target at ``t_s`` (clamped to travel; inside the deadband: ignored)."""
        if not math.isfinite(target_rad):
            raise ValueError(f"servo target must be finite (got {target_rad})")
        now = self.angle_at(t_s)
        target = self.clamp(target_rad)
        self._commanded_rad = target
        if abs(target - now) <= self.deadband_rad:
            # Inside the deadband the amplifier does not drive the motor: the servo rests here.
            self._slew = _Slew(t_s, now, now)
            return
        self._slew = _Slew(t_s, now, target)


class GimbalServos:
    """The roll (outer) and pitch (inner) servos of the mount, angles about level."""

    def __init__(self, cfg: GimbalConfig, t_s: float = 0.0) -> None:
        rate = math.radians(cfg.rate_dps)
        deadband = math.radians(cfg.deadband_deg)
        travel = math.radians(cfg.travel_deg)
        self.roll = ServoModel(rate, deadband, travel, t_s)
        self.pitch = ServoModel(rate, deadband, travel, t_s)

    def command(self, t_s: float, roll_rad: float, pitch_rad: float) -> None:
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)):
            raise ValueError(f"gimbal targets must be finite (got roll {roll_rad}, pitch {pitch_rad})")
        self.roll.command(t_s, roll_rad)
        self.pitch.command(t_s, pitch_rad)

    def angles_at(self, t_s: float) -> tuple[float, float]:
        return self.roll.angle_at(t_s), self.pitch.angle_at(t_s)

    def arrival_s(self) -> float:
        return max(self.roll.arrival_s(), self.pitch.arrival_s())

    def state(self, t_s: float) -> GimbalState:
        r, p = self.angles_at(t_s)
        return GimbalState(t_s=t_s, roll_rad=r, pitch_rad=p, target_roll_rad=self.roll.target_rad,
                           target_pitch_rad=self.pitch.target_rad)
