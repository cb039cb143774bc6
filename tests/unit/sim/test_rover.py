"""Rover body: skid-steer kinematics against closed forms, attitude on slopes, slip, collisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.sim.rover import RoverBody, rotation_zyx
from marted.sim.world import Crater, Rock, World

DT = 0.004


class Plane:
    """z = a (x - x0) + b (y - y0): the analytic ground of a rover with known attitude."""

    def __init__(self, roll_rad: float, pitch_rad: float, x0: float = 3.0, y0: float = 2.0) -> None:
        n = rotation_zyx(roll_rad, pitch_rad, 0.0)[:, 2]
        self.a, self.b = -n[0] / n[2], -n[1] / n[2]
        self.x0, self.y0 = x0, y0

    def height_at(self, x_m, y_m):  # type: ignore[no-untyped-def]
        return self.a * (np.asarray(x_m) - self.x0) + self.b * (np.asarray(y_m) - self.y0)


def fast_config(**rover: float) -> Config:
    return Config().with_updates(rover={"max_accel_m_s2": 1000.0, **rover})


def drive(body: RoverBody, seconds: float, left: float, right: float) -> list:  # type: ignore[type-arg]
    events = []
    n = round(seconds / DT)
    t0 = body.state.t_s
    for k in range(n):
        events += body.step(DT, left, right, t_end_s=t0 + (k + 1) * DT)
    return events


def test_straight_line_with_acceleration_ramp_matches_closed_form() -> None:
    cfg = Config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 1.0, 1.5, 0.0, 0.0, np.random.default_rng(1))
    drive(body, 3.0, 0.4, 0.4)
    a, v, T = cfg.rover.max_accel_m_s2, 0.4, 3.0
    expected = v * v / (2 * a) + v * (T - v / a)  # ramp then cruise
    s = body.state
    assert s.x_m - 1.0 == pytest.approx(expected, abs=1e-9)
    assert s.y_m == pytest.approx(1.5, abs=1e-12)
    assert s.yaw_rad == pytest.approx(0.0, abs=1e-12)
    assert s.left_m == pytest.approx(expected, abs=1e-9) and s.right_m == pytest.approx(expected, abs=1e-9)
    assert s.v_m_s == pytest.approx(0.4)


def test_linear_acceleration_during_the_ramp_and_after() -> None:
    cfg = Config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 1.0, 1.5, 0.4, 0.0, np.random.default_rng(1),
                     accel_filter_s=0.04)
    drive(body, 0.3, 0.4, 0.4)  # still ramping (0.5 s to reach 0.4 m/s at 0.8 m/s^2)
    a = cfg.rover.max_accel_m_s2
    assert body.lin_accel_arena_m_s2() == pytest.approx([a * math.cos(0.4), a * math.sin(0.4), 0.0], abs=0.01)
    drive(body, 0.6, 0.4, 0.4)  # cruising
    assert np.abs(body.lin_accel_arena_m_s2()).max() < 0.01


def test_speed_command_is_clamped_to_the_rover_limit() -> None:
    cfg = fast_config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 1.0, 1.5, 0.0, 0.0, np.random.default_rng(1))
    drive(body, 1.0, 5.0, 5.0)
    assert body.state.left_m_s == pytest.approx(cfg.rover.max_speed_m_s)


def test_turn_in_place_matches_closed_form() -> None:
    cfg = fast_config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 2.0, 1.5, 0.3, 0.0, np.random.default_rng(1))
    T, v = 2.0, 0.2
    drive(body, T, -v, v)
    omega = 2 * v / cfg.rover.track_m
    # The first step ramps from rest (trapezoid): half a step of turning is lost.
    expected = 0.3 + omega * (T - DT / 2)
    s = body.state
    assert s.x_m == pytest.approx(2.0, abs=1e-12) and s.y_m == pytest.approx(1.5, abs=1e-12)
    assert math.remainder(s.yaw_rad - expected, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert s.omega_rad_s == pytest.approx(omega)


@pytest.mark.parametrize("yaw0", [0.0, 1.0, -2.5])
def test_arc_matches_closed_form(yaw0: float) -> None:
    cfg = fast_config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 3.0, 1.5, yaw0, 0.0, np.random.default_rng(1))
    vl, vr, T = 0.2, 0.3, 5.0
    drive(body, T, vl, vr)
    v, omega = (vl + vr) / 2, (vr - vl) / cfg.rover.track_m
    radius = v / omega  # 1.5 m
    te = T - DT / 2
    # Circle about the centre to the left of the start pose.
    cx, cy = 3.0 - radius * math.sin(yaw0), 1.5 + radius * math.cos(yaw0)
    yaw = yaw0 + omega * te
    s = body.state
    assert s.x_m == pytest.approx(cx + radius * math.sin(yaw), abs=1e-9)
    assert s.y_m == pytest.approx(cy - radius * math.cos(yaw), abs=1e-9)
    assert math.remainder(s.yaw_rad - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def expected_attitude(roll0: float, pitch0: float, yaw: float) -> tuple[float, float]:
    """Roll and pitch of a rover at heading ``yaw`` on the plane whose normal is Ry(p0)Rx(r0) e_z."""
    n = rotation_zyx(roll0, pitch0, 0.0)[:, 2]
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.array([c * n[0] + s * n[1], -s * n[0] + c * n[1], n[2]])  # Rz(yaw)^T n = Ry(p)Rx(r) e_z
    return -math.asin(m[1]), math.atan2(m[0], m[2])


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.0, -math.pi])
def test_attitude_on_a_known_slope(yaw: float) -> None:
    roll0, pitch0 = math.radians(3.0), math.radians(5.0)
    cfg = Config()
    plane = Plane(roll0, pitch0)
    body = RoverBody(cfg.rover, plane, 3.0, 2.0, yaw, 0.0, np.random.default_rng(1))
    roll, pitch = expected_attitude(roll0, pitch0, yaw)
    s = body.state
    assert s.roll_rad == pytest.approx(roll, abs=1e-7)
    assert s.pitch_rad == pytest.approx(pitch, abs=1e-7)
    assert s.z_m == pytest.approx(0.0, abs=1e-9)  # the body origin is on the plane
    # Body z is the plane normal.
    n = rotation_zyx(roll0, pitch0, 0.0)[:, 2]
    assert body.R()[:, 2] == pytest.approx(n, abs=1e-7)


def test_attitude_on_the_world_plane_and_while_driving() -> None:
    cfg = Config()
    roll0, pitch0 = math.radians(3.0), math.radians(5.0)
    world = World.plane(cfg, roll0, pitch0)
    body = RoverBody(cfg.rover, world, 3.0, 1.9, 0.0, 0.0, np.random.default_rng(1))
    assert body.state.roll_rad == pytest.approx(roll0, abs=1e-6)
    assert body.state.pitch_rad == pytest.approx(pitch0, abs=1e-6)
    drive(body, 2.0, 0.1, 0.3)  # turning on the slope changes roll and pitch
    roll, pitch = expected_attitude(roll0, pitch0, body.state.yaw_rad)
    assert body.state.roll_rad == pytest.approx(roll, abs=1e-5)
    assert body.state.pitch_rad == pytest.approx(pitch, abs=1e-5)
    assert body.state.z_m == pytest.approx(float(world.height_at(body.state.x_m, body.state.y_m)), abs=1e-6)


def test_body_rates_integrate_to_the_attitude_on_rough_terrain() -> None:
    cfg = Config()
    world = World.generate(cfg, 5)
    body = RoverBody(cfg.rover, world, 1.2, 1.9, 0.0, 0.0, np.random.default_rng(1))
    R = body.R()
    for k in range(750):
        body.step(DT, 0.35, 0.25 + 0.1 * math.sin(k / 50))
        w = body.body_rates_rad_s() * DT
        a = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        R = R @ (np.eye(3) + (math.sin(a) / a if a else 1.0) * K + ((1 - math.cos(a)) / a**2 if a else 0.5) * K @ K)
    assert np.abs(R - body.R()).max() < 1e-9
    assert abs(body.state.roll_rad) + abs(body.state.pitch_rad) > 1e-3  # the terrain did tilt the body


def test_slip_makes_odometry_over_read_the_travel() -> None:
    cfg = Config()
    body = RoverBody(cfg.rover, Plane(0.0, 0.0), 1.0, 1.5, 0.0, 0.05, np.random.default_rng(3), slip_jitter=0.2)
    sl, sr = body.slip_lr
    assert 0.025 <= sl <= 0.075 and 0.025 <= sr <= 0.075
    path = 0.0
    prev = (body.state.x_m, body.state.y_m)
    for _ in range(1000):
        body.step(DT, 0.3, 0.3)
        path += math.hypot(body.state.x_m - prev[0], body.state.y_m - prev[1])
        prev = (body.state.x_m, body.state.y_m)
    odo = 0.5 * (body.state.left_m + body.state.right_m)
    ratio = path / odo
    # Mean ground/wheel speed ratio is 1 - mean slip (jitter averages out over 1000 steps).
    assert ratio == pytest.approx(1.0 - 0.5 * (sl + sr), abs=2e-3)
    assert odo - path > 0.02


def test_wall_collision_is_reported_and_stops_the_body() -> None:
    cfg = fast_config()
    world = World.flat(cfg)
    L = cfg.arena.length_m
    body = RoverBody(cfg.rover, world, L - 1.0, 1.9, 0.0, 0.0, np.random.default_rng(1))
    events = drive(body, 3.0, 0.3, 0.3)
    walls = [e for e in events if e.kind == "wall"]
    assert len(walls) == 1 and walls[0].detail == "wall:far"
    front = body.state.x_m + cfg.rover.length_m / 2
    assert L - 0.01 < front <= L
    assert body.state.left_m > 0.85  # the wheels kept spinning against the wall (0.45 m of travel to it)
    assert walls[0].x_m == pytest.approx(L, abs=0.01)
    # Backing away is free, and driving back in reports a new contact.
    drive(body, 1.0, -0.3, -0.3)
    assert body.state.x_m + cfg.rover.length_m / 2 < L - 0.25
    assert [e.kind for e in drive(body, 2.0, 0.3, 0.3)] == ["wall"]


def test_tall_rock_under_the_belly_collides_low_rock_does_not() -> None:
    cfg = fast_config()
    rock_x = 3.0
    tall = World.flat(cfg).with_obstacles(rocks=[Rock(rock_x, 1.9, 0.2, 0.15)])
    body = RoverBody(cfg.rover, tall, 1.5, 1.9, 0.0, 0.0, np.random.default_rng(1))
    events = drive(body, 6.0, 0.3, 0.3)
    assert [e.kind for e in events] == ["rock"]
    assert events[0].x_m == rock_x and "150 mm" in events[0].detail
    assert body.state.x_m + cfg.rover.length_m / 2 < rock_x - 0.09  # stopped at the rock's edge
    low = World.flat(cfg).with_obstacles(rocks=[Rock(rock_x, 1.9, 0.2, 0.06)])
    body = RoverBody(cfg.rover, low, 1.5, 1.9, 0.0, 0.0, np.random.default_rng(1))
    assert drive(body, 8.0, 0.3, 0.3) == []
    assert body.state.x_m > rock_x + 0.8  # drove over it



def test_deep_crater_under_a_wheel_is_reported_shallow_is_not() -> None:
    cfg = fast_config()
    y_wheel = 1.9 + cfg.rover.track_m / 2  # the left wheel line
    deep = World.flat(cfg).with_obstacles(craters=[Crater(3.0, y_wheel, 0.475, 0.15)])
    body = RoverBody(cfg.rover, deep, 1.5, 1.9, 0.0, 0.0, np.random.default_rng(1))
    events = drive(body, 8.0, 0.3, 0.3)
    kinds = {(e.kind, e.detail.split(":")[1].split()[0]) for e in events}
    assert kinds == {("crater", "front-left"), ("crater", "rear-left")}
    assert body.state.x_m > 3.0 + 0.24 + cfg.rover.wheelbase_m / 2  # through it: a crater does not stop the body
    shallow = World.flat(cfg).with_obstacles(craters=[Crater(3.0, y_wheel, 0.475, 0.08)])
    body = RoverBody(cfg.rover, shallow, 1.5, 1.9, 0.0, 0.0, np.random.default_rng(1))
    assert drive(body, 8.0, 0.3, 0.3) == []


def test_bad_inputs_are_rejected() -> None:
    cfg = Config()
    with pytest.raises(ValueError, match="start pose must be finite"):
        RoverBody(cfg.rover, Plane(0, 0), math.nan, 1.0, 0.0, 0.0, np.random.default_rng(1))
    with pytest.raises(ValueError, match="slip must be in"):
        RoverBody(cfg.rover, Plane(0, 0), 1.0, 1.0, 0.0, 1.5, np.random.default_rng(1))
    body = RoverBody(cfg.rover, Plane(0, 0), 1.0, 1.0, 0.0, 0.0, np.random.default_rng(1))
    with pytest.raises(ValueError, match="wheel speed targets must be finite"):
        body.step(DT, math.nan, 0.0)
    with pytest.raises(ValueError, match="positive finite time"):
        body.step(-1.0, 0.0, 0.0)
    assert body.state.t_s == 0.0 and body.state.x_m == 1.0  # nothing changed


def test_fast_height_lookup_equals_the_world_heightmap() -> None:
    from marted.sim.rover import _bilinear_point, _grid_of

    world = World.generate(Config(), 3)
    grid = _grid_of(world)
    assert grid is not None
    rng = np.random.default_rng(0)
    x = np.concatenate([[0.0, 7.38, 7.38, 3.0, -0.1], rng.uniform(-0.5, 7.9, 5000)])
    y = np.concatenate([[0.0, 3.78, 0.0, 3.78, 1.0], rng.uniform(-0.5, 4.3, 5000)])
    mine = np.array([_bilinear_point(*grid, a, b) for a, b in zip(x, y, strict=True)])
    assert np.abs(mine - world.height_at(x, y)).max() < 1e-12
    assert math.isnan(_bilinear_point(*grid, math.nan, 1.0))
    assert _grid_of(Plane(0.0, 0.0)) is None  # other terrains go through height_at
