"""Benchmark cases of the attitude chapter: AHRS update per IMU sample, SASS per gimbal update.

Inputs are real driving samples (a seeded ground-truth drive through the simulated 1044), so
every branch (stillness, gating, corrections) runs in its natural proportion.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

from marted.bench import BenchCase


def _ahrs_setup(mode: str, with_speed: bool = False) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        from marted.attitude import ahrs, drive_profile
        from marted.bench import attitude_campaign as campaign
        from marted.config import Config

        config = Config()
        profile = drive_profile.generate(3, 120.0, config.imu.data_interval_ms / 1000.0, 5.0)
        samples = campaign.simulate_samples(profile, config, 11)[320:]
        # Wheel-odometry speed as the daemon passes it (50 ms updates held, slip), or none.
        speeds: list[float | None] = [None] * len(samples)
        if with_speed:
            import numpy as np

            speeds = campaign.odometry_speed(profile, np.random.default_rng(12)).tolist()[320:]
        params = ahrs.AhrsParams.from_config(config.attitude, config.imu.data_interval_ms,
                                             "thesis" if mode == "thesis" else "fused")
        start = ahrs.initial_state(params, samples[0].accel_g, (0.0, 0.0, 0.0), 188, 3.0,
                                   device_t_ms=samples[0].device_t_ms - 16.0)
        feed = itertools.cycle(range(len(samples)))
        state = start

        def one() -> object:
            nonlocal state
            k = next(feed)
            if k == 0:
                state = start  # the recording wrapped: start over instead of timing a clamped dt
            state = ahrs.update(state, samples[k], params, speeds[k])
            return state

        return one

    return setup


def _sass_setup() -> Callable[[], object]:
    from marted.attitude import sass
    from marted.config import Config

    config = Config()
    limiter = sass.GimbalRateLimiter(sass.SassParams.from_config(config.gimbal, config.sass))
    t = itertools.count()

    def one() -> object:
        k = next(t)
        roll = math.radians(4.0) * math.sin(0.05 * k)
        pitch = math.radians(6.0) * math.cos(0.03 * k)
        return limiter.update(0.1 * k, roll, pitch, (0.05, -0.04, 0.3))

    return one


CASES: list[BenchCase] = [
    BenchCase("attitude.ahrs_step_fused", "us", _ahrs_setup("fused"), repeats=3000, goal=20.0,
              note="fused AHRS update of one 1044 sample (dt, Rodrigues, stillness, gravity gate, covariance)"),
    BenchCase("attitude.ahrs_step_fused_speed", "us", _ahrs_setup("fused", with_speed=True), repeats=3000,
              goal=20.0, note="fused AHRS update with the odometry forward speed (centripetal removal)"),
    BenchCase("attitude.ahrs_step_thesis", "us", _ahrs_setup("thesis"), repeats=3000, goal=20.0,
              note="thesis AHRS update of one sample (eqs. 20-22, re-orthonormalisation)"),
    BenchCase("attitude.sass_update", "us", _sass_setup, repeats=3000, goal=20.0,
              note="SASS: lead prediction, exact two-axis inverse, clamp, rate limit, residual tilt"),
]
