"""Localization warm-up: every numba kernel loaded (or compiled) before the first real scan.

A numba kernel is loaded from its on-disk cache, or compiled, at its first call with each
argument type signature; the first load in a process also initialises numba itself (about a
second). :func:`warm_up` localizes a synthetic scan of the arena (thesis 3.2: lines, every
transform, refinement, whole-scan consistency) as an initial fix, with a yaw hint and with a
prior, through the argument types the daemon and ``marted localize`` pass, so the daemon can
call it before READY and the CLI before it starts its clock.
"""

from __future__ import annotations

import math

import numpy as np

from marted.config import ArenaConfig, LocalizationConfig, RoverConfig
from marted.geometry import lidar_step_angles_rad
from marted.localization.lines import extract_lines, scan_points
from marted.localization.matching import Localizer
from marted.localization.result import PosePrior
from marted.messages import FloatArray


def _synthetic_ranges(length_m: float, width_m: float, x_m: float, y_m: float, yaw_rad: float) -> FloatArray:
    """Noise-free ranges of the four walls seen from a sensor pose, with a gap in the far wall
    (returns beyond it, as from a hall) and a box in front of the left wall (short returns)."""
    a = lidar_step_angles_rad() + yaw_rad
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (length_m - x_m) / c, -x_m / c)
        ty = np.where(s > 0, (width_m - y_m) / s, -y_m / s)
    t = np.minimum(np.abs(tx), np.abs(ty))
    hx, hy = x_m + t * c, y_m + t * s
    gap = (np.abs(hx - length_m) < 1e-6) & (np.abs(hy - 0.5 * width_m) < 0.4)
    t = np.where(gap, t + 1.5 / np.maximum(c, 1e-3), t)
    box = (np.abs(hy - width_m) < 1e-6) & (np.abs(hx - 0.6 * length_m) < 0.15)
    out: FloatArray = np.where(box, t - 0.2 / np.maximum(s, 1e-3), t)
    return out


def warm_up(rover: RoverConfig, arena: ArenaConfig, localization: LocalizationConfig) -> Localizer:
    """Load or compile every localization kernel for the argument types of real calls; returns
    the :class:`Localizer` it used."""
    localizer = Localizer(rover, arena, localization)
    L, W = arena.length_m, arena.width_m
    x, y, yaw = 0.2 * L, 0.45 * W, math.radians(10.0)
    angles = lidar_step_angles_rad()
    ranges = _synthetic_ranges(L, W, x, y, yaw)
    localizer.fix(angles, ranges, initial=True)
    localizer.fix(angles, ranges, yaw_hint_rad=yaw)
    localizer.fix(angles, ranges, prior=PosePrior(x, y, yaw, 0.1))
    extract_lines(scan_points(angles, ranges, localization), localization)
    return localizer
