"""Intensities and multi-echo of the simulated UTM-30LX-EW (simulate_echo_scan, Scene.normals, SimLidar)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from marted import hal
from marted.clock import LoopClock, run
from marted.config import Config
from marted.messages import RangeCode
from marted.sim.backends import factories
from marted.sim.dust import DustField
from marted.sim.lidar_model import beam_dirs, sensor_pose, simulate_echo_scan, simulate_scan
from marted.sim.rig import SimRig
from marted.sim.world import World

START = {"x_m": 2.0, "y_m": 1.89, "yaw_deg": 0.0}


def cfg(**sim: object) -> Config:
    return Config().with_updates(sim={"start": START, **sim})


def test_normals_of_floor_and_walls() -> None:
    c = cfg()
    world = World.plane(c, 0.0, math.radians(5.0))
    R, p = sensor_pose(2.0, 1.89, float(world.height_at(2.0, 1.89)), 0.0, 0.0, 0.0, 0.0, math.radians(30.0), c.rover)
    dirs = beam_dirs(R)
    t = world.scene.cast(p, dirs, 31.0)
    n, on_box = world.scene.normals(p, dirs, t)
    front = 540
    assert not on_box[front]
    # The floor tilted by 5 deg about y: its normal leans the other way in x.
    tilt = math.degrees(math.acos(n[front, 2]))
    assert tilt == pytest.approx(5.0, abs=0.05)
    level = World.flat(c)
    R, p = sensor_pose(2.0, 1.89, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, c.rover)
    t = level.scene.cast(p, beam_dirs(R), 31.0)
    n, on_box = level.scene.normals(p, beam_dirs(R), t)
    assert on_box[front] and np.allclose(n[front], [-1.0, 0.0, 0.0])  # the far wall faces the rover
    assert on_box[540 + 360] and np.allclose(n[540 + 360], [0.0, -1.0, 0.0])  # 90 deg left: the left wall


def test_same_ranges_as_the_plain_scan_and_lambertian_intensity() -> None:
    c = cfg()
    world = World.flat(c)
    R, p = sensor_pose(2.0, 1.89, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, c.rover)
    plain_r, plain_c = simulate_scan(world, R, p, np.random.default_rng(9), c.sim.lidar)
    e = simulate_echo_scan(world, R, p, np.random.default_rng(9), c.sim.lidar, aux_rng=np.random.default_rng(1))
    np.testing.assert_array_equal(e.ranges_m, plain_r)
    np.testing.assert_array_equal(e.codes, plain_c)
    assert not np.isfinite(e.echo_ranges_m[:, 1:]).any() and not e.echo_is_dust.any()
    # The far wall straight ahead at normal incidence: I1 * rho / r^2 within the 5 % noise.
    lid = c.sim.lidar
    k = np.arange(530, 551)
    cos_incidence = np.cos((k - 540) * 2 * math.pi / 1440)  # the wall is normal to the sensor's x
    expect = lid.intensity_at_1m * lid.structure_reflectance * cos_incidence / e.ranges_m[k] ** 2
    ratio = e.intensities[k] / expect
    assert np.mean(ratio) == pytest.approx(1.0, abs=0.03)
    assert np.std(ratio) == pytest.approx(lid.intensity_noise, abs=0.03)


def test_dust_puts_early_weak_echoes_in_front_and_occludes_through_a_dense_cloud() -> None:
    c = cfg(dust={"enabled": True, "density_per_m": 4.0})
    world = World.flat(c)
    field = DustField(c.sim.dust, seed=21)
    t = 0.0
    while t <= 40.0:
        field.note(t, 3.2, 1.89, 0.0, 0.0, True)
        t += 0.25
    R, p = sensor_pose(2.0, 1.89, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, c.rover)
    e = simulate_echo_scan(world, R, p, np.random.default_rng(2), c.sim.lidar, dust=field, t_s=40.0,
                           aux_rng=np.random.default_rng(3))
    dusty = e.echo_is_dust[:, 0]
    assert dusty.sum() > 50
    assert not e.echo_is_dust[:, 1:].any()  # dust only ever comes first
    both = dusty & np.isfinite(e.echo_ranges_m[:, 1])
    assert np.all(e.echo_ranges_m[both, 0] < e.echo_ranges_m[both, 1])
    assert np.all(e.codes[dusty] == RangeCode.VALID)
    np.testing.assert_array_equal(e.ranges_m, e.echo_ranges_m[:, 0])
    # Some beams lose the wall behind the cloud: a lone dust echo or a measurement error.
    assert field.occluded > 0
    lone = dusty & ~np.isfinite(e.echo_ranges_m[:, 1])
    assert lone.any()
    a_dust = e.echo_intensities[dusty, 0] * np.maximum(e.echo_ranges_m[dusty, 0], 0.3) ** 2 / 4000.0
    assert a_dust.max() < 0.04


def test_sim_lidar_sends_what_the_stream_command_asks_for() -> None:
    async def scans(config: Config) -> list:
        clock = LoopClock(asyncio.get_running_loop())
        rig = SimRig.from_config(config, clock, World.flat(config))
        dev = hal.open_devices(config, clock, {"sim": factories(rig)})
        await dev.lidar.start()
        out = [await dev.lidar.scan() for _ in range(2)]
        await dev.lidar.stop()
        return out

    for command, has_i, has_e, has_ei in (("MD", False, False, False), ("ME", True, False, False),
                                          ("ND", False, True, False), ("NE", True, True, True)):
        s = run(scans(cfg().with_updates(lidar={"stream_command": command})), virtual=True)[-1]
        assert (s.intensities is not None) == has_i, command
        assert (s.echo_ranges_m is not None) == has_e, command
        assert (s.echo_intensities is not None) == has_ei, command
        if has_e:
            assert s.echo_ranges_m.shape == (1081, 3)
            np.testing.assert_array_equal(s.echo_ranges_m[:, 0], s.ranges_m)
    md = run(scans(cfg()), virtual=True)[-1]
    ne = run(scans(cfg().with_updates(lidar={"stream_command": "NE"})), virtual=True)[-1]
    np.testing.assert_array_equal(md.ranges_m, ne.ranges_m)  # the same noise stream either way
