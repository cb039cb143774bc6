from __future__ import annotations

from pathlib import Path

import pytest

from marted.config import Config, ConfigError, load

REPO = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("name", ["sim.toml", "rover.toml", "sim-dust.toml"])
def test_shipped_configs_load(name: str) -> None:
    config = load(REPO / "configs" / name)
    assert config.rover.lidar_height_m == pytest.approx(0.35)
    assert config.arena.length_m == pytest.approx(7.38)


def test_every_bad_field_reported_in_one_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[rover]\nlenght_m = 1.0\nwidth_m = -0.7\n"
        "[tasks]\ngimbal_period_ms = 'fast'\n"
        "[backends]\nimu = 'serial'\n"
        "[bogus]\nx = 1\n",
        encoding="utf-8",
    )
    with pytest.raises(ConfigError) as info:
        load(bad)
    problems = info.value.problems
    assert "rover.lenght_m: unknown key" in problems
    assert any(p.startswith("rover.width_m: Input should be greater than 0") for p in problems)
    assert any(p.startswith("tasks.gimbal_period_ms: Input should be a valid number") for p in problems)
    assert any(p.startswith("backends.imu: Input should be 'sim' or 'phidget'") for p in problems)
    assert "bogus: unknown key" in problems
    assert len(problems) == 5
    assert str(info.value).startswith(f"{bad}: 5 problem(s)\n")


def test_nan_and_inf_rejected(tmp_path: Path) -> None:
    bad = tmp_path / "nan.toml"
    bad.write_text("[rover]\nlength_m = nan\nmax_speed_m_s = inf\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load(bad)
    assert "rover.length_m: must be a finite number (got nan)" in info.value.problems
    assert "rover.max_speed_m_s: must be a finite number (got inf)" in info.value.problems


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.toml"
    bad.write_text("[rover\nlength_m = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(bad)
    with pytest.raises(ConfigError, match="cannot read file"):
        load(tmp_path / "absent.toml")


def test_cross_field_checks() -> None:
    with pytest.raises(ConfigError) as info:
        Config().with_updates(arena={"start_zone_end_m": 5.0})
    assert any("start_zone_end_m < obstacle_zone_end_m" in p for p in info.value.problems)
    with pytest.raises(ConfigError):
        Config().with_updates(lidar={"first_step": 900, "last_step": 100})


def test_with_updates_keeps_other_keys() -> None:
    c = Config().with_updates(sim={"lidar": {"dust_dropout": 0.02}})
    assert c.sim.lidar.dust_dropout == pytest.approx(0.02)
    assert c.sim.lidar.range_noise_m == pytest.approx(0.010)


def test_cli_reports_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from marted.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[rover]\nwidth_m = 0\n", encoding="utf-8")
    rc = main(["world", "--seed", "1", "--out", str(tmp_path / "w"), "--config", str(bad)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad config" in err and "rover.width_m" in err


def test_can_status_timeout_range(tmp_path: Path) -> None:
    bad = tmp_path / "can.toml"
    bad.write_text("[can]\nstatus_timeout_ms = 5\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load(bad)
    assert info.value.problems == ["can.status_timeout_ms: Input should be greater than or equal to 10 (got 5)"]
    assert Config().can.status_timeout_ms == 500.0


def test_an_override_names_the_keys_it_changed() -> None:
    with pytest.raises(ConfigError) as info:
        Config().with_updates(mission={"duration_s": -5.0})
    assert info.value.path == "override of mission.duration_s"
    assert info.value.problems == ["mission.duration_s: Input should be greater than 0 (got -5.0)"]


@pytest.mark.parametrize(("text", "problem"), [
    ("[tasks]\ngimbal_period_ms = 1e-6\n", "tasks.gimbal_period_ms: Input should be greater than or equal to 1"),
    ("[perception]\ngrid_resolution_m = 1e-6\n",
     "perception.grid_resolution_m: Input should be greater than or equal to 0.005"),
    ("[arena]\nlength_m = 1e308\n", "arena.length_m: Input should be less than or equal to 20"),
])
def test_sizes_and_periods_are_bounded(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load(path)
    assert info.value.problems == [problem + f" (got {float(text.split('= ')[1])!r})"]


def test_a_config_must_be_utf8_and_a_regular_file(tmp_path: Path) -> None:
    latin = tmp_path / "latin.toml"
    latin.write_bytes("# r\xe9glage\n[rover]\n".encode("latin-1"))
    with pytest.raises(ConfigError) as info:
        load(latin)
    assert info.value.problems == ["not UTF-8 text (byte 0xe9 on line 1; save the file as UTF-8)"]
    with pytest.raises(ConfigError) as info:
        load(tmp_path)
    assert info.value.problems == ["cannot read file: not a regular file"]
