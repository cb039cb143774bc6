"""The dust model (marted.sim.dust): plume density, drift, settling, Beer-Lambert dust echoes."""

from __future__ import annotations

import math
import weakref

import numpy as np
import pytest

from marted.config import Config, SimDustConfig
from marted.sim.dust import DustField, field_of


def dig(field: DustField, x_m: float, y_m: float, t0_s: float, length_s: float, yaw_rad: float = 0.0) -> None:
    t = t0_s
    while t <= t0_s + length_s + 1e-9:
        field.note(t, x_m, y_m, yaw_rad, 0.0, True)
        t += 0.25  # the mission's truth sampler ticks every 0.25 s


def scoop(field: DustField, x_m: float, y_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    return np.array([x_m + field.forward_m * math.cos(yaw_rad), y_m + field.forward_m * math.sin(yaw_rad),
                     field.cfg.plume_height_m])


def test_a_long_dig_reaches_the_configured_density_at_the_scoop_and_nothing_without_digging() -> None:
    cfg = SimDustConfig(enabled=True, density_per_m=1.5)
    field = DustField(cfg, seed=3)
    field.note(0.0, 5.0, 2.0, 0.0, 0.0, False)
    assert field.extinction_per_m(scoop(field, 5.0, 2.0)[None, :], 1.0)[0] == 0.0
    dig(field, 5.0, 2.0, 0.0, 200.0)
    at_scoop = field.extinction_per_m(scoop(field, 5.0, 2.0)[None, :], 200.0)[0]
    assert at_scoop == pytest.approx(1.5, rel=0.05)
    # Denser near the digging rover: 3 m away (against the drift) it is a small fraction.
    upwind = scoop(field, 5.0, 2.0) - 3.0 * field.drift_m_s / np.linalg.norm(field.drift_m_s)
    assert field.extinction_per_m(upwind[None, :], 200.0)[0] < 0.02 * at_scoop


def test_a_puff_drifts_with_the_wind_spreads_and_settles() -> None:
    cfg = SimDustConfig(enabled=True, drift_speed_m_s=0.1, settling_s=20.0, diffusivity_m2_s=0.01)
    field = DustField(cfg, seed=5)
    field.note(0.0, 3.0, 2.0, 0.0, 0.0, True)
    c0, s0, a0 = field.puffs(0.0)
    c1, s1, a1 = field.puffs(30.0)
    assert np.linalg.norm(c1[0] - c0[0]) == pytest.approx(3.0, abs=1e-9)  # 0.1 m/s for 30 s
    assert s1[0] ** 2 == pytest.approx(s0[0] ** 2 + 2 * 0.01 * 30.0)
    # Peak falls with the settling and the growing volume.
    assert a1[0] / a0[0] == pytest.approx(math.exp(-30.0 / 20.0) * (s0[0] / s1[0]) ** 3)


def test_dust_echo_probability_is_beer_lambert_and_echoes_lie_in_front_of_the_surface() -> None:
    cfg = SimDustConfig(enabled=True, density_per_m=1.0)
    field = DustField(cfg, seed=11)
    dig(field, 5.0, 2.0, 0.0, 60.0)
    origin = np.array([3.0, 2.0, cfg.plume_height_m])
    n = 20000
    dirs = np.tile([1.0, 0.0, 0.0], (n, 1))
    wall_m = np.full(n, 6.0)
    beams = field.beams(origin, dirs, wall_m, 60.0)
    tau = beams.tau_surface[0]
    # tau is the line integral of the extinction: check it by quadrature (the beams leave out
    # puffs beyond 4 sigma of the beam, well under 1 % of it).
    t = np.linspace(0.0, 6.0, 4001)
    sigma = field.extinction_per_m(origin + t[:, None] * dirs[0], 60.0)
    assert tau == pytest.approx(float(np.trapezoid(sigma, t)), rel=1e-2)
    p = 1.0 - math.exp(-tau)
    got = np.isfinite(beams.dust_range_m).mean()
    assert abs(got - p) < 4.0 * math.sqrt(p * (1 - p) / n)
    r = beams.dust_range_m[np.isfinite(beams.dust_range_m)]
    assert np.all((r >= 0.0) & (r <= 6.0))
    # The median echo lies where half the interacting pulses have met dust: tau(t) = -ln(1 - p/2).
    t_half = t[np.searchsorted(np.cumsum(sigma) * (t[1] - t[0]), -math.log(1 - p / 2))]
    assert float(np.median(r)) == pytest.approx(t_half, abs=0.05)
    # Dust echoes are weak: a volume backscatterer stays below pi / (2 S) (plus speckle).
    refl = beams.dust_reflectance[np.isfinite(beams.dust_range_m)]
    assert np.percentile(refl, 99.9) < math.pi / (2 * cfg.lidar_ratio_sr)


def test_same_seed_and_history_same_dust_and_off_means_no_field() -> None:
    cfg = SimDustConfig(enabled=True)
    runs = []
    for _ in range(2):
        field = DustField(cfg, seed=42)
        dig(field, 4.0, 1.5, 0.0, 20.0)
        dirs = np.tile([1.0, 0.0, 0.0], (50, 1))
        runs.append(field.beams(np.array([2.0, 1.5, 0.3]), dirs, np.full(50, 5.0), 21.0))
    np.testing.assert_array_equal(runs[0].dust_range_m, runs[1].dust_range_m)
    other = DustField(cfg, seed=43)
    assert not np.allclose(other.drift_m_s, DustField(cfg, seed=42).drift_m_s)

    class Rig:
        def __init__(self, config: Config) -> None:
            self.config = config

    rig = Rig(Config())
    assert field_of(rig) is None
    on = Rig(Config().with_updates(sim={"dust": {"enabled": True}}))
    assert field_of(on) is field_of(on)
    ref = weakref.ref(on)
    del on
    assert ref() is None  # the field does not keep its rig alive


def test_the_dust_config_turns_dust_and_the_multi_echo_stream_on() -> None:
    from pathlib import Path

    from marted.config import load

    config = load(Path(__file__).resolve().parents[3] / "configs" / "sim-dust.toml")
    assert config.sim.dust.enabled and config.sim.dust.density_per_m > 0
    assert config.lidar.stream_command == "NE" and config.lidar.echo == "surface"
    assert not Config().sim.dust.enabled  # off unless asked for
