"""Attitude on the simulator: the 600 s drive campaign (3 seeds here, 20 in tools/), zero-gyro.

Each seed's drive runs twice on the same IMU samples: the IMU alone, and with the forward speed
of wheel odometry as AHRS input (50 ms updates held, slip U(0, 0.05)), as the daemon runs it.

The full 20-seed campaign: ``python tools/attitude_campaign.py`` (figures in its output).
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from marted import cli, hal
from marted.attitude import drive_profile
from marted.attitude.zeroing import RoverMoving
from marted.bench import attitude_campaign as campaign
from marted.clock import LoopClock, run
from marted.commands.zero_gyro import zero_and_save
from marted.config import Config
from marted.messages import DriveCommand, ImuSample
from marted.sim.backends import factories
from marted.sim.rig import SimRig
from marted.sim.world import World
from marted.zeroing import ImuZeroingIo, run_zeroing

DEG = math.pi / 180.0
START = {"x_m": 0.8, "y_m": 1.89, "yaw_deg": 0.0}


@functools.cache
def _drive(seed: int) -> tuple[drive_profile.DriveProfile, list[ImuSample]]:
    config = Config()
    still_start_s = config.attitude.zeroing_window_s + config.sim.imu.zero_duration_ms / 1000.0
    profile = drive_profile.generate(seed, 600.0, config.imu.data_interval_ms / 1000.0, still_start_s)
    return profile, campaign.simulate_samples(profile, config, seed + 7919)


@pytest.mark.parametrize("with_speed", [False, True], ids=["imu_only", "with_speed"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_600s_drive_roll_pitch_and_scan_plane(seed: int, with_speed: bool) -> None:
    profile, samples = _drive(seed)
    result = campaign.run_drive(seed, Config(), "fused", 600.0, with_sass=True, profile=profile, samples=samples,
                                with_speed=with_speed)
    s = result.summary()
    assert result.t_s[-1] - result.t_s[0] > 590.0 and result.moving_fraction > 0.8
    assert s["roll_rms_deg"] <= 0.1 and s["pitch_rms_deg"] <= 0.1, s
    assert s["roll_max_deg"] <= 0.3 and s["pitch_max_deg"] <= 0.3, s
    assert s["scan_tilt_p99_deg"] <= 0.5, s
    # The thesis requirement (1.07 deg) holds at every instant but bump transients.
    assert np.mean(result.scan_tilt_rad > 1.07 * DEG) < 0.002
    if with_speed:
        # Removing the centripetal acceleration lifts the IMU-only roll floor of long arcs.
        assert s["roll_rms_deg"] <= 0.03 and s["roll_max_deg"] <= 0.15, s


def test_thesis_mode_fails_the_same_drive() -> None:
    result = campaign.run_drive(0, Config(), "thesis", 600.0, with_sass=False)
    assert result.first_exceed_s(1.07 * DEG) is not None
    assert result.summary()["pitch_max_deg"] > 1.07


def _config(tmp_path: Path) -> Config:
    return Config().with_updates(sim={"start": START}, paths={"state_dir": str(tmp_path / "state")})


def test_zero_gyro_on_a_3_by_5_degree_plane(tmp_path: Path) -> None:
    config = _config(tmp_path)

    async def main() -> tuple[dict[str, object], tuple[float, float]]:
        clock = LoopClock(asyncio.get_running_loop())
        rig = SimRig.from_config(config, clock, World.plane(config, 3 * DEG, 5 * DEG))
        report = await zero_and_save(config, rig=rig)
        truth = rig.truth()
        return report, (truth.roll_rad, truth.pitch_rad)

    report, (roll, pitch) = run(main(), virtual=True)
    assert math.degrees(roll) == pytest.approx(3.0, abs=1e-6) and math.degrees(pitch) == pytest.approx(5.0, abs=1e-6)
    assert report["roll_deg"] == pytest.approx(3.0, abs=0.05)
    assert report["pitch_deg"] == pytest.approx(5.0, abs=0.05)
    saved = json.loads(Path(str(report["calibration"])).read_text())
    assert saved["roll_deg"] == pytest.approx(3.0, abs=0.05) and saved["device_zeroed"] is True
    # After the device zeroing, the residual bias is small and measured.
    assert max(abs(v) for v in saved["gyro_bias_dps"]) < 0.3


def test_zero_gyro_refuses_while_the_rover_drives(tmp_path: Path) -> None:
    config = _config(tmp_path)

    async def main() -> str:
        clock = LoopClock(asyncio.get_running_loop())
        rig = SimRig.from_config(config, clock, World.generate(config, 3))
        devices = hal.open_devices(config, clock, {"sim": factories(rig)})
        await devices.imu.start()
        await devices.drive.start()

        async def drive() -> None:
            while True:  # fresh commands keep the deadman from stopping the wheels
                await devices.drive.send(DriveCommand(clock.now_s(), 0.25, 0.3))
                await asyncio.sleep(0.1)

        task = asyncio.create_task(drive())
        try:
            await asyncio.sleep(0.5)
            with pytest.raises(RoverMoving) as info:
                await run_zeroing(ImuZeroingIo(devices.imu, clock), config.attitude, attempts=2, retry_s=1.0)
            return str(info.value)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await devices.drive.stop()
            await devices.imu.stop()

    message = run(main(), virtual=True)
    assert message.startswith("rover is not still, refusing to zero: ") and message.endswith(" (tried 2 times)")
    assert not (tmp_path / "state" / "calibration.json").exists()


def test_zero_gyro_cli_on_the_simulator(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = tmp_path / "sim.toml"
    toml.write_text(f'[paths]\nstate_dir = "{tmp_path / "state"}"\n'
                    '[sim.start]\nx_m = 0.8\ny_m = 1.89\nyaw_deg = 0.0\n')
    assert cli.main(["zero-gyro", "--config", str(toml)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] >= 180 and abs(report["gravity_norm_g"] - 1.0) < 1e-3
    assert Path(report["calibration"]).is_file()
    assert cli.main(["zero-gyro", "--config", str(toml), "--no-write"]) == 0
    assert json.loads(capsys.readouterr().out)["calibration"] is None
