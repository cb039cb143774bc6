"""HokuyoLidar against the emulator: intensity and echo scans, a booting sensor, a sensor left
streaming or in time-adjust mode by a host that died, and refusals counted as refusals."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator

import numpy as np
import numpy.typing as npt
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.hokuyo.client import HokuyoLidar
from marted.drivers.hokuyo.codec import TIMESTAMP_MODULUS
from marted.drivers.hokuyo.emulator import ScipEmulator, SyntheticScanSource, echo_model
from marted.drivers.hokuyo.link import LidarRefused, SensorNotReady
from marted.messages import LidarScan, RangeCode


def lidar_config(port: int, **extra: object) -> Config:
    return Config().with_updates(lidar={
        "host": "127.0.0.1", "port": port, "connect_timeout_ms": 500, "silence_timeout_ms": 300,
        "reconnect_initial_ms": 20, "reconnect_max_ms": 160, **extra})


class PostsSource:
    """The synthetic room with two posts in it, so some beams meet edges (extra echoes); keeps
    every scan it made by its source time in ms."""

    def __init__(self, inner: SyntheticScanSource) -> None:
        self.inner = inner
        self.sent: dict[int, npt.NDArray[np.uint32]] = {}

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32]]:
        t_ms, values = await self.inner.next_scan()
        v = np.asarray(values, dtype=np.uint32).copy()
        v[300:320] = 800
        v[700:703] = [1200, 600, 2500]
        self.sent[int(t_ms)] = v
        return t_ms, v


def sent_for(source: PostsSource, emulator: ScipEmulator, device_t_ms: int) -> npt.NDArray[np.uint32]:
    base = (device_t_ms - emulator.counter_start_ms) % TIMESTAMP_MODULUS
    now_ms = math.floor(emulator.clock.now_s() * 1000.0)
    return source.sent[base + round((now_ms - base) / TIMESTAMP_MODULUS) * TIMESTAMP_MODULUS]


@contextlib.asynccontextmanager
async def running(boot_s: float = 0.0, **cfg: object) -> AsyncIterator[tuple[ScipEmulator, HokuyoLidar, PostsSource]]:
    clock = LoopClock(asyncio.get_running_loop())
    source = PostsSource(SyntheticScanSource(clock))
    emulator = ScipEmulator(source, clock, boot_s=boot_s)
    _, port = await emulator.start()
    lidar = HokuyoLidar(lidar_config(port, **cfg), clock)
    try:
        yield emulator, lidar, source
    finally:
        await lidar.stop()
        await emulator.stop()


def check_echoes(scan: LidarScan, sent: npt.NDArray[np.uint32], with_intensity: bool) -> None:
    model = echo_model(sent)
    assert scan.echo_ranges_m is not None and scan.echo_ranges_m.shape == (1081, 3)
    want_m = np.where(model.distances_mm >= 23, model.distances_mm * 1e-3, np.nan)
    np.testing.assert_array_equal(scan.echo_ranges_m, want_m)
    np.testing.assert_array_equal(scan.echo_ranges_m[:, 0], scan.ranges_m)
    # Edges of the narrow post at 700-703 always give extra echoes; those of the wide one at
    # 300-320 only while the synthetic room behind it is farther than the post.
    assert (np.isfinite(scan.echo_ranges_m).sum(axis=1) >= 2).sum() >= 2
    # The 600 mm post between a 1200 mm and a 2500 mm surface: three echoes.
    np.testing.assert_array_equal(scan.echo_ranges_m[701], [0.6, 1.2, 2.5])
    if with_intensity:
        assert scan.echo_intensities is not None
        np.testing.assert_array_equal(scan.echo_intensities, model.intensities.astype(np.float64))
    else:
        assert scan.echo_intensities is None


@pytest.mark.parametrize("command", ["ME", "ND", "NE"])
async def test_streams_with_intensity_and_echoes(command: str) -> None:
    async with running(stream_command=command) as (emulator, lidar, source):
        await lidar.start()
        scans = [await lidar.scan() for _ in range(5)]
        assert lidar.stats.protocol_errors == 0 and lidar.stats.refusals == 0
    for scan in scans:
        sent = sent_for(source, emulator, scan.device_t_ms)
        valid = sent >= 23
        np.testing.assert_array_equal(np.rint(scan.ranges_m[valid] * 1000).astype(np.int64), sent[valid])
        if command in ("ME", "NE"):
            assert scan.intensities is not None
            np.testing.assert_array_equal(scan.intensities, echo_model(sent).intensities[:, 0])
            # The near posts return more light than the walls behind them.
            assert scan.intensities[310] > np.median(scan.intensities[valid])
            assert (scan.intensities[scan.codes != RangeCode.VALID] == 0).all()
        else:
            assert scan.intensities is None
        if command == "ME":
            assert scan.echo_ranges_m is None
        else:
            check_echoes(scan, sent, with_intensity=command == "NE")


@pytest.mark.parametrize("code", ["GD", "GS", "GE", "HD", "HE"])
async def test_single_scans_of_every_kind(code: str) -> None:
    async with running() as (emulator, lidar, source):
        await lidar.start(stream=False)
        scan = await lidar.get_scan(code)
    sent = sent_for(source, emulator, scan.device_t_ms)
    valid = sent >= 23
    got_mm = np.rint(scan.ranges_m[valid] * 1000).astype(np.int64)
    np.testing.assert_array_equal(got_mm, np.minimum(sent[valid], 4095) if code == "GS" else sent[valid])
    assert (scan.intensities is not None) == (code in ("GE", "HE"))
    assert (scan.echo_ranges_m is not None) == (code in ("HD", "HE"))
    if scan.intensities is not None:
        np.testing.assert_array_equal(scan.intensities, echo_model(sent).intensities[:, 0])
    if code in ("HD", "HE"):
        check_echoes(scan, sent, with_intensity=code == "HE")


async def test_start_waits_out_a_booting_sensor() -> None:
    async with running(boot_s=0.4) as (emulator, lidar, _source):
        t0 = time.monotonic()
        await lidar.start()
        assert time.monotonic() - t0 >= 0.35
        assert lidar.stats.boot_waits >= 2 and not emulator.booting
        assert (await lidar.scan()).ranges_m.shape == (1081,)


async def test_start_gives_up_on_a_sensor_that_keeps_booting() -> None:
    async with running(boot_s=60.0, boot_timeout_ms=200) as (_emulator, lidar, _source):
        t0 = time.monotonic()
        with pytest.raises(SensorNotReady, match=r"'TM0' refused with status '10'"):
            await lidar.start()
        waited_s = time.monotonic() - t0
        # 20, 40, 80 ms and the rest to the 200 ms deadline: 4 or 5 attempts, no more.
        assert 0.18 <= waited_s < 1.0 and 3 <= lidar.stats.boot_waits <= 6


async def test_a_sensor_left_streaming_is_stopped_before_time_sync() -> None:
    async with running() as (emulator, lidar, _source):
        reader, writer = await asyncio.open_connection("127.0.0.1", emulator.port)
        writer.write(b"ND0000108000000\n")  # a host that starts a stream and dies
        assert await asyncio.wait_for(reader.readuntil(b"\n\n"), 2.0) == b"ND0000108000000\n00P\n\n"
        writer.close()
        await writer.wait_closed()
        await asyncio.sleep(0.05)
        await lidar.start()
        assert lidar.stats.refusals == 0 and lidar.time_sync is not None
        scans = [await lidar.scan() for _ in range(3)]
        assert all(s.echo_ranges_m is None for s in scans)  # our MD stream, not the dead host's ND
        assert emulator.streaming


async def test_a_sensor_left_in_time_adjust_mode() -> None:
    async with running() as (emulator, lidar, _source):
        reader, writer = await asyncio.open_connection("127.0.0.1", emulator.port)
        writer.write(b"TM0\n")
        await asyncio.wait_for(reader.readuntil(b"\n\n"), 2.0)
        writer.close()
        await writer.wait_closed()
        await lidar.start()  # QT refused (10), TM0 answered 02: already adjusting
        assert not emulator.time_adjust and emulator.streaming
        assert (await lidar.scan()).ranges_m.shape == (1081,)


async def test_a_refused_scan_is_a_refusal_not_a_malformed_reply() -> None:
    async with running() as (_emulator, lidar, _source):
        await lidar.start(stream=False)
        lidar._cfg = lidar._cfg.model_copy(update={"first_step": 900, "last_step": 100})
        with pytest.raises(LidarRefused, match=r"'GD0900010000' refused with status '05'") as err:
            await lidar.get_scan()
        assert err.value.status == "05" and err.value.command == "GD0900010000"
        assert lidar.stats.refusals == 1 and lidar.stats.protocol_errors == 0
        with pytest.raises(ValueError, match="get_scan takes one of"):
            await lidar.get_scan("MD")
