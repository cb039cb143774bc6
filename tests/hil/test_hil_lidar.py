"""The Hokuyo client against a real UTM-30LX-EW: ``pytest tests/hil --hil --hil-lidar HOST:PORT``.

The same checks as the emulator tests where a real sensor allows them (it cannot be told to
corrupt a sum char or to stall); the sensor should see a room, not open sky.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator

import numpy as np
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.hokuyo.client import HokuyoLidar
from marted.drivers.hokuyo.codec import TIMESTAMP_MODULUS
from marted.errors import DeviceError
from marted.hal import Lidar
from marted.messages import RangeCode

pytestmark = pytest.mark.hil


@pytest.fixture
def lidar_config(request: pytest.FixtureRequest) -> Config:
    address = str(request.config.getoption("--hil-lidar"))
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        pytest.fail(f"--hil-lidar needs HOST:PORT (got {address!r})")
    return Config().with_updates(lidar={"host": host, "port": int(port), "connect_timeout_ms": 3000,
                                        "silence_timeout_ms": 1000, "reconnect_initial_ms": 100})


@pytest.fixture
async def lidar(lidar_config: Config) -> AsyncIterator[HokuyoLidar]:
    device = HokuyoLidar(lidar_config, LoopClock(asyncio.get_running_loop()))
    await device.start(stream=False)
    try:
        yield device
    finally:
        await device.stop()


def _check_scan(scan_ranges_m: np.ndarray, codes: np.ndarray) -> None:
    assert scan_ranges_m.shape == (1081,) and codes.shape == (1081,)
    valid = codes == RangeCode.VALID
    assert valid.mean() > 0.5, "fewer than half of the steps have a distance: is the sensor in a room?"
    assert np.all(scan_ranges_m[valid] >= 0.023) and np.all(scan_ranges_m[valid] <= 60.0)
    assert np.isnan(scan_ranges_m[~valid]).all()
    assert set(np.unique(codes).tolist()) <= {0, 1, 2, 3, 4, 5}


async def test_hil_identify_and_time_sync(lidar: HokuyoLidar) -> None:
    assert isinstance(lidar, Lidar)
    info = lidar.info
    assert info is not None and info.model.startswith("UTM-30LX")
    assert info.parameters["AMIN"] == "0" and info.parameters["AMAX"] == "1080"
    assert info.parameters["ARES"] == "1440" and info.parameters["AFRT"] == "540"
    assert info.version["PROT"].startswith("SCIP 2.0") and info.serial
    sync = await lidar.sync_time(samples=10)
    assert sync.round_trip_s < 0.05, "a round trip over 50 ms: check the network"


async def test_hil_stream_100_scans(lidar: HokuyoLidar) -> None:
    await lidar.start_streaming()
    scans = [await lidar.scan() for _ in range(100)]
    for scan in scans:
        _check_scan(scan.ranges_m, scan.codes)
        assert scan.angle_min_rad == pytest.approx(-0.75 * math.pi)
    steps_ms = np.diff([s.device_t_ms for s in scans]) % TIMESTAMP_MODULUS
    # 40 Hz: successive stamps 25 ms apart (a late consumer may skip whole scans).
    assert np.all(np.abs(steps_ms / 25.0 - np.rint(steps_ms / 25.0)) < 0.2)
    dt = np.diff([s.t_s for s in scans])
    assert np.all(dt > 0.0)
    assert np.all(np.abs(dt - steps_ms * 1e-3) < 0.003), "host times do not follow the sensor counter"
    assert lidar.stats.checksum_errors == 0 and lidar.stats.protocol_errors == 0


async def test_hil_gd_and_qt_while_streaming(lidar: HokuyoLidar) -> None:
    scan = await lidar.get_scan()
    _check_scan(scan.ranges_m, scan.codes)
    await lidar.start_streaming()
    for _ in range(5):
        await lidar.scan()
    await lidar.stop_streaming()
    await asyncio.sleep(0.05)
    while not lidar._scans.empty():
        await lidar.scan()
    received = lidar.stats.scans
    await asyncio.sleep(0.2)
    assert lidar.stats.scans == received, "scans kept coming after QT"
    with pytest.raises(DeviceError, match="not streaming"):
        await lidar.scan()


async def test_hil_reconnect_after_the_link_drops(lidar: HokuyoLidar) -> None:
    await lidar.start_streaming()
    await lidar.scan()
    link = lidar._link
    assert link is not None
    await link.close()  # the host side of a pulled cable
    got = 0
    for _ in range(100):
        try:
            await lidar.scan()
            got += 1
        except DeviceError:
            continue
        if got >= 5 and lidar.stats.reconnects >= 1:
            break
    assert lidar.stats.reconnects == 1 and got >= 5
