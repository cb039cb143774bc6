"""Echo choice through dust (marted.perception.echo) against the dust model's ground truth.

The classifier's settings were chosen on world seed 100 with dust seeds 0-7; these tests use
other worlds and seeds (held out).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import Config
from marted.messages import LidarScan, RangeCode
from marted.perception.echo import EchoFilter, EchoParams, apparent_reflectance, classify, surface_scan
from marted.sim.dust import DustField
from marted.sim.lidar_model import sensor_pose, simulate_echo_scan
from marted.sim.world import World

STEP = 2 * math.pi / 1440


def scan_of(e: object) -> LidarScan:
    return LidarScan(t_s=0.0, device_t_ms=0, first_step=0, angle_min_rad=-540 * STEP, angle_increment_rad=STEP,
                     ranges_m=e.ranges_m, codes=e.codes, intensities=e.intensities,  # type: ignore[attr-defined]
                     echo_ranges_m=e.echo_ranges_m, echo_intensities=e.echo_intensities)  # type: ignore[attr-defined]


def sweep_scores(world_seed: int, dust_seeds: range, density_per_m: float) -> dict[str, int]:
    """Sweeps from inside a digging plume (and from farther off, after it drifted), scored per echo."""
    c = Config().with_updates(sim={"dust": {"enabled": density_per_m > 0, "density_per_m": max(density_per_m, 1e-3)},
                                   "terrain": {"rocks": 3, "craters": 2}})
    world = World.generate(c, world_seed)
    params = EchoParams.from_config(c.lidar)
    out = {"dust": 0, "dust_rejected": 0, "surface": 0, "surface_kept": 0}
    for seed in dust_seeds:
        rng, aux = np.random.default_rng(seed), np.random.default_rng(seed + 1000)
        field = DustField(c.sim.dust, seed)
        x, y = 5.0 + 0.3 * (seed % 3), 1.5 + 0.2 * (seed % 4)
        t = 0.0
        while t <= 30.0:
            field.note(t, x, y, 0.0, 0.0, density_per_m > 0)
            t += 0.25
        for t_s, (sx, yaw) in ((30.0, (x, 0.0)), (50.0, (x - 1.5, 0.0)), (80.0, (x + 1.0, math.pi))):
            for pitch in np.linspace(-0.05, 0.6, 12):
                R, p = sensor_pose(sx, y, float(world.height_at(sx, y)), 0.0, 0.0, yaw, 0.0, float(pitch), c.rover)
                e = simulate_echo_scan(world, R, p, rng, c.sim.lidar, dust=field if density_per_m > 0 else None,
                                       t_s=t_s, aux_rng=aux)
                choice = classify(e.echo_ranges_m, e.echo_intensities, params)
                present = np.isfinite(e.echo_ranges_m)
                kept = np.zeros_like(present)
                rows = np.flatnonzero(choice.chosen >= 0)
                kept[rows, choice.chosen[rows]] = True
                truth_dust = present & e.echo_is_dust
                out["dust"] += int(truth_dust.sum())
                out["dust_rejected"] += int((truth_dust & ~kept).sum())
                out["surface"] += int((present & ~e.echo_is_dust).sum())
                out["surface_kept"] += int((kept & ~e.echo_is_dust).sum())
    return out


def test_dust_echoes_are_rejected_and_surface_echoes_kept_inside_a_plume() -> None:
    s = sweep_scores(world_seed=7, dust_seeds=range(20, 23), density_per_m=1.5)
    assert s["dust"] > 5000  # the plume is really in the way
    assert s["dust_rejected"] / s["dust"] >= 0.9995
    assert s["surface_kept"] / s["surface"] >= 0.995


def test_without_dust_surface_echoes_are_kept() -> None:
    s = sweep_scores(world_seed=8, dust_seeds=range(30, 32), density_per_m=0.0)
    assert s["dust"] == 0
    assert s["surface_kept"] / s["surface"] >= 0.999


def test_a_later_strong_echo_beats_an_early_weak_one_and_a_lone_weak_echo_is_dust() -> None:
    params = EchoParams()
    n = 40
    r = np.full((n, 3), np.nan)
    i = np.zeros((n, 3))
    # A wall at 3 m, rho cos = 0.5: strong.
    r[:, 0] = 3.0 + 0.001 * np.arange(n)
    i[:, 0] = 4000 * 0.5 / r[:, 0] ** 2
    # Steps 5 and 6: a dust echo at 1.2 m (apparent reflectance 0.01) in front of the wall.
    for k in (5, 6):
        r[k, 1], i[k, 1] = r[k, 0], i[k, 0]
        r[k, 0], i[k, 0] = 1.2, 4000 * 0.01 / 1.2 ** 2
    # Step 20: the wall lost behind a dense cloud; only a weak echo at 0.8 m is left.
    r[20, 0], i[20, 0] = 0.8, 4000 * 0.01 / 0.8 ** 2
    choice = classify(r, i, params)
    assert choice.chosen[5] == 1 and choice.chosen[6] == 1
    assert choice.chosen[20] == -1
    assert np.all(choice.chosen[[0, 4, 7, 19, 21, 39]] == 0)
    assert choice.dust_echoes == 3 and choice.dust_first == 3
    assert apparent_reflectance(r[5:6, 0], i[5:6, 0], params)[0] == pytest.approx(0.01)


def test_weak_grazing_ground_on_a_continuous_run_is_a_surface() -> None:
    params = EchoParams()
    n = 60
    r = np.full((n, 1), np.nan)
    # Regolith at grazing incidence far out: rho cos = 0.3 * 0.08, range rising steadily by 6 cm a step.
    r[:, 0] = 4.0 + 0.06 * np.arange(n) + np.random.default_rng(4).normal(0, 0.01, n)
    i = 4000 * 0.024 / r ** 2
    choice = classify(r, i, params)
    assert np.all(choice.chosen == 0) and choice.dust_echoes == 0
    # The same weak echoes scattered in range (dust): none is a surface.
    r2 = 0.5 + np.random.default_rng(5).uniform(0, 1.5, (n, 1))
    choice2 = classify(r2, 4000 * 0.02 / r2 ** 2, params)
    assert np.all(choice2.chosen == -1) and choice2.dust_echoes == n


def test_surface_scan_replaces_ranges_and_codes_and_the_filter_counts() -> None:
    r = np.array([[1.0, 3.0, np.nan], [0.7, np.nan, np.nan], [3.0, np.nan, np.nan]])
    i = np.array([[4000 * 0.01, 4000 * 0.5 / 9, 0], [4000 * 0.01 / 0.49, 0, 0], [4000 * 0.5 / 9, 0, 0]])
    scan = LidarScan(0.0, 0, 0, 0.0, STEP, r[:, 0].copy(), np.zeros(3, dtype=np.uint8), intensities=i[:, 0].copy(),
                     echo_ranges_m=r, echo_intensities=i)
    out, choice = surface_scan(scan, EchoParams())
    assert choice is not None
    np.testing.assert_array_equal(out.ranges_m, [3.0, np.nan, 3.0])
    assert list(out.codes) == [RangeCode.VALID, RangeCode.MEASUREMENT_ERROR, RangeCode.VALID]
    assert out.intensities is not None and out.intensities[0] == pytest.approx(4000 * 0.5 / 9)
    surface = EchoFilter(Config().lidar)
    assert surface(scan).ranges_m[0] == 3.0
    assert (surface.seen, surface.rejected) == (2, 2)
    first = EchoFilter(Config().with_updates(lidar={"echo": "first"}).lidar)
    assert first(scan) is scan
    assert (first.seen, first.rejected) == (2, 0)
    # No intensities: nothing to judge, the scan passes unchanged.
    plain = LidarScan(0.0, 0, 0, 0.0, STEP, r[:, 0].copy(), np.zeros(3, dtype=np.uint8))
    assert surface(plain) is plain


def test_bad_echo_arrays_are_refused() -> None:
    with pytest.raises(ValueError, match=r"echo ranges and intensities must both be \(steps, echoes\)"):
        classify(np.zeros((4, 3)), np.zeros((4, 2)), EchoParams())
