"""The simulated UTM-30LX-EW against analytic geometry: walls, floor, gaps, boxes, codes, dust."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.messages import RangeCode
from marted.sim.lidar_model import (
    N_STEPS,
    beam_dirs,
    scan_points,
    sensor_pose,
    simulate_scan,
    simulate_sweep,
    step_angles_rad,
    true_ranges,
)
from marted.sim.world import Rock, World

CONFIG = Config()
L, W = 7.38, 3.78
H_M = CONFIG.rover.lidar_height_m  # 0.35
FWD_M = CONFIG.rover.lidar_forward_m
SIGMA_M = CONFIG.sim.lidar.range_noise_m


def _rect_ranges(px: float, py: float, yaw: float) -> np.ndarray:
    """Distance from (px, py) to the inner wall faces along every level beam (closed form)."""
    phi = yaw + step_angles_rad()
    c, s = np.cos(phi), np.sin(phi)
    with np.errstate(divide="ignore"):
        cand = np.stack([(L - px) / c, (0.0 - px) / c, (W - py) / s, (0.0 - py) / s])
    cand[~(cand > 0)] = np.inf
    return np.asarray(cand.min(axis=0))


def test_step_geometry_matches_the_sensor() -> None:
    a = step_angles_rad()
    assert a.shape == (N_STEPS,) == (1081,)
    assert a[540] == 0.0
    assert a[0] == pytest.approx(-math.radians(135.0)) and a[1080] == pytest.approx(math.radians(135.0))
    assert a[541] - a[540] == pytest.approx(math.radians(0.25))
    d = beam_dirs(np.eye(3))
    assert np.allclose(d[1080 - 180], [0.0, 1.0, 0.0], atol=1e-12)  # step 900 points left (+y)


def test_sensor_pose_composes_body_mount_gimbal() -> None:
    R, p = sensor_pose(1.0, 2.0, 0.05, 0.0, 0.0, math.pi / 2, 0.0, 0.0, CONFIG.rover)
    assert np.allclose(p, [1.0, 2.0 + FWD_M, 0.05 + H_M])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # Positive gimbal pitch tilts the front beam down; positive gimbal roll lifts the left beam.
    R, _ = sensor_pose(0, 0, 0, 0, 0, 0, 0.0, math.radians(10), CONFIG.rover)
    assert (R @ [1, 0, 0])[2] == pytest.approx(-math.sin(math.radians(10)))
    R, _ = sensor_pose(0, 0, 0, 0, 0, 0, math.radians(10), 0.0, CONFIG.rover)
    assert (R @ [0, 1, 0])[2] == pytest.approx(math.sin(math.radians(10)))
    # Body pitch moves the mount point: nose down lowers a forward mount.
    _, p = sensor_pose(0, 0, 0, 0, math.radians(10), 0, 0, 0, CONFIG.rover)
    assert p[2] == pytest.approx(H_M * math.cos(math.radians(10)) - FWD_M * math.sin(math.radians(10)))
    with pytest.raises(ValueError, match="finite pose"):
        sensor_pose(float("nan"), 0, 0, 0, 0, 0, 0, 0, CONFIG.rover)


@pytest.mark.parametrize(("x_m", "y_m", "yaw_deg"), [(1.0, 1.9, 0.0), (3.2, 0.9, 17.0), (5.5, 2.7, -123.0)])
def test_level_scan_sees_the_walls_at_the_analytic_distance(x_m: float, y_m: float, yaw_deg: float) -> None:
    yaw = math.radians(yaw_deg)
    R, p = sensor_pose(x_m, y_m, 0.0, 0.0, 0.0, yaw, 0.0, 0.0, CONFIG.rover)
    expected = _rect_ranges(p[0], p[1], yaw)
    world = World.flat(CONFIG)
    assert np.allclose(true_ranges(world, R, p, CONFIG.sim.lidar), expected, rtol=0, atol=1e-9)
    rng = np.random.default_rng(11)
    residuals = []
    for _ in range(20):
        ranges, codes = simulate_scan(world, R, p, rng, CONFIG.sim.lidar)
        assert np.all(codes == RangeCode.VALID)
        residuals.append(ranges - expected)
    res = np.concatenate(residuals)
    n = res.size
    assert abs(res.mean()) < 4 * SIGMA_M / math.sqrt(n)
    assert res.std() == pytest.approx(SIGMA_M, rel=0.05)
    # Gaussian tails: about 0.27 % beyond 3 sigma.
    assert np.mean(np.abs(res) > 3 * SIGMA_M) < 0.006


def test_level_scan_on_generated_terrain_sees_walls_only() -> None:
    world = World.generate(CONFIG, 7)
    assert world.terrain_max_m < H_M  # no rock reaches the beam
    R, p = sensor_pose(1.0, 1.9, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0, CONFIG.rover)
    ranges, _ = simulate_scan(world, R, p, np.random.default_rng(1), CONFIG.sim.lidar)
    pts = scan_points(ranges, R, p)
    assert len(pts) == N_STEPS
    on_wall = np.minimum.reduce([np.abs(pts[:, 0]), np.abs(pts[:, 0] - L), np.abs(pts[:, 1]),
                                 np.abs(pts[:, 1] - W)])
    assert np.all(on_wall < 6 * SIGMA_M)
    assert np.allclose(pts[:, 2], H_M)


@pytest.mark.parametrize("pitch_deg", [4.0, 10.0, 25.0])
def test_beam_pitched_down_hits_flat_ground_at_h_over_tan(pitch_deg: float) -> None:
    pitch = math.radians(pitch_deg)
    R, p = sensor_pose(1.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, pitch, CONFIG.rover)
    world = World.flat(CONFIG)
    t = true_ranges(world, R, p, CONFIG.sim.lidar)
    hit = p + beam_dirs(R)[540] * t[540]
    assert hit[0] - p[0] == pytest.approx(H_M / math.tan(pitch), abs=1e-9)
    assert hit[2] == pytest.approx(0.0, abs=1e-9)
    # Every beam whose floor point lies inside the arena lands there (the rest meet a wall first).
    d = beam_dirs(R)
    down = d[:, 2] < 0
    t_floor = np.where(down, -p[2] / np.where(down, d[:, 2], -1.0), np.inf)
    g = p + d * np.where(np.isfinite(t_floor), t_floor, 0.0)[:, None]
    on_floor = down & (g[:, 0] > 0.01) & (g[:, 0] < L - 0.01) & (g[:, 1] > 0.01) & (g[:, 1] < W - 0.01)
    assert on_floor.sum() > 100
    assert np.allclose(t[on_floor], t_floor[on_floor], atol=1e-9)
    assert np.all(t[~on_floor] <= np.where(down, t_floor, np.inf)[~on_floor] + 1e-9)
    # Noisy ranges around h/sin(pitch) within the noise model.
    rng = np.random.default_rng(5)
    r = np.array([simulate_scan(world, R, p, rng, CONFIG.sim.lidar, 540, 540)[0][0] for _ in range(400)])
    assert r.mean() == pytest.approx(H_M / math.sin(pitch), abs=4 * SIGMA_M / math.sqrt(400))
    assert r.std() == pytest.approx(SIGMA_M, rel=0.15)


def test_beam_pitched_up_passes_over_a_wall() -> None:
    world = World.flat(CONFIG)
    body_x = L - 1.0 - FWD_M  # sensor 1.0 m from the far wall, facing it
    crit = math.degrees(math.atan((0.46 - H_M) / 1.0))  # about 6.3 deg
    R, p = sensor_pose(body_x, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, -math.radians(crit - 0.8), CONFIG.rover)
    r, codes = simulate_scan(world, R, p, np.random.default_rng(2), CONFIG.sim.lidar, 540, 540)
    assert codes[0] == RangeCode.VALID
    assert r[0] == pytest.approx(1.0 / math.cos(math.radians(crit - 0.8)), abs=5 * SIGMA_M)
    R, p = sensor_pose(body_x, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, -math.radians(crit + 0.8), CONFIG.rover)
    r, codes = simulate_scan(world, R, p, np.random.default_rng(2), CONFIG.sim.lidar, 530, 550)
    assert np.all(codes == RangeCode.NO_OBJECT) and np.all(np.isnan(r))


def test_beam_over_the_start_wall_hits_the_bin() -> None:
    world = World.flat(CONFIG)
    # Sensor 0.6 m in front of the start wall, facing it, beam 15 deg up: clears the wall top
    # (0.35 + 0.6 tan 15 = 0.51 m) and meets the bin face at x = -0.05 below its 0.6 m top.
    R, p = sensor_pose(0.6 + FWD_M, 1.9, 0.0, 0.0, 0.0, math.pi, 0.0, -math.radians(15), CONFIG.rover)
    t = true_ranges(world, R, p, CONFIG.sim.lidar, 540, 540)
    assert t[0] == pytest.approx(0.65 / math.cos(math.radians(15)), abs=1e-9)


def test_entrance_gap_lets_beams_through() -> None:
    cfg = CONFIG.with_updates(sim={"entrance_gap": ("far", 1.5, 1.0)})
    world = World.flat(cfg)
    R, p = sensor_pose(4.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cfg.rover)
    t = true_ranges(world, R, p, cfg.sim.lidar)
    expected = _rect_ranges(p[0], p[1], 0.0)
    hit_y = p[1] + np.sin(step_angles_rad()) * expected
    hit_far = np.isclose(p[0] + np.cos(step_angles_rad()) * expected, L)
    through = hit_far & (hit_y > 1.55) & (hit_y < 2.45)
    solid = ~(hit_far & (hit_y > 1.45) & (hit_y < 2.55))
    assert through.sum() > 20
    assert np.all(np.isinf(t[through]))
    assert np.allclose(t[solid], expected[solid], atol=1e-9)
    _, codes = simulate_scan(world, R, p, np.random.default_rng(0), cfg.sim.lidar)
    assert np.all(codes[through] == RangeCode.NO_OBJECT)


def test_unmapped_box_is_seen() -> None:
    cfg = CONFIG.with_updates(sim={"unmapped_boxes": [
        {"x_min_m": 3.0, "x_max_m": 3.2, "y_min_m": 1.8, "y_max_m": 2.0, "height_m": 1.0}]})
    R, p = sensor_pose(1.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cfg.rover)
    with_box = true_ranges(World.flat(cfg), R, p, cfg.sim.lidar)
    without = true_ranges(World.flat(CONFIG), R, p, cfg.sim.lidar)
    assert with_box[540] == pytest.approx(3.0 - p[0], abs=1e-9)
    assert without[540] == pytest.approx(L - p[0], abs=1e-9)
    changed = np.nonzero(np.abs(with_box - without) > 1e-9)[0]
    # The box (0.2 m wide at 1.6 m) covers about 2 * atan(0.1 / 1.6) = 7.2 deg = 28 steps.
    assert 26 <= changed.size <= 32 and changed.min() < 540 < changed.max()


def test_too_near_and_no_object_codes() -> None:
    world = World.flat(CONFIG)
    lidar = CONFIG.sim.lidar
    # Sensor 5 cm from the far wall: the front beams are too near.
    R, p = sensor_pose(L - 0.05 - FWD_M, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, CONFIG.rover)
    r, codes = simulate_scan(world, R, p, np.random.default_rng(3), lidar)
    assert np.all(codes[500:581] == RangeCode.TOO_NEAR) and np.all(np.isnan(r[500:581]))
    assert np.all(codes[0:100] == RangeCode.VALID)
    # Tilted 30 deg up in the middle of the arena: the forward half sees nothing.
    R, p = sensor_pose(3.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, -math.radians(30), CONFIG.rover)
    r, codes = simulate_scan(world, R, p, np.random.default_rng(3), lidar)
    assert np.all(codes[360:721] == RangeCode.NO_OBJECT) and np.all(np.isnan(r[360:721]))
    assert r.dtype == np.float64 and codes.dtype == np.uint8 and r.shape == codes.shape == (N_STEPS,)
    # Beyond max range: a short limit turns far walls into NO_OBJECT.
    short = CONFIG.with_updates(sim={"lidar": {"max_range_m": 2.0}}).sim.lidar
    R, p = sensor_pose(1.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, CONFIG.rover)
    r, codes = simulate_scan(world, R, p, np.random.default_rng(3), short)
    assert codes[540] == RangeCode.NO_OBJECT and codes[900] == RangeCode.VALID  # left wall 1.9 m away


def test_dust_rate_and_spurious_returns() -> None:
    cfg = CONFIG.with_updates(sim={"lidar": {"dust_dropout": 0.2, "dust_spurious_fraction": 0.5}})
    lidar = cfg.sim.lidar
    world = World.flat(cfg)
    R, p = sensor_pose(3.0, 1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cfg.rover)
    expected = true_ranges(world, R, p, lidar)
    assert np.all(expected > 1.5)  # every spurious return is then clearly short
    rng = np.random.default_rng(9)
    codes_all, short_all = [], []
    for _ in range(30):
        r, codes = simulate_scan(world, R, p, rng, lidar)
        codes_all.append(codes)
        valid = codes == RangeCode.VALID
        short = valid & (r < expected - 6 * SIGMA_M)
        assert np.all((r[short] >= lidar.min_range_m) & (r[short] <= lidar.dust_spurious_max_m))
        short_all.append(short)
        assert np.array_equal(np.isnan(r), ~valid)
    n = 30 * N_STEPS
    err_rate = np.mean(np.concatenate(codes_all) == RangeCode.MEASUREMENT_ERROR)
    short_rate = np.mean(np.concatenate(short_all))
    tol = 4 * math.sqrt(0.1 * 0.9 / n)
    assert err_rate == pytest.approx(0.1, abs=tol)
    assert short_rate == pytest.approx(0.1, abs=tol)


def test_steps_subset_and_bad_input() -> None:
    world = World.generate(CONFIG, 4)
    R, p = sensor_pose(2.0, 1.5, 0.0, 0.0, 0.0, 0.4, 0.0, math.radians(12), CONFIG.rover)
    full = true_ranges(world, R, p, CONFIG.sim.lidar)
    part = true_ranges(world, R, p, CONFIG.sim.lidar, 100, 299)
    assert np.array_equal(part, full[100:300])
    r, _ = simulate_scan(world, R, p, np.random.default_rng(0), CONFIG.sim.lidar, 100, 299)
    pts = scan_points(r, R, p, first_step=100)
    assert np.allclose(pts, (p + beam_dirs(R, 100, 299) * r[:, None])[np.isfinite(r)])
    with pytest.raises(ValueError, match="0 <= first_step <= last_step <= 1080"):
        simulate_scan(world, R, p, np.random.default_rng(0), CONFIG.sim.lidar, 10, 1081)
    with pytest.raises(ValueError, match="non-finite"):
        simulate_scan(world, np.full((3, 3), np.nan), p, np.random.default_rng(0), CONFIG.sim.lidar)
    with pytest.raises(ValueError, match="shape"):
        scan_points(r, R, np.zeros(2))
    with pytest.raises(ValueError, match="must be finite"):
        world.scene.cast(np.array([1.0, 1.0, np.nan]), np.array([[1.0, 0.0, 0.0]]), 30.0)
    with pytest.raises(ValueError, match="unit vectors"):
        world.scene.cast(np.array([1.0, 1.0, 0.3]), np.array([[2.0, 0.0, 0.0]]), 30.0)


def _brute_first_hit(world: World, o: np.ndarray, d: np.ndarray, t_max: float, step: float) -> float:
    t = np.arange(0.0, t_max, step)
    pts = o + d * t[:, None]
    below = pts[:, 2] <= world.height_at(pts[:, 0], pts[:, 1])
    k = int(np.argmax(below)) if below.any() else -1
    return math.inf if k < 0 else float(t[k])


def test_floor_intersection_is_exact_on_rough_terrain() -> None:
    """Against an independent dense march: the hit lies on the surface and nothing is skipped."""
    world = World.generate(CONFIG, 21)
    rock = world.rocks[0]
    rng = np.random.default_rng(0)
    checked = 0
    for k in range(60):
        if k % 3 == 0:  # aim at a rock: steep surfaces
            o = np.array([rock.x_m - 1.2, rock.y_m + rng.uniform(-0.3, 0.3), 0.35])
            target = np.array([rock.x_m, rock.y_m + rng.uniform(-0.05, 0.05), rng.uniform(0.0, 0.1)])
        else:
            o = np.array([rng.uniform(0.5, 6.8), rng.uniform(0.5, 3.3), rng.uniform(0.2, 0.6)])
            ang = rng.uniform(0, 2 * np.pi)
            target = o + np.array([math.cos(ang), math.sin(ang), -rng.uniform(0.05, 0.6)])
        d = (target - o) / np.linalg.norm(target - o)
        t = float(world.scene.cast(o, d[None, :], 30.0)[0])
        hit = o + d * t
        floor_hit = (math.isfinite(t) and world.arena.inside(hit[0], hit[1])
                     and abs(hit[2] - world.height_at(hit[0], hit[1])) < 1e-7)
        brute = _brute_first_hit(world, o, d, min(t + 0.05, 10.0), 0.0005)
        if floor_hit:
            # The dense march finds the crossing at most one step after the exact one, never before.
            assert t - 1e-7 <= brute <= t + 0.0005 + 1e-7
            checked += 1
        else:
            # A wall or box came first: the floor is not crossed before it.
            assert brute >= t - 1e-7
    assert checked > 40


def test_sweep_matches_single_scans_and_is_deterministic() -> None:
    world = World.generate(CONFIG, 7).with_obstacles(rocks=[Rock(2.9, 1.9, 0.12, 0.085)])
    pitches = list(np.radians(np.linspace(-5.0, 25.0, 12)))
    a = simulate_sweep(world, 1.0, 1.9, 0.0, pitches, np.random.default_rng(4), CONFIG)
    b = simulate_sweep(world, 1.0, 1.9, 0.0, pitches, np.random.default_rng(4), CONFIG)
    assert len(a) == 12
    z0 = world.height_at(1.0, 1.9)
    for (R, p, r, c), (_, _, r2, c2), g in zip(a, b, pitches, strict=True):
        assert np.array_equal(r, r2, equal_nan=True) and np.array_equal(c, c2)
        Re, pe = sensor_pose(1.0, 1.9, z0, 0.0, 0.0, 0.0, 0.0, g, CONFIG.rover)
        assert np.allclose(R, Re) and np.allclose(p, pe)
        assert np.allclose(true_ranges(world, R, p, CONFIG.sim.lidar)[np.isfinite(r)], r[np.isfinite(r)],
                           atol=6 * SIGMA_M)
    # The 85 mm rock 1.5 m ahead of the sensor shows as points well above the floor around it.
    pts = np.concatenate([scan_points(r, R, p) for R, p, r, _ in a])
    near = np.hypot(pts[:, 0] - 2.9, pts[:, 1] - 1.9) < 0.06
    assert near.sum() >= 3
    above = pts[near, 2] - world.height_at(pts[near, 0], pts[near, 1])
    assert np.all(np.abs(above) < 6 * SIGMA_M)  # the points lie on the (rock) surface
    bare = World.generate(CONFIG, 7)
    assert float(np.max(pts[near, 2] - bare.height_at(pts[near, 0], pts[near, 1]))) > 0.05
