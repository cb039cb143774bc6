"""Perception warm-up: every numba kernel of the default detector loaded (or compiled) before use.

A numba kernel is loaded from its on-disk cache, or compiled, at its first call with each
argument type signature; the first load in a process also initialises numba's typing and
target context (about a second on the rover's CPU). :func:`warm_up` runs the default pipeline
(thesis chapter 4: height map, ground surface, residuals, shadows) on a tiny ordered sweep and
on its bare cloud, with the argument types the daemon and the CLI pass, so the first real
sweep pays nothing of that.
"""

from __future__ import annotations

import numpy as np

from marted.config import PerceptionConfig
from marted.perception.detect import detect, detect_sweep
from marted.perception.result import Region
from marted.perception.sweep import Sweep


def tiny_sweep(height_m: float) -> Sweep:
    """A level pitch sweep over flat ground with a 0.1 m box standing on it and a 0.1 m deep
    pit, from a sensor ``height_m`` above the origin; beams behind the sensor return nothing."""
    pitches_rad = np.radians(np.linspace(8.0, 40.0, 12))
    angles_rad = np.radians(np.arange(-120.0, 121.0, 2.0))
    S, N = pitches_rad.shape[0], angles_rad.shape[0]
    rotations = np.empty((S, 3, 3))
    for k, p in enumerate(pitches_rad):
        c, s = np.cos(p), np.sin(p)
        rotations[k] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    positions_m = np.tile([0.0, 0.0, height_m], (S, 1))
    beams = np.stack([np.cos(angles_rad), np.sin(angles_rad), np.zeros(N)])  # 3 x N, sensor frame
    ranges_m = np.full((S, N), np.nan)
    for k in range(S):
        d = rotations[k] @ beams  # 3 x N, arena frame
        down = d[2] < -1e-3
        t = np.where(down, height_m / np.where(down, -d[2], 1.0), np.nan)
        x, y = t * d[0], t * d[1]
        box = (np.abs(x - 1.0) < 0.05) & (np.abs(y) < 0.05)
        pit = np.hypot(x - 1.2, y - 0.4) < 0.15
        t = np.where(box, t * (1.0 - 0.1 / height_m), t)
        t = np.where(pit, t * (1.0 + 0.1 / height_m), t)
        ranges_m[k] = np.where(t < 3.0, t, np.nan)
    return Sweep(rotations, positions_m, angles_rad, ranges_m)


def warm_up(config: PerceptionConfig | None = None, height_m: float = 0.35) -> None:
    """Load or compile every detection kernel for the argument types of real calls."""
    pc = config or PerceptionConfig()
    sweep = tiny_sweep(height_m)
    region = Region(-5.0, 5.0, -5.0, 5.0)
    cloud = sweep.cloud()
    sensor = sweep.sensor_xyz_m()
    detect_sweep(sweep, pc, region)
    detect(cloud, pc, sensor)
