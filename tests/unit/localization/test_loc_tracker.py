"""Pose tracking: odometry + AHRS yaw + LIDAR fixes against a simulated drive with ground truth."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from marted.bench.cases_localization import Scene, campaign_config
from marted.config import Config
from marted.geometry import wrap_pi
from marted.localization import Fix, PoseTracker
from marted.localization.tracker import initial_state, predict, update_ahrs_yaw, update_fix
from marted.messages import Attitude, WheelOdometry

CONFIG = Config()
CFG = CONFIG.localization
F = CONFIG.rover.lidar_forward_m
TRACK = CONFIG.rover.track_m


def sensor_fix(x: float, y: float, yaw: float, sd_m: float = 0.003, sd_rad: float = 0.001) -> Fix:
    """A fix of the sensor of a body at (x, y, yaw), exact, with the given reported sigma."""
    cov = np.diag([sd_m**2, sd_m**2, sd_rad**2])
    return Fix(True, x + F * math.cos(yaw), y + F * math.sin(yaw), yaw, cov, (), "")


class Drive:
    """Ground-truth skid-steer drive: the wheels over-report travel and turn (slip, skid)."""

    def __init__(self, x: float, y: float, yaw: float, rng: np.random.Generator) -> None:
        self.x, self.y, self.yaw = x, y, yaw
        self.t = 0.0
        self.left = self.right = 0.0
        self.rng = rng
        self.slip = 0.03  # wheels turn 3 % more than the body moves
        self.skid = 1.25  # the wheel differential over-states the turn by 25 %

    def step(self, v: float, w: float, dt: float) -> WheelOdometry:
        # Exact arc of the body.
        mid = self.yaw + 0.5 * w * dt
        self.x += v * dt * math.cos(mid)
        self.y += v * dt * math.sin(mid)
        self.yaw = wrap_pi(self.yaw + w * dt)
        self.t += dt
        ds = v * dt * (1 + self.slip) * (1 + 0.01 * self.rng.standard_normal())
        dd = w * dt * self.skid * TRACK / 2
        self.left += ds - dd
        self.right += ds + dd
        return WheelOdometry(self.t, self.left, self.right, 0.0, 0.0)


def pose_error(tr: PoseTracker, d: Drive) -> tuple[float, float]:
    p = tr.pose()
    assert p is not None
    return math.hypot(p.x_m - d.x, p.y_m - d.y), abs(wrap_pi(p.yaw_rad - d.yaw))


def test_closed_loop_with_real_fixes_from_simulated_scans() -> None:
    """A 60 s drive through the arena: fixes every 0.5 s from the localizer (yaw hint from the
    tracker), odometry at 20 Hz, AHRS yaw with a drifting offset at 20 Hz."""
    config = campaign_config()
    scene = Scene(config)
    rng = np.random.default_rng(44)
    d = Drive(1.0, 1.0, 0.0, rng)
    tr = PoseTracker(config.rover, config.localization)
    angles, ranges = scene.scan(np.array([d.x, d.y, d.yaw]), rng)
    first = scene.localizer.fix(angles, ranges, initial=True)
    assert tr.on_fix(first, 0.0).accepted
    tr.on_odometry(WheelOdometry(0.0, 0.0, 0.0, 0.0, 0.0))
    offset = math.radians(2.0)
    rejected = 0
    pos_err, yaw_err = [], []
    for k in range(1, 1201):
        t = k * 0.05
        # A figure of gentle arcs that keeps the rover's footprint inside the arena.
        v, w = 0.3, 0.35 * math.sin(2 * math.pi * t / 20.0)
        if d.x > 6.0 or d.x < 1.5 or d.y > 2.4 or d.y < 1.4:
            w = 0.6
        tr.on_odometry(d.step(v, w, 0.05))
        offset += math.radians(0.01) * math.sqrt(0.05) * rng.standard_normal()
        ahrs = d.yaw + offset + math.radians(0.2) * rng.standard_normal()
        tr.on_attitude(Attitude(t, 0.0, 0.0, wrap_pi(ahrs)))
        if k % 10 == 0:
            hint = tr.yaw_hint_rad()
            angles, ranges = scene.scan(np.array([d.x, d.y, d.yaw]), rng)
            decision = tr.on_fix(scene.localizer.fix(angles, ranges, yaw_hint_rad=hint), t)
            rejected += not decision.accepted
            e_pos, e_yaw = pose_error(tr, d)
            pos_err.append(e_pos)
            yaw_err.append(e_yaw)
    assert rejected == 0
    assert max(pos_err) < 0.01
    assert math.degrees(max(yaw_err)) < 0.2
    assert tr.state is not None
    # The AHRS offset against the arena became observable through the fixes.
    assert abs(math.degrees(wrap_pi(float(tr.state.mean[3]) - offset))) < 0.3


def test_dead_reckoning_error_stays_inside_the_growing_covariance() -> None:
    rng = np.random.default_rng(3)
    inside = 0
    runs = 40
    sd_end = []
    for _ in range(runs):
        d = Drive(1.0, 1.9, 0.0, rng)
        d.slip = 0.03 * rng.standard_normal()  # slip differs from run to run
        tr = PoseTracker(CONFIG.rover, CONFIG.localization)
        tr.on_fix(sensor_fix(d.x, d.y, d.yaw), 0.0)
        tr.on_odometry(WheelOdometry(0.0, 0.0, 0.0, 0.0, 0.0))
        for k in range(1, 201):  # 10 s at 0.3 m/s, no fixes; AHRS yaw keeps the heading
            tr.on_odometry(d.step(0.3, 0.1, 0.05))
            tr.on_attitude(Attitude(k * 0.05, 0.0, 0.0, d.yaw + math.radians(0.3) * rng.standard_normal()))
        p = tr.pose()
        assert p is not None
        e = np.array([p.x_m - d.x, p.y_m - d.y])
        P = p.cov[:2, :2]
        inside += float(e @ np.linalg.solve(P, e)) <= 9.21  # 99 % for 2 dof
        sd_end.append(math.sqrt(np.trace(P)))
    assert inside >= 0.9 * runs
    # 3 m of travel: along-track sigma 5 % of 3 m, about 0.15 m; clearly grown from 3 mm.
    assert 0.05 < float(np.median(sd_end)) < 0.3


def test_a_wrong_candidate_fix_is_gated_and_consistent_jumps_reset() -> None:
    st = initial_state(sensor_fix(2.0, 1.5, 0.3), 0.0, CFG, F)
    st = predict(st, 0.0, 0.0, 0.5, CFG)
    # The 180 deg twin of the true pose.
    twin = sensor_fix(7.38 - 2.0, 3.78 - 1.5, 0.3 + math.pi)
    st2, dec = update_fix(st, twin, CFG, F)
    assert not dec.accepted and not dec.reset
    assert dec.reason.startswith("gated: Mahalanobis^2 ")
    assert np.array_equal(st2.mean, st.mean)
    # The rover was moved 0.5 m: the same jump three fixes in a row re-initializes.
    moved = sensor_fix(2.5, 1.5, 0.3)
    decisions = []
    for _ in range(3):
        st2, dec = update_fix(st2, moved, CFG, F)
        decisions.append(dec)
    assert [d.accepted for d in decisions] == [False, False, True]
    assert decisions[-1].reset and decisions[-1].reason == "reset after 3 consistent rejected fixes"
    assert st2.mean[0] == pytest.approx(2.5, abs=1e-9)


def test_inconsistent_rejections_do_not_reset() -> None:
    st = initial_state(sensor_fix(2.0, 1.5, 0.3), 0.0, CFG, F)
    for k in range(6):
        far = sensor_fix(2.0 + (0.5 if k % 2 else -0.5), 1.5, 0.3)
        st, dec = update_fix(st, far, CFG, F)
        assert not dec.accepted
    assert st.mean[0] == pytest.approx(2.0, abs=1e-6)


def test_accepted_fix_shrinks_the_covariance_toward_the_fix() -> None:
    st = initial_state(sensor_fix(2.0, 1.5, 0.3, sd_m=0.05), 0.0, CFG, F)
    st2, dec = update_fix(st, sensor_fix(2.02, 1.5, 0.3, sd_m=0.005), CFG, F)
    assert dec.accepted and dec.mahalanobis2 < 1.0
    assert st2.cov[0, 0] < 0.005**2 * 1.01
    assert st2.mean[0] == pytest.approx(2.0 + 0.02 * 0.05**2 / (0.05**2 + 0.005**2), abs=2e-4)


def test_ahrs_yaw_update_wraps_and_ignores_nan() -> None:
    st = initial_state(sensor_fix(2.0, 1.5, math.pi - 0.01), 0.0, CFG, F, ahrs_yaw_rad=math.pi - 0.01)
    st2 = update_ahrs_yaw(st, -math.pi + 0.01, CFG)  # 0.02 rad across the wrap, not 2 pi
    assert abs(wrap_pi(float(st2.mean[2]) - math.pi)) < 0.02
    assert update_ahrs_yaw(st, math.nan, CFG) is st


def test_bad_inputs_are_ignored_not_raised() -> None:
    tr = PoseTracker(CONFIG.rover, CONFIG.localization)
    assert tr.pose() is None and tr.yaw_hint_rad() is None
    dec = tr.on_fix(Fix.failed("no valid returns"), 0.0)
    assert not dec.accepted and dec.reason == "no fix: no valid returns"
    assert tr.on_fix(sensor_fix(2.0, 1.5, 0.0), 0.0).accepted
    assert tr.on_odometry(WheelOdometry(0.0, 0.0, 0.0, 0.0, 0.0))
    assert not tr.on_odometry(WheelOdometry(0.1, math.nan, 0.0, 0.0, 0.0))
    assert tr.on_odometry(WheelOdometry(0.2, 0.1, 0.1, 0.0, 0.0))
    assert not tr.on_odometry(WheelOdometry(0.1, 0.2, 0.2, 0.0, 0.0))  # time went backwards
    assert not tr.on_attitude(Attitude(0.2, 0.0, 0.0, math.inf))
    # A wheel counter that resets (or a corrupt frame): more travel than possible in 0.1 s.
    assert not tr.on_odometry(WheelOdometry(0.3, -50.0, -50.0, 0.0, 0.0))
    assert tr.ignored_inputs == 4
    p = tr.pose()
    assert p is not None and p.x_m == pytest.approx(2.1, abs=1e-9)
    dec = tr.on_fix(replace(Fix.failed("ambiguous"), reason="ambiguous: 2 viable candidates"), 0.3)
    assert not dec.accepted
    with pytest.raises(ValueError, match="cannot start tracking from a failed fix: x"):
        initial_state(Fix.failed("x"), 0.0, CFG, F)


def test_ahrs_offset_starts_from_the_latest_ahrs_yaw() -> None:
    tr = PoseTracker(CONFIG.rover, CONFIG.localization)
    assert tr.on_attitude(Attitude(0.0, 0.0, 0.0, 0.3 + math.radians(4.0)))  # before the first fix
    tr.on_fix(sensor_fix(2.0, 1.5, 0.3), 0.0)
    assert tr.state is not None
    assert math.degrees(float(tr.state.mean[3])) == pytest.approx(4.0, abs=1e-9)


def test_sensor_prior_is_the_tracked_sensor_pose_with_its_sigma() -> None:
    tr = PoseTracker(Config().rover, Config().localization)
    assert tr.sensor_prior() is None
    tr.on_fix(sensor_fix(2.0, 1.5, 0.3), 0.0)
    # Right after a fix the prior's sigma is the floor (ten fix floors), not the fix's 3 mm.
    first = tr.sensor_prior()
    assert first is not None and first.sigma_m == pytest.approx(0.03)
    for k in range(11):  # 2 m straight ahead at 0.2 m/s
        tr.on_odometry(WheelOdometry(k * 1.0, k * 0.2, k * 0.2, 0.2, 0.2))
    prior = tr.sensor_prior()
    pose = tr.pose()
    assert prior is not None and pose is not None
    assert prior.x_m == pytest.approx(pose.x_m + F * math.cos(pose.yaw_rad))
    assert prior.y_m == pytest.approx(pose.y_m + F * math.sin(pose.yaw_rad))
    assert prior.yaw_rad == pytest.approx(pose.yaw_rad)
    # Dead reckoning over 2 m: centimetres of position sigma, the larger principal one.
    assert prior.sigma_m == pytest.approx(math.sqrt(np.linalg.eigvalsh(pose.cov[:2, :2]).max()), rel=0.2)
    assert 0.03 < prior.sigma_m < 0.3


def test_a_delayed_fix_is_taken_against_the_pose_at_its_scan_time() -> None:
    """A fix from a scan taken on the move measures where the body WAS: its innovation is against
    the tracked pose at that time, and the same correction moves the pose now."""
    st = initial_state(sensor_fix(2.0, 1.5, 0.0, sd_m=0.02), 0.0, CFG, F)
    # The track believes the body was at x = 2.00 at the scan and is at 2.10 now (driven on);
    # the scan says it was at 2.01.
    now = replace(st, mean=np.array([2.10, 1.5, 0.0, 0.0]))
    late, dec = update_fix(now, sensor_fix(2.01, 1.5, 0.0, sd_m=0.003), CFG, F, at=(2.0, 1.5, 0.0))
    assert dec.accepted
    gain = 0.02**2 / (0.02**2 + 0.003**2)
    assert late.mean[0] == pytest.approx(2.10 + 0.01 * gain, abs=2e-4)
    # Taken against the pose now instead, the same fix would pull the body 9 cm back and be gated.
    wrong, dec_now = update_fix(now, sensor_fix(2.01, 1.5, 0.0, sd_m=0.003), CFG, F)
    assert not dec_now.accepted or wrong.mean[0] < 2.03
