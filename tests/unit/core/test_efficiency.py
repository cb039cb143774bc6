"""The cycle's lower bound: trapezoid and triangle legs, the turns and dwells, time per state."""

from __future__ import annotations

import math

import pytest

from marted.config import Config
from marted.efficiency import cycle_bound_s, leg_bound_s, state_times_s


def test_a_long_leg_cruises_and_a_short_one_never_reaches_the_speed_limit() -> None:
    # 0.4 m/s, 0.8 m/s^2: 0.1 s and 0.02 m each to reach and to leave the speed limit.
    assert leg_bound_s(4.0, 0.4, 0.8) == pytest.approx(4.0 / 0.4 + 0.5)
    assert leg_bound_s(0.2, 0.4, 0.8) == pytest.approx(0.2 / 0.4 + 0.5)  # exactly the ramp
    assert leg_bound_s(0.1, 0.4, 0.8) == pytest.approx(2.0 * math.sqrt(0.1 / 0.8))  # triangle
    assert leg_bound_s(0.0, 0.4, 0.8) == 0.0


def test_cycle_bound_adds_dwells_two_half_turns_and_two_legs() -> None:
    cfg = Config().with_updates(rover={"max_speed_m_s": 0.4, "max_accel_m_s2": 0.8, "max_turn_rate_dps": 45.0},
                                mission={"dig_dwell_s": 30.0, "dump_dwell_s": 15.0})
    # 2 x 5 m at the limits (13 s each) + two 4 s half turns + 45 s of dwells.
    assert cycle_bound_s(10.0, cfg) == pytest.approx(45.0 + 8.0 + 2.0 * (5.0 / 0.4 + 0.5))


def test_state_times_sum_to_the_mission() -> None:
    states = [(0.0, "zero_gyro"), (4.0, "drive"), (10.0, "dig"), (40.0, "drive"), (52.5, "done")]
    times = state_times_s(states, 52.5)
    assert times == {"zero_gyro": 4.0, "drive": 18.5, "dig": 30.0, "done": 0.0}
    assert sum(times.values()) == pytest.approx(52.5)
