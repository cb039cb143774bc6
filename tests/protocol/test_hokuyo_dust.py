"""Digging dust through the SCIP emulator: the simulator's echoes reach the real client as sent."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import numpy as np
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.hokuyo.client import HokuyoLidar
from marted.drivers.hokuyo.emulator import ScipEmulator, SimScanRecord, SimScanSource, encode_scan_payload
from marted.drivers.hokuyo.scan_source import echoes_to_wire
from marted.messages import LidarScan, RangeCode
from marted.perception.echo import EchoFilter
from marted.sim.dust import field_of
from marted.sim.rig import SimRig

DUST = {"dust": {"enabled": True, "density_per_m": 1.5}}


def dusty_rig(clock: LoopClock, stream: str = "NE", dust: bool = True) -> SimRig:
    """A rig whose rover has dug for 6 s up to now (its scoop in front of the LIDAR)."""
    config = Config().with_updates(sim=DUST if dust else {}, lidar={"stream_command": stream})
    rig = SimRig.from_config(config, clock)
    field = field_of(rig)
    if field is not None:
        s = rig.truth()
        now = clock.now_s()
        for k in range(13):
            field.note(now - 6.0 + 0.5 * k, s.x_m, s.y_m, s.yaw_rad, float(rig.world.height_at(s.x_m, s.y_m)),
                       True)
    return rig


@contextlib.asynccontextmanager
async def serving(source: SimScanSource, stream: str, start_stream: bool = True
                  ) -> AsyncIterator[tuple[ScipEmulator, HokuyoLidar]]:
    clock = LoopClock(asyncio.get_running_loop())
    emulator = ScipEmulator(source, clock)
    _, port = await emulator.start()
    lidar = HokuyoLidar(Config().with_updates(lidar={"host": "127.0.0.1", "port": port, "stream_command": stream,
                                                     "silence_timeout_ms": 500}), clock)
    try:
        await lidar.start(stream=start_stream)
        yield emulator, lidar
    finally:
        await lidar.stop()
        await emulator.stop()


def record_of(emulator: ScipEmulator, source: SimScanSource, scan: LidarScan) -> SimScanRecord:
    return {emulator.counter_ms(r.t_ms): r for r in source.history}[scan.device_t_ms]


def wire_echo_mm(rec: SimScanRecord) -> np.ndarray:
    assert rec.echoes is not None
    mm = rec.echoes.distances_mm.astype(np.int64)
    mm[:, 0] = np.where(mm[:, 0] >= 23, mm[:, 0], 0)
    return mm


async def test_streamed_dust_echoes_arrive_through_the_client_as_simulated() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    rig = dusty_rig(clock)
    source = SimScanSource(rig, history=200)
    assert source.echoes
    source.scan_at(clock.now_s())  # compile and build the scene before the clock matters
    async with serving(source, "NE") as (emulator, lidar):
        scans = [await lidar.scan() for _ in range(40)]
        assert lidar.stats.checksum_errors == 0 and lidar.stats.disconnects == 0
    dust_sent = dust_decoded = 0
    for scan in scans:
        rec = record_of(emulator, source, scan)
        assert scan.echo_ranges_m is not None and scan.echo_intensities is not None
        assert scan.intensities is not None and rec.echoes is not None and rec.echo_is_dust is not None
        decoded_mm = np.where(np.isfinite(scan.echo_ranges_m), np.rint(scan.echo_ranges_m * 1000.0), 0)
        np.testing.assert_array_equal(decoded_mm.astype(np.int64), wire_echo_mm(rec))
        np.testing.assert_array_equal(scan.echo_intensities, rec.echoes.intensities)
        np.testing.assert_array_equal(scan.intensities, rec.echoes.intensities[:, 0])
        # The first echo is what the sensor reports first: the dust where the beam met it.
        dust_first = rec.echo_is_dust[:, 0]
        assert np.all(scan.codes[dust_first] == RangeCode.VALID)
        # Against the simulator's own metres: the wire carries whole mm.
        valid = rec.codes == RangeCode.VALID
        assert np.max(np.abs(scan.ranges_m[valid] - rec.ranges_m[valid])) <= 0.0005 + 1e-9
        dust_sent += rec.dust_echoes
        dust_decoded += int(np.count_nonzero(np.isfinite(scan.echo_ranges_m) & rec.echo_is_dust))
    assert dust_sent >= 200, f"only {dust_sent} dust echoes in 40 scans: the scoop's cloud is missing"
    assert dust_decoded == dust_sent


async def test_the_daemons_echo_filter_rejects_the_dust_the_client_decodes() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    rig = dusty_rig(clock)
    source = SimScanSource(rig, history=200)
    source.scan_at(clock.now_s())
    async with serving(source, "NE") as (emulator, lidar):
        scans = [await lidar.scan() for _ in range(40)]
    echo_filter = EchoFilter(rig.config.lidar)
    dust_first = kept_dust = surface_lost = surfaces = 0
    worst_m = 0.0
    for scan in scans:
        rec = record_of(emulator, source, scan)
        assert rec.echo_is_dust is not None and rec.echoes is not None
        out = echo_filter(scan)
        is_dust = rec.echo_is_dust[:, 0]
        dust_first += int(np.count_nonzero(is_dust))
        kept_dust += int(np.count_nonzero(is_dust & out.valid & (np.abs(out.ranges_m - scan.ranges_m) < 1e-9)))
        # The surface echo of each step (truth: the first echo not from dust).
        col = np.where(is_dust, 1, 0)
        surface_m = np.where(rec.echoes.distances_mm[np.arange(col.size), col] >= 23,
                             rec.echoes.distances_mm[np.arange(col.size), col] * 1e-3, np.nan)
        has_surface = np.isfinite(surface_m)
        surfaces += int(np.count_nonzero(has_surface))
        surface_lost += int(np.count_nonzero(has_surface & ~out.valid))
        both = has_surface & out.valid
        worst_m = max(worst_m, float(np.max(np.abs(out.ranges_m[both] - surface_m[both]), initial=0.0)))
    assert dust_first >= 100
    assert echo_filter.seen >= dust_first and echo_filter.rejected >= 0.98 * dust_first
    assert kept_dust <= 0.02 * dust_first, f"{kept_dust} of {dust_first} dust first echoes kept"
    assert surface_lost <= 0.02 * surfaces, f"{surface_lost} of {surfaces} surface echoes dropped"
    assert worst_m <= 0.0005 + 1e-9  # a step keeps its surface echo as sent (whole mm)


@pytest.mark.parametrize("code", ["GD", "GE", "HD", "HE"])
async def test_single_scans_carry_the_first_echo_or_every_echo(code: str) -> None:
    clock = LoopClock(asyncio.get_running_loop())
    rig = dusty_rig(clock, stream="MD")
    source = SimScanSource(rig, history=40)
    assert source.echoes  # dust on: the source measures every echo whatever the stream
    source.scan_at(clock.now_s())
    async with serving(source, "MD", start_stream=False) as (emulator, lidar):
        scan = await lidar.get_scan(code)
    rec = record_of(emulator, source, scan)
    assert rec.echoes is not None and rec.echo_is_dust is not None and rec.dust_echoes > 0
    first_mm = np.where(scan.valid, np.rint(scan.ranges_m * 1000.0), 0).astype(np.int64)
    np.testing.assert_array_equal(first_mm, wire_echo_mm(rec)[:, 0])
    dust_first = rec.echo_is_dust[:, 0]
    assert np.all(scan.valid[dust_first])
    if code in ("GE", "HE"):
        assert scan.intensities is not None
        np.testing.assert_array_equal(scan.intensities, rec.echoes.intensities[:, 0])
    else:
        assert scan.intensities is None
    if code in ("HD", "HE"):
        assert scan.echo_ranges_m is not None
        assert int(np.count_nonzero(np.isfinite(scan.echo_ranges_m) & rec.echo_is_dust)) == rec.dust_echoes
    else:
        assert scan.echo_ranges_m is None


async def test_without_dust_or_echo_stream_the_source_casts_distances_only() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    rig = dusty_rig(clock, stream="MD", dust=False)
    source = SimScanSource(rig)
    assert not source.echoes
    rec = source.scan_at(clock.now_s())
    assert rec.echoes is None and rec.dust_echoes == 0
    assert SimScanSource(dusty_rig(clock, stream="ME", dust=False)).echoes


def test_echoes_to_wire_keeps_codes_and_whole_mm() -> None:
    ranges = np.array([1.2344, np.nan, 0.5])
    codes = np.array([RangeCode.VALID, RangeCode.NO_OBJECT, RangeCode.VALID], dtype=np.uint8)
    echo_r = np.array([[1.2344, 3.0004, np.nan], [np.nan] * 3, [0.5, np.nan, np.nan]])
    echo_i = np.array([[12.4, 900.6, 0.0], [0.0] * 3, [1e9, 0.0, 0.0]])
    wire = echoes_to_wire(ranges, codes, echo_r, echo_i)
    np.testing.assert_array_equal(wire.distances_mm, [[1234, 3000, 0], [1, 0, 0], [500, 0, 0]])
    np.testing.assert_array_equal(wire.intensities, [[12, 901, 0], [0, 0, 0], [(1 << 18) - 1, 0, 0]])
    payload = encode_scan_payload("HE", wire, 0, 2, 1)
    assert payload.count(b"&") == 1
    with pytest.raises(ValueError, match=r"echoes need shape \(steps, 3\) \(got \(3, 2\) and \(3, 2\)\)"):
        echoes_to_wire(ranges, codes, echo_r[:, :2], echo_i[:, :2])
