"""The simulated motor controllers: wheel-speed commands in, encoder odometry out, deadman.

The controllers keep the latest command and the time it arrived. While commands are fresh the
wheels are driven toward the commanded speeds (clamped to ``rover.max_speed_m_s``; the ramp
itself is the rover body's acceleration limit, :mod:`marted.sim.rover`). When no command has
arrived for ``sim.drive.deadman_ms`` (250 ms) the deadman trips: the target becomes zero and the
controllers brake at ``sim.drive.brake_decel_m_s2`` until a new command arrives. Odometry is
what the wheel encoders count: cumulative wheel-surface travel per side and the current wheel
speeds, which differ from the ground truth by the slip (the wheels turn, the rover skids).

The model in full, with what it leaves out: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from marted.config import RoverConfig, SimDriveConfig
from marted.messages import WheelOdometry


@dataclass(frozen=True, slots=True)
class DriveTarget:
    """What the controllers drive the wheels toward at one instant."""

    left_m_s: float
    right_m_s: float
    # Deceleration to use (the brake when the deadman has tripped, else None: the normal ramp).
    decel_m_s2: float | None
    deadman: bool


class DriveModel:
    def __init__(self, cfg: SimDriveConfig, rover: RoverConfig) -> None:
        self.cfg = cfg
        self.max_speed_m_s = rover.max_speed_m_s
        self.deadman_s = cfg.deadman_ms * 1e-3
        self._left_m_s = 0.0
        self._right_m_s = 0.0
        self.last_command_t_s: float | None = None
        self.commands = 0

    def command(self, t_s: float, left_m_s: float, right_m_s: float) -> None:
        """A command arriving at ``t_s``; non-finite speeds stop the wheels and raise ValueError."""
        if not (math.isfinite(left_m_s) and math.isfinite(right_m_s)):
            # A garbled command must not keep the wheels turning: stop at once.
            self._left_m_s = self._right_m_s = 0.0
            self.last_command_t_s = t_s
            raise ValueError(f"drive: non-finite wheel speed command ({left_m_s}, {right_m_s}); wheels stopped")
        vmax = self.max_speed_m_s
        self._left_m_s = min(vmax, max(-vmax, left_m_s))
        self._right_m_s = min(vmax, max(-vmax, right_m_s))
        self.last_command_t_s = t_s
        self.commands += 1

    def deadman_tripped(self, t_s: float) -> bool:
        last = self.last_command_t_s
        # A small tolerance so a deadline that falls on a physics step boundary trips on it.
        return last is None or t_s - last > self.deadman_s - 1e-9

    def target(self, t_s: float) -> DriveTarget:
        if self.deadman_tripped(t_s):
            return DriveTarget(0.0, 0.0, self.cfg.brake_decel_m_s2, True)
        return DriveTarget(self._left_m_s, self._right_m_s, None, False)

    def odometry(self, t_s: float, left_m: float, right_m: float, left_m_s: float,
                 right_m_s: float) -> WheelOdometry:
        """What the controllers report: encoder travel and speeds, and the deadman as a fault."""
        faults = ("deadman",) if self.last_command_t_s is not None and self.deadman_tripped(t_s) else ()
        return WheelOdometry(t_s=t_s, left_m=left_m, right_m=right_m, left_m_s=left_m_s,
                             right_m_s=right_m_s, faults=faults)
