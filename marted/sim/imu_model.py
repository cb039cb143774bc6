"""The simulated Phidgets 1044 PhidgetSpatial Precision: gyro and accelerometer samples.

The model turns the true motion of the body (attitude, body rates, linear acceleration) into
what the device reports, in the device's own units and signs (hardware.md section 4):

The model in full, with what it leaves out: ``docs/simulator.md``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from marted.config import SimImuConfig
from marted.messages import ImuSample

FloatArray = npt.NDArray[np.float64]

# Phidgets 1044 precision ranges (hardware.md section 4).
GYRO_RANGE_DPS = np.array([400.0, 400.0, 300.0])
ACCEL_RANGE_G = 2.0
_RAD_TO_DEG = 180.0 / math.pi
# Standard gravity; the accelerometer is calibrated in units of it.
G0_M_S2 = 9.80665


class ImuModel:
    """Deterministic given its generator: the same inputs in the same order give the same samples."""

    def __init__(self, cfg: SimImuConfig, rng: np.random.Generator, data_interval_ms: int = 16,
                 device_epoch_s: float = 0.0) -> None:
        if data_interval_ms <= 0:
            raise ValueError(f"data_interval_ms must be positive (got {data_interval_ms})")
        self.cfg = cfg
        self.data_interval_ms = int(data_interval_ms)
        self.device_epoch_s = float(device_epoch_s)
        self._rng = rng
        # Power-on bias: what the device reports on a still rover before any zeroing.
        self.true_bias_dps: FloatArray = rng.normal(0.0, cfg.gyro_unzeroed_bias_dps, 3)
        self._last_t_s: float | None = None
        self._last_rate_dps: FloatArray = np.zeros(3)
        self._zeroed_at_s: float | None = None
        self._startup_amp_dps: FloatArray = np.zeros(3)
        self._startup_phase_rad: FloatArray = np.zeros(3)
        self._new_startup_drift()

    def _new_startup_drift(self) -> None:
        self._startup_amp_dps = self._rng.normal(0.0, self.cfg.startup_drift_dps, 3)
        self._startup_phase_rad = self._rng.uniform(0.0, 2.0 * math.pi, 3)

    def startup_drift_dps(self, t_s: float) -> FloatArray:
        """The extra drift of the unstable phase after power-on or zeroing (0 when disabled)."""
        if not self.cfg.startup_drift:
            return np.zeros(3)
        t0 = self._zeroed_at_s if self._zeroed_at_s is not None else self.device_epoch_s
        s = (t_s - t0) / self.cfg.startup_drift_s
        if s < 0.0 or s >= 1.0:
            return np.zeros(3)
        # Changes direction once or twice and fades out: the thesis could not predict its sign.
        return self._startup_amp_dps * (1.0 - s) * np.cos(2.0 * math.pi * s + self._startup_phase_rad)

    def sample(self, t_s: float, R_body_to_arena: FloatArray, omega_body_rad_s: FloatArray,
               lin_accel_arena_m_s2: FloatArray) -> ImuSample:
        """One sample at ``t_s`` (samples must come in time order)."""
        cfg = self.cfg
        dt_s = self.data_interval_ms * 1e-3 if self._last_t_s is None else t_s - self._last_t_s
        if not math.isfinite(t_s) or dt_s < 0.0:
            raise ValueError(f"IMU sample times must be finite and increasing (got {t_s} after {self._last_t_s})")
        self._last_t_s = t_s
        z = self._rng.standard_normal(9)
        # Random walk: variance grows linearly with time (sigma gyro_bias_walk_dps after 1 s).
        self.true_bias_dps = self.true_bias_dps + cfg.gyro_bias_walk_dps * math.sqrt(dt_s) * z[0:3]
        rate_dps = np.asarray(omega_body_rad_s, dtype=np.float64) * _RAD_TO_DEG
        self._last_rate_dps = rate_dps
        gyro = rate_dps + self.true_bias_dps + cfg.gyro_noise_dps * z[3:6]
        if cfg.startup_drift:
            gyro = gyro + self.startup_drift_dps(t_s)
        R = np.asarray(R_body_to_arena, dtype=np.float64)
        a = np.asarray(lin_accel_arena_m_s2, dtype=np.float64)
        # Reading = R^T (g_vec - a) / g0 with g_vec = (0, 0, -g0): the gravity direction (module doc).
        down = np.array([-a[0] / G0_M_S2, -a[1] / G0_M_S2, -1.0 - a[2] / G0_M_S2])
        accel = R.T @ down + cfg.accel_noise_g * z[6:9]
        gyro = np.clip(gyro, -GYRO_RANGE_DPS, GYRO_RANGE_DPS)
        accel = np.clip(accel, -ACCEL_RANGE_G, ACCEL_RANGE_G)
        device_t_ms = round((t_s - self.device_epoch_s) * 1000.0, 3)
        return ImuSample(
            t_s=t_s,
            device_t_ms=device_t_ms,
            accel_g=(float(accel[0]), float(accel[1]), float(accel[2])),
            gyro_dps=(float(gyro[0]), float(gyro[1]), float(gyro[2])),
        )

    def zero_gyro(self) -> None:
        """The device's zeroing: the bias becomes a small residual.

        The device averages its own readings while zeroing, so a body that turns meanwhile has
        its rate taken for bias: the new bias is the residual minus the last true rate.
        """
        residual = self._rng.normal(0.0, self.cfg.gyro_bias_dps, 3)
        self.true_bias_dps = residual - self._last_rate_dps
        self._zeroed_at_s = self._last_t_s if self._last_t_s is not None else self.device_epoch_s
        self._new_startup_drift()

    def power_cycle(self, t_s: float) -> None:
        """A detach and re-attach: timestamps restart and the bias is a fresh power-on bias."""
        self.device_epoch_s = t_s
        self._last_t_s = None
        self._zeroed_at_s = None
        self.true_bias_dps = self._rng.normal(0.0, self.cfg.gyro_unzeroed_bias_dps, 3)
        self._new_startup_drift()
