"""Motor controllers: deadman stop, clamping, bad commands, odometry vs truth."""

from __future__ import annotations

import math

import pytest

from marted.clock import ManualClock
from marted.config import Config
from marted.sim.drive_model import DriveModel
from marted.sim.rig import SimRig
from marted.sim.world import World


def flat_rig(**drive: float) -> SimRig:
    cfg = Config().with_updates(sim={"start": {"x_m": 1.0, "y_m": 1.9, "yaw_deg": 0.0}, "drive": drive})
    return SimRig.from_config(cfg, ManualClock(), World.flat(cfg))


def test_deadman_stops_the_wheels_about_250_ms_after_the_last_command() -> None:
    rig = flat_rig(slip=0.0)
    t = 0.0
    while t < 1.0 + 1e-9:  # commands every 50 ms up to 1.0 s
        rig.command_drive(t, 0.3, 0.3)
        t = round(t + 0.05, 9)
    last = 1.0
    rig.advance_to(last + 0.245)
    assert rig.rover.state.left_m_s == pytest.approx(0.3)
    assert rig.odometry(last + 0.245).faults == ()
    rig.advance_to(last + 0.262)
    assert rig.rover.state.left_m_s < 0.29  # braking began at 250 ms
    brake_s = 0.3 / rig.config.sim.drive.brake_decel_m_s2
    rig.advance_to(last + 0.25 + brake_s + 0.009)
    assert rig.rover.state.left_m_s == 0.0 and rig.rover.state.right_m_s == 0.0
    assert rig.odometry(last + 0.4).faults == ("deadman",)
    x_stop = rig.rover.state.x_m
    rig.advance_to(3.0)
    assert rig.rover.state.x_m == x_stop
    # A fresh command clears it.
    rig.command_drive(3.0, 0.1, 0.1)
    rig.advance_to(3.1)
    assert rig.odometry(3.1).faults == () and rig.rover.state.left_m_s == pytest.approx(0.08)


def test_commands_are_clamped_and_nan_stops() -> None:
    cfg = Config()
    dm = DriveModel(cfg.sim.drive, cfg.rover)
    dm.command(0.0, 3.0, -3.0)
    tg = dm.target(0.1)
    assert (tg.left_m_s, tg.right_m_s, tg.deadman) == (cfg.rover.max_speed_m_s, -cfg.rover.max_speed_m_s, False)
    with pytest.raises(ValueError, match="non-finite wheel speed command"):
        dm.command(0.2, math.nan, 0.1)
    tg = dm.target(0.21)
    assert (tg.left_m_s, tg.right_m_s) == (0.0, 0.0)
    assert dm.target(0.5).deadman and dm.target(0.5).decel_m_s2 == cfg.sim.drive.brake_decel_m_s2


def test_odometry_counts_wheel_travel_not_ground_travel() -> None:
    rig = flat_rig(slip=0.1, slip_jitter=0.0)
    for k in range(60):
        rig.command_drive(k * 0.05, 0.3, 0.3)
    odo = rig.odometry(3.0)
    truth = rig.rover.state
    sl, sr = rig.rover.slip_lr
    assert odo.left_m == pytest.approx(truth.left_m) and odo.t_s <= 3.0
    ground = math.hypot(truth.x_m - 1.0, truth.y_m - 1.9)
    assert ground < 0.5 * (odo.left_m + odo.right_m) * (1 - 0.5 * min(sl, sr))
    assert ground == pytest.approx(0.5 * (odo.left_m * (1 - sl) + odo.right_m * (1 - sr)), rel=2e-3)


def test_physics_does_not_depend_on_who_asks_when() -> None:
    cfg = Config().with_updates(sim={"seed": 4, "start": {"x_m": 1.0, "y_m": 1.9, "yaw_deg": 0.0}})
    world = World.generate(cfg, 4)
    commands = [(k * 0.05 + 0.013, 0.3, 0.2 + 0.002 * k) for k in range(40)]
    a = SimRig.from_config(cfg, ManualClock(), world)
    for t, left, right in commands:
        a.command_drive(t, left, right)
    a.advance_to(2.5)
    b = SimRig.from_config(cfg, ManualClock(), world)
    t_query = 0.0
    for t, left, right in commands:
        while t_query < t:  # someone polling the rig every 3 ms in between
            b.advance_to(t_query)
            t_query += 0.003
        b.command_drive(t, left, right)
    b.advance_to(2.5)
    assert a.rover.state == b.rover.state
    assert a.rover.state.x_m > 1.25  # it did drive (about 0.4 m along a curve)
