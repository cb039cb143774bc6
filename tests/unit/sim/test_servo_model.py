"""Gimbal servos: slew time, travel limits, deadband, re-targeting."""

from __future__ import annotations

import math

import pytest

from marted.config import GimbalConfig
from marted.sim.servo_model import GimbalServos, ServoModel


def test_60_degrees_take_about_0_23_s() -> None:
    servos = GimbalServos(GimbalConfig(travel_deg=40.0))
    servos.command(1.0, math.radians(-30.0), math.radians(30.0))
    # 60 deg of travel on one axis is 30 -> -30; do it on the pitch axis.
    servos.command(2.0, 0.0, math.radians(-30.0))
    assert servos.arrival_s() - 2.0 == pytest.approx(0.23, abs=0.005)
    assert math.degrees(servos.angles_at(2.0 + 0.115)[1]) == pytest.approx(0.0, abs=0.4)  # half way
    assert math.degrees(servos.angles_at(2.24)[1]) == pytest.approx(-30.0)
    # Constant rate in between.
    mid = [math.degrees(servos.angles_at(2.0 + f * 0.2)[1]) for f in (0.25, 0.5, 0.75)]
    assert mid[0] - mid[1] == pytest.approx(mid[1] - mid[2])


def test_travel_limit_and_state() -> None:
    servos = GimbalServos(GimbalConfig(travel_deg=40.0))
    servos.command(0.0, math.radians(60.0), math.radians(-90.0))
    st = servos.state(5.0)
    assert math.degrees(st.roll_rad) == pytest.approx(40.0)
    assert math.degrees(st.pitch_rad) == pytest.approx(-40.0)
    assert math.degrees(st.target_roll_rad) == pytest.approx(40.0)


def test_deadband_ignores_tiny_commands() -> None:
    s = ServoModel(math.radians(260.0), math.radians(0.1), math.radians(40.0))
    s.command(0.0, math.radians(0.05))
    assert s.angle_at(1.0) == 0.0
    s.command(1.0, math.radians(0.5))
    assert math.degrees(s.angle_at(2.0)) == pytest.approx(0.5)


def test_retarget_mid_slew_reverses_from_the_current_angle() -> None:
    s = ServoModel(math.radians(260.0), 0.0, math.radians(40.0))
    s.command(0.0, math.radians(30.0))
    a = s.angle_at(0.05)
    s.command(0.05, math.radians(-10.0))
    assert s.angle_at(0.05) == pytest.approx(a)
    assert s.angle_at(0.06) < a
    assert s.arrival_s() == pytest.approx(0.05 + (a + math.radians(10.0)) / math.radians(260.0))


def test_bad_targets_keep_the_old_one() -> None:
    servos = GimbalServos(GimbalConfig())
    servos.command(0.0, 0.1, 0.2)
    with pytest.raises(ValueError, match="gimbal targets must be finite"):
        servos.command(0.1, math.nan, 0.0)
    assert servos.state(1.0).roll_rad == pytest.approx(0.1)
    with pytest.raises(ValueError, match="rate > 0"):
        ServoModel(0.0, 0.0, 1.0)
