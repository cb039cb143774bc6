"""The Hokuyo UTM-30LX-EW as a measurement model: sensor pose, beam geometry, ranges, intensity, echoes.

Steps per hardware.md section 2: 1081 (0..1080), step ``i`` at ``(i - 540) * 2*pi/1440``
counter-clockwise about the sensor z axis, cast in 3D (:mod:`marted.sim.raycast`) from the body
``Rz(yaw) Ry(pitch) Rx(roll)``, the mount ``(lidar_forward_m, 0, lidar_height_m)`` and the gimbal
``Rx(roll) Ry(pitch)`` (positive pitch: down). Ranges: truth plus ``range_noise_m`` noise; TOO_NEAR
and NO_OBJECT past the limits; ``dust_dropout`` the older per-beam dust. :func:`simulate_echo_scan`
adds the EW's intensity ``I1 * rho * cos(incidence) / max(r, r_near)^2`` and up to 3 echoes a step,
nearest first, with the dust of :mod:`marted.sim.dust` (an early weak echo; the surface behind).

A scan takes time (SCIP 2.0: the head turns anti-clockwise, the stamp is the timer at step 0):
step ``i`` is measured at ``t_stamp + i * scan_period / 1440`` (:func:`step_times_s`), and every
function taking a pose also takes one per step (``R`` N x 3 x 3, ``p`` N x 3). Left out: beam
divergence, mixed pixels, range bias, sunlight; dust is cast from the scan's mean sensor position
(``docs/simulator.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from marted.config import Config, RoverConfig, SimLidarConfig
from marted.geometry import rot_x, rot_y, rot_z, sensor_transform  # noqa: F401 (re-exported)
from marted.messages import RangeCode
from marted.sim.world import World

if TYPE_CHECKING:
    from marted.sim.dust import DustField

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]

N_STEPS = 1081
FRONT_STEP = 540
STEPS_PER_REV = 1440
ANGLE_INCREMENT_RAD = 2.0 * math.pi / STEPS_PER_REV
SCAN_PERIOD_S = 0.025
# Cast a little past the maximum range so noise can push a far return over the limit.
_CAST_MARGIN_M = 1.0
MAX_ECHOES = 3


def step_angles_rad(first_step: int = 0, last_step: int = N_STEPS - 1) -> FloatArray:
    """Beam angles of steps ``first_step..last_step`` (inclusive), hardware.md section 2."""
    _check_steps(first_step, last_step)
    steps = np.arange(first_step, last_step + 1, dtype=np.float64)
    return np.asarray((steps - FRONT_STEP) * ANGLE_INCREMENT_RAD, dtype=np.float64)


def step_times_s(t_stamp_s: float, first_step: int = 0, last_step: int = N_STEPS - 1,
                 scan_period_s: float = SCAN_PERIOD_S) -> FloatArray:
    """When steps ``first_step..last_step`` are measured: ``t_stamp_s`` is step 0's time and the
    head turns once per ``scan_period_s`` over ``STEPS_PER_REV`` steps (a partial scan keeps the
    step-0 stamp)."""
    _check_steps(first_step, last_step)
    if not (math.isfinite(t_stamp_s) and scan_period_s > 0.0):
        raise ValueError(f"step times need a finite stamp and a positive period (got {t_stamp_s}, {scan_period_s})")
    steps = np.arange(first_step, last_step + 1, dtype=np.float64)
    return np.asarray(t_stamp_s + steps * (scan_period_s / STEPS_PER_REV), dtype=np.float64)


def _check_steps(first_step: int, last_step: int) -> None:
    if not (0 <= first_step <= last_step <= N_STEPS - 1):
        raise ValueError(f"steps must satisfy 0 <= first_step <= last_step <= {N_STEPS - 1} "
                         f"(got {first_step}, {last_step})")


def _check_pose(R: FloatArray, p: FloatArray, n: int | None = None) -> tuple[FloatArray, FloatArray]:
    """One pose (3 x 3, 3) or one per step (n x 3 x 3, n x 3)."""
    Ra = np.asarray(R, dtype=np.float64)
    pa = np.asarray(p, dtype=np.float64)
    if Ra.ndim == 3:
        if Ra.shape[1:] != (3, 3) or pa.shape != (Ra.shape[0], 3) or (n is not None and Ra.shape[0] != n):
            raise ValueError(f"per-step sensor poses need R of shape ({n}, 3, 3) and p of shape ({n}, 3) "
                             f"(got {Ra.shape}, {pa.shape})")
    else:
        pa = pa.reshape(-1)
        if Ra.shape != (3, 3) or pa.shape != (3,):
            raise ValueError(f"sensor pose needs R of shape (3, 3) and p of shape (3,) (got {Ra.shape}, {pa.shape})")
    if not (np.all(np.isfinite(Ra)) and np.all(np.isfinite(pa))):
        raise ValueError("sensor pose holds non-finite values")
    return Ra, pa


def sensor_pose(x_m: float, y_m: float, z_m: float, roll_rad: float, pitch_rad: float, yaw_rad: float,
                gimbal_roll_rad: float, gimbal_pitch_rad: float,
                rover: RoverConfig) -> tuple[FloatArray, FloatArray]:
    """``(R_sensor_to_arena, p_sensor_arena)`` from the body pose and the gimbal angles."""
    values = (x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad, gimbal_roll_rad, gimbal_pitch_rad)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"sensor_pose needs finite pose and gimbal angles (got {values})")
    return sensor_transform(x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad, gimbal_roll_rad, gimbal_pitch_rad,
                            rover.lidar_forward_m, rover.lidar_height_m)


def sensor_poses(x_m: FloatArray, y_m: FloatArray, z_m: FloatArray, roll_rad: FloatArray, pitch_rad: FloatArray,
                 yaw_rad: FloatArray, gimbal_roll_rad: FloatArray, gimbal_pitch_rad: FloatArray,
                 rover: RoverConfig) -> tuple[FloatArray, FloatArray]:
    """:func:`sensor_pose` for N poses at once: ``R`` (N x 3 x 3) and ``p`` (N x 3)."""
    cols = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64).reshape(-1) for v in
                                 (x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad, gimbal_roll_rad, gimbal_pitch_rad)))
    if not all(np.isfinite(c).all() for c in cols):
        raise ValueError("sensor_poses needs finite poses and gimbal angles")
    x, y, z, roll, pitch, yaw, g_roll, g_pitch = cols
    R_body = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    mount = np.array([rover.lidar_forward_m, 0.0, rover.lidar_height_m])
    p = np.stack([x, y, z], axis=1) + R_body @ mount
    return np.asarray(R_body @ _rx(g_roll) @ _ry(g_pitch)), np.asarray(p)


def _rx(a: FloatArray) -> FloatArray:
    c, s, o, i = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([i, o, o], -1), np.stack([o, c, -s], -1), np.stack([o, s, c], -1)], -2)


def _ry(a: FloatArray) -> FloatArray:
    c, s, o, i = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, o, s], -1), np.stack([o, i, o], -1), np.stack([-s, o, c], -1)], -2)


def _rz(a: FloatArray) -> FloatArray:
    c, s, o, i = np.cos(a), np.sin(a), np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, o], -1), np.stack([s, c, o], -1), np.stack([o, o, i], -1)], -2)


def beam_dirs(R: FloatArray, first_step: int = 0, last_step: int = N_STEPS - 1) -> FloatArray:
    """Unit beam directions in the arena frame (N x 3): ``R @ (cos a, sin a, 0)``, with one ``R``
    for the scan (3 x 3) or one per step (N x 3 x 3)."""
    a = step_angles_rad(first_step, last_step)
    local = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    Ra = np.asarray(R, dtype=np.float64)
    if Ra.ndim == 3:
        return np.asarray(np.einsum("nab,nb->na", Ra, local))
    return np.asarray(local @ Ra.T)


def true_ranges(world: World, R: FloatArray, p: FloatArray, lidar: SimLidarConfig,
                first_step: int = 0, last_step: int = N_STEPS - 1) -> FloatArray:
    """Noise-free distance of every beam to the first surface, ``inf`` beyond the cast limit."""
    Ra, pa = _check_pose(R, p, last_step - first_step + 1)
    return world.scene.cast(pa, beam_dirs(Ra, first_step, last_step), lidar.max_range_m + _CAST_MARGIN_M)


def apply_sensor_model(t_true_m: FloatArray, rng: np.random.Generator,
                       lidar: SimLidarConfig) -> tuple[FloatArray, UInt8Array]:
    """Noise, range limits and dust applied to true distances -> (ranges_m NaN-invalid, codes)."""
    n = t_true_m.shape[0]
    meas = t_true_m + lidar.range_noise_m * rng.standard_normal(n)
    codes = np.full(n, RangeCode.VALID, dtype=np.uint8)
    if lidar.dust_dropout > 0.0:
        lost = rng.random(n) < lidar.dust_dropout
        spurious = lost & (rng.random(n) < lidar.dust_spurious_fraction)
        # A dust return lies between the sensor and whatever the beam would have hit.
        far = np.minimum(lidar.dust_spurious_max_m, t_true_m)
        short = lidar.min_range_m + rng.random(n) * np.maximum(far - lidar.min_range_m, 0.0)
        meas = np.where(spurious, short, meas)
        codes[lost & ~spurious] = RangeCode.MEASUREMENT_ERROR
    valid = codes == RangeCode.VALID
    codes[valid & ~(meas <= lidar.max_range_m)] = RangeCode.NO_OBJECT  # inf and NaN included
    codes[valid & (meas < lidar.min_range_m)] = RangeCode.TOO_NEAR
    ranges = np.where(codes == RangeCode.VALID, meas, np.nan)
    return ranges, codes


def simulate_scan(world: World, R: FloatArray, p: FloatArray, rng: np.random.Generator, lidar: SimLidarConfig,
                  first_step: int = 0, last_step: int = N_STEPS - 1) -> tuple[FloatArray, UInt8Array]:
    """One scan of steps ``first_step..last_step`` from sensor pose (R, p), or one pose per step."""
    return apply_sensor_model(true_ranges(world, R, p, lidar, first_step, last_step), rng, lidar)


@dataclass(frozen=True, slots=True)
class EchoScanSim:
    """A scan with every echo: ``ranges_m``/``codes``/``intensities`` are the first echo's;
    ``echo_*`` have shape (steps, 3), nearest first, NaN / 0 where fewer; ``echo_is_dust`` is the
    simulator's truth of which echoes came from dust."""

    ranges_m: FloatArray
    codes: UInt8Array
    intensities: FloatArray
    echo_ranges_m: FloatArray
    echo_intensities: FloatArray
    echo_is_dust: BoolArray


def surface_intensity(t_m: FloatArray, cos_incidence: FloatArray, reflectance: FloatArray,
                      lidar: SimLidarConfig) -> FloatArray:
    """Noise-free intensity of a Lambertian surface at distance ``t_m``."""
    r = np.maximum(np.where(np.isfinite(t_m), t_m, 1.0), lidar.intensity_near_m)
    return np.asarray(lidar.intensity_at_1m * reflectance * cos_incidence / r ** 2)


def simulate_echo_scan(world: World, R: FloatArray, p: FloatArray, rng: np.random.Generator, lidar: SimLidarConfig,
                       first_step: int = 0, last_step: int = N_STEPS - 1, *, dust: DustField | None = None,
                       t_s: float = 0.0, aux_rng: np.random.Generator | None = None) -> EchoScanSim:
    """One multi-echo scan with intensities. ``rng`` draws exactly what :func:`simulate_scan` does
    (the same surface ranges for a seed); intensity noise and dust come from ``aux_rng``/``dust``.
    (R, p) is the sensor pose, or one per step."""
    Ra, pa = _check_pose(R, p, last_step - first_step + 1)
    dirs = beam_dirs(Ra, first_step, last_step)
    scene = world.scene
    t_true = scene.cast(pa, dirs, lidar.max_range_m + _CAST_MARGIN_M)
    ranges, codes = apply_sensor_model(t_true, rng, lidar)
    n = t_true.shape[0]
    aux = aux_rng if aux_rng is not None else np.random.default_rng(0)
    normals, on_box = scene.normals(pa, dirs, t_true)
    cos_inc = np.abs(np.einsum("ij,ij->i", np.nan_to_num(normals), dirs))
    rho = np.where(on_box, lidar.structure_reflectance, lidar.regolith_reflectance)
    strength = surface_intensity(ranges, cos_inc, rho, lidar) * (1.0 + lidar.intensity_noise * aux.standard_normal(n))
    surface_ok = codes == RangeCode.VALID
    dust_r = np.full(n, np.nan)
    dust_i = np.zeros(n)
    if dust is not None:
        origin = pa if pa.ndim == 1 else pa.mean(axis=0)  # the sensor moves millimetres over a scan
        beams = dust.beams(origin, dirs, np.minimum(t_true, lidar.max_range_m), t_s)
        transmission = np.exp(-2.0 * beams.tau_surface)
        strength = strength * transmission
        lost = surface_ok & (transmission < dust.cfg.min_transmission)
        dust.occluded += int(np.count_nonzero(lost))
        surface_ok &= ~lost
        codes = codes.copy()
        codes[lost] = RangeCode.MEASUREMENT_ERROR
        measured = beams.dust_range_m + lidar.range_noise_m * aux.standard_normal(n)
        has = np.isfinite(measured) & (measured >= lidar.min_range_m) & (measured <= lidar.max_range_m)
        # Two echoes closer than a range cell are one pulse: the surface's.
        has &= ~(surface_ok & (ranges - measured < dust.cfg.range_cell_m))
        dust_r = np.where(has, measured, np.nan)
        r_d = np.maximum(np.where(has, measured, 1.0), lidar.intensity_near_m)
        dust_i = np.where(has, lidar.intensity_at_1m * beams.dust_reflectance / r_d ** 2, 0.0)
        dust.dust_echoes += int(np.count_nonzero(has))
    surf_i = np.where(surface_ok, np.clip(np.rint(strength), 1.0, None), 0.0)
    dust_i = np.where(np.isfinite(dust_r), np.clip(np.rint(dust_i), 1.0, None), 0.0)
    has_dust = np.isfinite(dust_r)
    echo_r = np.full((n, MAX_ECHOES), np.nan)
    echo_i = np.zeros((n, MAX_ECHOES))
    is_dust = np.zeros((n, MAX_ECHOES), dtype=bool)
    echo_r[:, 0] = np.where(has_dust, dust_r, np.where(surface_ok, ranges, np.nan))
    echo_i[:, 0] = np.where(has_dust, dust_i, surf_i)
    is_dust[:, 0] = has_dust
    both = has_dust & surface_ok
    echo_r[both, 1] = ranges[both]
    echo_i[both, 1] = surf_i[both]
    codes = codes.copy()
    codes[has_dust] = RangeCode.VALID  # the dust echo is what the sensor reports first
    return EchoScanSim(echo_r[:, 0].copy(), codes, echo_i[:, 0].copy(), echo_r, echo_i, is_dust)


def scan_points(ranges_m: FloatArray, R: FloatArray, p: FloatArray, first_step: int = 0) -> FloatArray:
    """Arena-frame points (N x 3) of the finite ranges of a scan starting at ``first_step``
    (one sensor pose, or one per step)."""
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    Ra, pa = _check_pose(R, p, r.size)
    if r.size == 0:
        return np.zeros((0, 3))
    dirs = beam_dirs(Ra, first_step, first_step + r.size - 1)
    ok = np.isfinite(r)
    origin = pa if pa.ndim == 1 else pa[ok]
    return np.asarray(origin + dirs[ok] * r[ok, None])


def simulate_sweep(world: World, x_m: float, y_m: float, yaw_rad: float, pitches_rad: Sequence[float],
                   rng: np.random.Generator, config: Config, roll_rad: float = 0.0, pitch_rad: float = 0.0,
                   z_m: float | None = None, gimbal_roll_rad: float = 0.0,
                   ) -> list[tuple[FloatArray, FloatArray, FloatArray, UInt8Array]]:
    """A 3D sweep from a still rover: one full scan per gimbal pitch in ``pitches_rad``.

    The body stands at (x, y) with the given attitude, on the floor unless ``z_m`` is given.
    Returns ``[(R, p, ranges_m, codes), ...]`` in the order of ``pitches_rad``.
    """
    if len(pitches_rad) == 0:
        return []
    z = float(world.height_at(x_m, y_m)) if z_m is None else z_m
    poses = [sensor_pose(x_m, y_m, z, roll_rad, pitch_rad, yaw_rad, gimbal_roll_rad, float(g), config.rover)
             for g in pitches_rad]
    a = step_angles_rad()
    local = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    Rs = np.stack([R for R, _ in poses])
    ps = np.stack([pp for _, pp in poses])
    dirs = np.einsum("kab,nb->kna", Rs, local).reshape(-1, 3)
    origins = np.repeat(ps, a.size, axis=0)
    lidar = config.sim.lidar
    t_true = world.scene.cast(origins, dirs, lidar.max_range_m + _CAST_MARGIN_M).reshape(len(poses), a.size)
    out = []
    for k, (R, pp) in enumerate(poses):
        ranges, codes = apply_sensor_model(t_true[k], rng, lidar)
        out.append((R, pp, ranges, codes))
    return out
