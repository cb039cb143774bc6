"""Airborne regolith dust raised by digging and dumping, and what it does to a LIDAR beam.

While the rover digs or dumps, its scoop emits a Gaussian puff every ``emit_interval_s``; a puff
drifts with a slow wind (direction drawn from the mission seed), spreads by turbulent diffusion
(``s^2 = s0^2 + 2 K age``) and settles (``exp(-age / settling_s)``); a steady dig sums to
``density_per_m`` of extinction at the scoop. Along a beam the optical depth ``tau(t)`` of the
puffs is a sum of error functions. Beer-Lambert: the pulse first meets dust where ``tau(t) = E``,
``E ~ Exp(1)`` (drawn exactly, puff by puff), so a dust echo comes back with probability
``1 - exp(-tau_surface)``. Its apparent reflectance is a backscattering cloud's,
``pi / (2 S) (1 - exp(-2 sigma dr))`` (lidar ratio S, range cell dr), times speckle and the
two-way transmission: far weaker than a surface. The surface echo is dimmed by
``exp(-2 tau_surface)`` and lost below ``min_transmission`` (a dense cloud occludes it).
Fidelity: one dust echo per beam at most; no gusts, no dust from the wheels; the dig state
comes from the mission (the simulator has no scoop).
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.special import erf, erfinv

from marted.config import SimDustConfig

FloatArray = npt.NDArray[np.float64]

# The dust stream is spawned apart from the simulator's others: dust on or off leaves them alone.
_STREAM_TAG = 0xD057
# A puff beyond this many sigmas of a beam, or this faint, adds nothing measurable.
_CUT_SIGMAS = 4.0
_MIN_AMPLITUDE_PER_M = 1e-4


@dataclass(frozen=True, slots=True)
class DustBeams:
    """What the dust does to each beam: optical depth to the surface and the dust echo, if any."""

    tau_surface: FloatArray  # optical depth from the sensor to the surface hit (or the cast limit)
    dust_range_m: FloatArray  # NaN: no dust echo
    dust_reflectance: FloatArray  # apparent reflectance of the dust echo (0 where none)


class DustField:
    """The puffs in the air over a mission; deterministic for a seed and an emission history."""

    def __init__(self, cfg: SimDustConfig, seed: int, forward_m: float = 0.35) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng([_STREAM_TAG, int(seed)])
        self.intensity_rng = np.random.default_rng([_STREAM_TAG, int(seed), 1])
        heading = float(self.rng.uniform(0.0, 2.0 * math.pi))
        self.drift_m_s = cfg.drift_speed_m_s * np.array([math.cos(heading), math.sin(heading), 0.0])
        self.forward_m = forward_m
        self._c0: list[tuple[float, float, float]] = []
        self._t0: list[float] = []
        self._last_emit_s = -math.inf
        self._emitted: list[tuple[float, float, float]] = []
        # On the wall clock scans are cast beside the loop (an executor thread) while the loop notes.
        self._lock = threading.Lock()
        self.puff_amount = cfg.density_per_m / self._steady_peak(cfg)
        self.dust_echoes = 0  # dust echoes put into scans
        self.occluded = 0  # surface echoes lost to dust

    @staticmethod
    def _steady_peak(cfg: SimDustConfig) -> float:
        """Extinction at the scoop of a long steady dig of unit puffs (each puff: amount 1)."""
        ages = np.arange(0.0, 10.0 * cfg.settling_s, cfg.emit_interval_s)
        s2 = cfg.plume_radius_m ** 2 + 2.0 * cfg.diffusivity_m2_s * ages
        off2 = (cfg.drift_speed_m_s * ages) ** 2
        return float(np.sum(np.exp(-ages / cfg.settling_s - off2 / (2.0 * s2)) / (2.0 * math.pi * s2) ** 1.5))

    def note(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, floor_z_m: float, active: bool) -> None:
        """The rover at (x, y, yaw) at ``t_s``; ``active``: it digs or dumps (its scoop raises dust)."""
        if not active or not self.cfg.enabled or self.cfg.density_per_m <= 0.0:
            return
        if t_s < self._last_emit_s + self.cfg.emit_interval_s - 1e-9:
            return
        self._last_emit_s = t_s
        centre = (x_m + self.forward_m * math.cos(yaw_rad), y_m + self.forward_m * math.sin(yaw_rad),
                  floor_z_m + self.cfg.plume_height_m)
        with self._lock:
            self._c0.append(centre)
            self._t0.append(t_s)
            self._emitted.append(centre)

    def emitted(self) -> list[tuple[float, float, float]]:
        """Where every puff of the mission was emitted (arena frame), oldest first."""
        with self._lock:
            return list(self._emitted)

    def puffs(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centres (P x 3), sigmas (P) and peak extinctions (P, 1/m) of the puffs alive at ``t_s``."""
        with self._lock:
            return self._puffs(t_s)

    def _puffs(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        if not self._t0:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        t0 = np.asarray(self._t0)
        age = t_s - t0
        born = age >= 0.0
        c = np.asarray(self._c0)[born] + age[born, None] * self.drift_m_s
        s2 = self.cfg.plume_radius_m ** 2 + 2.0 * self.cfg.diffusivity_m2_s * age[born]
        amp = self.puff_amount * np.exp(-age[born] / self.cfg.settling_s) / (2.0 * math.pi * s2) ** 1.5
        keep = amp > _MIN_AMPLITUDE_PER_M
        if not keep.all() and t0.size > 64:
            # Puffs that have settled out stay out: forget them (oldest first, as emitted).
            first_alive = int(np.argmax(keep)) if keep.any() else t0.size
            del self._c0[:first_alive], self._t0[:first_alive]
        return c[keep], np.sqrt(s2[keep]), amp[keep]

    def extinction_per_m(self, points: FloatArray, t_s: float) -> FloatArray:
        """Extinction coefficient (1/m) at arena points (N x 3)."""
        c, s, a = self.puffs(t_s)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if a.size == 0:
            return np.zeros(p.shape[0])
        d2 = np.sum((p[:, None, :] - c[None, :, :]) ** 2, axis=2)
        return np.asarray(np.sum(a * np.exp(-d2 / (2.0 * s ** 2)), axis=1))

    def beams(self, origin: FloatArray, dirs: FloatArray, t_surface_m: FloatArray, t_s: float) -> DustBeams:
        """Dust along beams from ``origin`` (3) along unit ``dirs`` (N x 3) up to ``t_surface_m`` (N)."""
        n = dirs.shape[0]
        tau = np.zeros(n)
        rng_m = np.full(n, np.nan)
        refl = np.zeros(n)
        c, s, a = self.puffs(t_s)
        if a.size == 0 or n == 0:
            return DustBeams(tau, rng_m, refl)
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        rel = c - o  # (P, 3)
        tp = dirs @ rel.T  # (N, P): along-beam position of each puff centre
        b2 = np.maximum(np.sum(rel * rel, axis=1)[None, :] - tp * tp, 0.0)
        weight = a[None, :] * np.exp(-b2 / (2.0 * s[None, :] ** 2))  # peak extinction on the beam
        weight[(b2 > (_CUT_SIGMAS * s[None, :]) ** 2) | (weight < _MIN_AMPLITUDE_PER_M)] = 0.0
        used = weight.any(axis=0)  # only the puffs some beam passes through
        weight, tp, s = weight[:, used], tp[:, used], s[used]
        t_end = np.where(np.isfinite(t_surface_m), t_surface_m, 0.0)
        # Per puff: tau_i(t) = A_i (erf((t - t_i) / (sqrt2 s_i)) + erf(t_i / (sqrt2 s_i))).
        inv = 1.0 / (math.sqrt(2.0) * s[None, :])
        amp = weight * math.sqrt(math.pi / 2.0) * s[None, :]
        at0 = erf(tp * inv)
        tau_i = amp * (erf((t_end[:, None] - tp) * inv) + at0)
        tau = tau_i.sum(axis=1)
        # The first interaction of a Poisson process of rate sum_i sigma_i(t) is the first of the
        # independent per-puff ones; each puff's solves tau_i(t) = E_i ~ Exp(1) in closed form.
        rows_i, cols_i = np.nonzero(tau_i > 1e-9)
        if rows_i.size == 0:
            return DustBeams(tau, rng_m, refl)
        e_i = self.rng.exponential(1.0, rows_i.size)
        event = e_i < tau_i[rows_i, cols_i]
        rows_i, cols_i, e_i = rows_i[event], cols_i[event], e_i[event]
        arg = np.clip(e_i / amp[rows_i, cols_i] - at0[rows_i, cols_i], -1.0 + 1e-15, 1.0 - 1e-15)
        t_ev = tp[rows_i, cols_i] + math.sqrt(2.0) * s[cols_i] * erfinv(arg)
        first = np.full(n, np.inf)
        np.minimum.at(first, rows_i, t_ev)
        rows = np.flatnonzero(np.isfinite(first))
        if rows.size:
            t_d = np.clip(first[rows], 0.0, t_end[rows])
            w, tpr = weight[rows], tp[rows]
            e_hit = _depth(w, tpr, s, t_d)  # the optical depth in front of the dust echo
            sigma = np.sum(w * np.exp(-(t_d[:, None] - tpr) ** 2 / (2.0 * s[None, :] ** 2)), axis=1)
            cfg = self.cfg
            cloud = math.pi / (2.0 * cfg.lidar_ratio_sr) * (1.0 - np.exp(-2.0 * sigma * cfg.range_cell_m))
            speckle = self.rng.gamma(cfg.speckle_cells, 1.0 / cfg.speckle_cells, rows.size)
            rng_m[rows] = t_d
            refl[rows] = cloud * speckle * np.exp(-2.0 * e_hit)
        return DustBeams(tau, rng_m, refl)


def _depth(weight: FloatArray, tp: FloatArray, s: FloatArray, t_m: FloatArray) -> FloatArray:
    """Optical depth from the sensor to ``t_m`` along each beam: sum of Gaussian line integrals."""
    k = math.sqrt(math.pi / 2.0) * s[None, :]
    inv = 1.0 / (math.sqrt(2.0) * s[None, :])
    out: FloatArray = np.sum(weight * k * (erf((t_m[:, None] - tp) * inv) + erf(tp * inv)), axis=1)
    return out


_FIELDS: weakref.WeakKeyDictionary[Any, DustField] = weakref.WeakKeyDictionary()


def field_of(rig: Any, always: bool = False) -> DustField | None:
    """The dust over a :class:`marted.sim.rig.SimRig`'s arena, one per rig; None when dust is off
    unless ``always`` (a field that never emits still draws the intensity noise)."""
    cfg = rig.config.sim.dust
    if not cfg.enabled and not always:
        return None
    field = _FIELDS.get(rig)
    if field is None:
        field = _FIELDS[rig] = DustField(cfg, rig.config.sim.seed, rig.config.rover.length_m / 2.0)
    return field
