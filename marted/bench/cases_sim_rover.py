"""Benchmarks of the simulated rover: IMU samples and physics per simulated second."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from marted.bench import BenchCase
from marted.clock import ManualClock
from marted.config import Config


def _imu_model_1s() -> Callable[[], object]:
    """62.5 samples (one second at 16 ms) from the IMU model alone, on a moving attitude."""
    from marted.sim.imu_model import ImuModel
    from marted.sim.rover import rotation_zyx

    cfg = Config()
    model = ImuModel(cfg.sim.imu, np.random.default_rng(0), cfg.imu.data_interval_ms)
    interval_s = cfg.imu.data_interval_ms * 1e-3
    R = rotation_zyx(math.radians(3.0), math.radians(-2.0), 0.5)
    omega = np.array([0.01, -0.02, 0.3])
    accel = np.array([0.2, 0.0, 0.05])
    state = {"k": 0, "second": 0}

    def run() -> object:
        state["second"] += 1
        end_s = float(state["second"])
        out = None
        while state["k"] * interval_s < end_s:
            out = model.sample(state["k"] * interval_s, R, omega, accel)
            state["k"] += 1
        return out

    return run


def _rig_imu_1s() -> Callable[[], object]:
    """One simulated second of the rig driving on generated terrain with the IMU streaming:
    250 physics steps (4 ms) and the 62.5 IMU samples they produce, drained from the queue."""
    from marted.sim.rig import SimRig
    from marted.sim.world import World

    cfg = Config().with_updates(sim={"start": {"x_m": 0.8, "y_m": 1.9, "yaw_deg": 0.0}})
    clock = ManualClock()
    rig = SimRig.from_config(cfg, clock, World.generate(cfg, 1))
    rig.imu_start(0.0)
    state = {"second": 0}

    def run() -> object:
        state["second"] += 1
        t_s = float(state["second"])
        # Drive a gentle weave so the body turns and pitches over the terrain.
        rig.command_drive(t_s - 1.0, 0.25, 0.25 + 0.05 * math.sin(t_s))
        rig.advance_to(t_s)
        n = 0
        while rig.imu_pop() is not None:
            n += 1
        return n

    return run


CASES: list[BenchCase] = [
    BenchCase("sim.imu_1s", "ms", _rig_imu_1s, repeats=20,
              note="one simulated second: 250 physics steps + 62.5 IMU samples through the rig"),
    BenchCase("sim.imu_model_1s", "ms", _imu_model_1s, repeats=50,
              note="62.5 IMU samples (one second at 16 ms) from the IMU model alone"),
]
