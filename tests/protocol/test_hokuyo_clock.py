"""The emulator as a sensor in time: a scan is on time after any idle, the crystal drifts, replies
jitter, and the client's scan times stay on the true ones through a boot and an RB reboot."""

from __future__ import annotations

import asyncio
import time

import pytest

from marted.bench.lidar_clock import run_clock_check
from marted.clock import LoopClock, ManualClock, run
from marted.config import Config
from marted.drivers.hokuyo.client import HokuyoLidar
from marted.drivers.hokuyo.emulator import ScipEmulator, SimScanSource, SyntheticScanSource

CLOCK_CHECK_S = 150.0  # tools/lidar_clock_check.py runs the full 10 minutes


@pytest.mark.parametrize("drift_ppm", [-50.0, 50.0])
def test_scan_times_follow_a_drifting_jittering_sensor_through_boot_and_reboot(drift_ppm: float) -> None:
    r = run_clock_check(CLOCK_CHECK_S, drift_ppm=drift_ppm, send_delay_ms=(0.5, 0.4), boot_s=2.0, seed=0)
    assert r.reboots == 1 and r.segments == 2  # streamed after the boot and after the reboot
    assert r.boot_waits >= 1 and r.reconnects >= 1
    assert r.scans_received >= 0.95 * CLOCK_CHECK_S / 0.025
    assert r.missing == 0 and r.scans_received <= r.scans_sent
    assert r.protocol_errors == 0 and r.checksum_errors == 0
    assert r.error_p99_ms <= 1.0, r.lines()
    assert abs(r.error_p50_ms) <= 0.5, r.lines()


@pytest.mark.slow
def test_ten_minutes_at_a_slow_crystal_stay_within_a_millisecond() -> None:
    """The issue's figure: 10 minutes, -50 ppm, 0.5 +- 0.4 ms send delay (seed 1, not tuned on)."""
    r = run_clock_check(600.0, drift_ppm=-50.0, send_delay_ms=(0.5, 0.4), boot_s=2.0, seed=1)
    assert r.missing == 0 and r.protocol_errors == 0 and r.checksum_errors == 0
    assert r.error_p99_ms <= 1.0, r.lines()


def test_the_counter_runs_fast_by_the_drift() -> None:
    clock = ManualClock()
    emulator = ScipEmulator(SyntheticScanSource(clock), clock, drift_ppm=50.0)
    # 50 ppm: 30 ms gained over 10 minutes.
    assert emulator.counter_ms(600_000) == 600_030
    assert ScipEmulator(SyntheticScanSource(clock), clock).counter_ms(600_000) == 600_000


@pytest.mark.parametrize("kwargs", [{"drift_ppm": 5000.0}, {"drift_ppm": float("nan")},
                                    {"send_delay_ms": (0.5, 0.6)}, {"send_delay_ms": (-1.0, 0.0)}])
def test_impossible_clock_settings_are_one_clear_error(kwargs: dict[str, object]) -> None:
    clock = ManualClock()
    with pytest.raises(ValueError, match=r"drift_ppm|send_delay_ms"):
        ScipEmulator(SyntheticScanSource(clock), clock, **kwargs)  # type: ignore[arg-type]


def test_gd_after_minutes_of_idle_answers_within_a_scan_period() -> None:
    """The head keeps measuring while nobody asks, so the simulated rover never has minutes of
    physics to catch up inside the loop when a GD finally comes."""
    from marted.sim.rig import SimRig

    async def main() -> tuple[float, float, float]:
        clock = LoopClock(asyncio.get_running_loop())
        source = SimScanSource(SimRig.from_config(Config(), clock))
        emulator = ScipEmulator(source, clock)
        _, port = await emulator.start()
        lidar = HokuyoLidar(Config().with_updates(lidar={"host": "127.0.0.1", "port": port}), clock)
        try:
            await lidar.start(stream=False)
            walls = []
            for idle_s in (0.0, 180.0):
                await asyncio.sleep(idle_s)
                asked_s, wall0 = clock.now_s(), time.monotonic()
                scan = await lidar.get_scan()
                walls.append(time.monotonic() - wall0)
            return walls[0], walls[1], scan.t_s - asked_s
        finally:
            await lidar.stop()
            await emulator.stop()

    first_wall_s, idle_wall_s, late_s = run(main(), virtual=True)
    assert first_wall_s < 0.14 and idle_wall_s < 0.14  # where Hokuyo's own library gives up
    assert 0.0 <= late_s <= 0.026  # the next scan after the request, on the sensor's own time


async def test_a_clock_a_few_ulps_short_of_a_boundary_never_measures_a_scan_twice() -> None:
    clock = ManualClock(346.3999999999749)  # 346.4 s as a sum of 25 ms steps leaves it
    source = SyntheticScanSource(clock)
    t1_ms, _ = await source.next_scan()  # it stands on the 346.4 s boundary: the next one
    t2_ms, _ = await source.next_scan()  # the clock has not moved: still 25 ms on, never the same
    assert (t1_ms, t2_ms) == (346_425, 346_450)
