"""Benchmark cases of the simulator (world, LIDAR ray casting)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from marted.bench import BenchCase


def _scan_case(gimbal_pitch_deg: float) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        from marted.config import Config
        from marted.sim.lidar_model import sensor_pose, simulate_scan
        from marted.sim.world import World

        config = Config()
        world = World.generate(config, 7)
        R, p = sensor_pose(1.0, 1.9, float(world.height_at(1.0, 1.9)), 0.0, 0.0, 0.2, 0.0,
                           math.radians(gimbal_pitch_deg), config.rover)
        rng = np.random.default_rng(0)
        simulate_scan(world, R, p, rng, config.sim.lidar)  # JIT warm-up
        return lambda: simulate_scan(world, R, p, rng, config.sim.lidar)

    return setup


def _sweep_setup() -> Callable[[], object]:
    from marted.config import Config
    from marted.sim.lidar_model import simulate_sweep
    from marted.sim.world import World

    config = Config()
    world = World.generate(config, 7)
    s = config.sass
    # Positive gimbal pitch tilts the beam down: sweep from 5 deg up to 25 deg down.
    pitches = list(-np.radians(np.linspace(s.sweep_max_pitch_deg, s.sweep_min_pitch_deg, 90)))
    rng = np.random.default_rng(0)
    simulate_sweep(world, 1.0, 1.9, 0.2, pitches[:2], rng, config)  # JIT warm-up
    return lambda: simulate_sweep(world, 1.0, 1.9, 0.2, pitches, rng, config)


def _generate_setup() -> Callable[[], object]:
    from marted.config import Config
    from marted.sim.world import World

    config = Config()
    seeds = iter(range(10**9))
    return lambda: World.generate(config, next(seeds))


CASES: list[BenchCase] = [
    BenchCase("sim.lidar_scan", "ms", _scan_case(10.0), repeats=200, goal=2.0,
              note="one 1081-beam scan, beam 10 deg down onto seeded rough terrain (noise included)"),
    BenchCase("sim.lidar_scan_level", "ms", _scan_case(0.0), repeats=200, goal=2.0,
              note="one 1081-beam level scan at 0.35 m (the localization scan: walls only)"),
    BenchCase("sim.lidar_sweep_90", "ms", _sweep_setup, repeats=20, goal=150.0,
              note="one 3D sweep of 90 scans, +5 to -25 deg, seeded terrain with rocks and craters"),
    BenchCase("sim.world_generate", "ms", _generate_setup, repeats=10,
              note="World.generate at 10 mm cells (undulations, 3 rocks, 2 craters)"),
]
