"""How close a mission runs to its kinematic limit: the lower bound of a cycle, and where time goes.

A dig-and-dump cycle cannot take less than the dig and dump dwells, two 180-degree turns at the
turn-rate limit, and the route it drove covered as two straight legs at the speed and
acceleration limits (trapezoid or, for a short leg, triangle velocity profile). The bound uses
the route actually driven, so a detour is charged to the route, not to the driving; efficiency
is bound / actual, per cycle and overall. Pure functions of the config and the mission's log.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from marted.config import Config


def leg_bound_s(distance_m: float, max_speed_m_s: float, max_accel_m_s2: float) -> float:
    """Least time over ``distance_m`` from rest to rest at the speed and acceleration limits."""
    if distance_m <= 0.0:
        return 0.0
    ramp_m = max_speed_m_s * max_speed_m_s / max_accel_m_s2  # accelerating and braking
    if distance_m >= ramp_m:
        return distance_m / max_speed_m_s + max_speed_m_s / max_accel_m_s2
    return 2.0 * math.sqrt(distance_m / max_accel_m_s2)


def cycle_bound_s(route_m: float, config: Config) -> float:
    """The lower bound of one cycle that drove ``route_m`` in all (out and back)."""
    r, m = config.rover, config.mission
    turn_s = math.pi / math.radians(r.max_turn_rate_dps)
    return (m.dig_dwell_s + m.dump_dwell_s + 2.0 * turn_s
            + 2.0 * leg_bound_s(0.5 * route_m, r.max_speed_m_s, r.max_accel_m_s2))


def state_times_s(states: Sequence[tuple[float, str]], end_s: float) -> dict[str, float]:
    """Seconds spent in each state, from the ``(t_s, name)`` transitions up to ``end_s``."""
    out: dict[str, float] = {}
    for (t_s, name), nxt in zip(states, [*states[1:], (end_s, "")], strict=True):
        out[name] = out.get(name, 0.0) + max(0.0, nxt[0] - t_s)
    return out
