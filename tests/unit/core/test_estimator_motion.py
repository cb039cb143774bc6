"""The estimator's queries for perceiving on the move: the tracked pose at a scan's own time, a
fix from a scan taken while driving, and how far a route runs over ground the map knows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.estimator import Estimator
from marted.localization import Fix
from marted.messages import WheelOdometry

CONFIG = Config()
F = CONFIG.rover.lidar_forward_m


def _fix(x: float, y: float, yaw: float, sd_m: float = 0.003) -> Fix:
    return Fix(True, x + F * math.cos(yaw), y + F * math.sin(yaw), yaw, np.diag([sd_m**2, sd_m**2, 1e-6]), (), "")


def _driving(core: Estimator, v_m_s: float = 0.4, dt_s: float = 0.05, steps: int = 10, t0_s: float = 1.0) -> None:
    """Straight along +x at v: odometry every dt (no AHRS: the wheels give the turn, none)."""
    for k in range(steps + 1):
        d = v_m_s * dt_s * k
        core.on_odometry(WheelOdometry(t0_s + dt_s * k, d, d, v_m_s, v_m_s))


def test_body_at_interpolates_and_extrapolates_the_track() -> None:
    core = Estimator(CONFIG)
    assert core.body_at(1.0) is None
    core.apply_fix(_fix(2.0, 1.0, 0.0), 1.0, initial=True)
    _driving(core)
    x, y, yaw = core.body_at(1.225)  # between two odometry steps
    assert x == pytest.approx(2.0 + 0.4 * 0.225, abs=1e-6) and y == pytest.approx(1.0) and yaw == pytest.approx(0.0)
    x_late, _, _ = core.body_at(1.5 + 0.03)  # 30 ms past the last step: carried on at the speed
    assert x_late == pytest.approx(2.0 + 0.4 * 0.53, abs=1e-6)
    x_far, _, _ = core.body_at(3.0)  # never more than 0.1 s ahead
    assert x_far == pytest.approx(2.0 + 0.4 * 0.6, abs=1e-6)


def test_a_fix_on_the_move_corrects_the_track_now_and_its_history() -> None:
    core = Estimator(CONFIG)
    core.apply_fix(_fix(2.0, 1.0, 0.0), 1.0, initial=True)
    _driving(core)
    # The scan at t = 1.25 s says the body was 1 cm further on than the track has it.
    at = core.body_at(1.25)
    assert at is not None
    decision = core.apply_fix(_fix(at[0] + 0.01, at[1], at[2], sd_m=0.001), 1.5, initial=False, at=at)
    assert decision.accepted
    pose = core.pose()
    assert pose is not None and pose.x_m == pytest.approx(2.0 + 0.4 * 0.5 + 0.01, abs=2e-3)
    # The history moved with it: the same scan time now reads the corrected pose.
    assert core.body_at(1.25)[0] == pytest.approx(at[0] + pose.x_m - (2.0 + 0.4 * 0.5), abs=1e-6)


def test_timing_cov_grows_with_speed_and_turn_rate() -> None:
    core = Estimator(CONFIG)
    core.apply_fix(_fix(2.0, 1.0, 0.0), 1.0, initial=True)
    _driving(core, v_m_s=0.0)
    still = core.timing_cov(0.0188)
    _driving(core, v_m_s=0.4, t0_s=2.0)
    moving = core.timing_cov(0.0188)
    assert still[0, 0] == 0.0
    # 0.4 m/s over sqrt((50^2 + 18.8^2) / 12) ms: about 6 mm.
    assert math.sqrt(moving[0, 0]) == pytest.approx(0.4 * math.sqrt((0.05**2 + 0.0188**2) / 12), rel=1e-6)


def test_known_along_stops_at_the_first_unseen_cell_of_the_corridor() -> None:
    core = Estimator(CONFIG)
    fusion = core.fusion
    res = core.grid.resolution_m
    cols = fusion.range_m.shape[1]
    cx = core.grid.origin_x_m + (np.arange(cols) + 0.5) * res
    band = (1.5, 4.44)
    route = [(1.0, 1.9), (5.0, 1.9)]
    # Nothing seen yet: the corridor (0.4 m) reaches the band (x = 1.5) 0.1 m along.
    assert core.known_along_m(route, 0.4, 2.0, band) == pytest.approx(0.1, abs=res)
    fusion.range_m[:, :] = 1.0  # all seen from 1 m
    assert core.known_along_m(route, 0.4, 2.0, band) == pytest.approx(4.0)
    # One cell 0.3 m beside the line at x = 3.0 seen only from 3 m: inside the 0.4 m corridor.
    r, c = core.grid.cell_of(3.0, 2.2)
    fusion.range_m[r, c] = 3.0
    reach_m = 0.4 * math.sqrt(1 - 0.75**2)  # where the corridor first touches that cell
    assert core.known_along_m(route, 0.4, 2.0, band) == pytest.approx(3.0 - 1.0 - reach_m, abs=0.06)
    # Outside the band nothing needs to be known.
    fusion.range_m[:, cx < 1.5] = np.inf
    assert core.known_along_m([(0.5, 1.9), (1.4, 1.9)], 0.4, 2.0, band) == pytest.approx(0.9)
