"""The real HokuyoLidar client against the SCIP 2.0 emulator over loopback TCP."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from marted.clock import Clock, LoopClock, ManualClock
from marted.config import Config
from marted.drivers.hokuyo.client import HokuyoLidar
from marted.drivers.hokuyo.codec import TIMESTAMP_MODULUS
from marted.drivers.hokuyo.emulator import (
    PP_REPLY,
    ScanSource,
    ScipEmulator,
    SimScanSource,
    SyntheticScanSource,
)
from marted.errors import DeviceDetached, DeviceError, DeviceNotFound, DeviceTimeout
from marted.hal import Lidar
from marted.messages import LidarScan, RangeCode

SILENCE_MS = 300


def lidar_config(port: int, **extra: object) -> Config:
    return Config().with_updates(lidar={
        "host": "127.0.0.1", "port": port, "connect_timeout_ms": 500, "silence_timeout_ms": SILENCE_MS,
        "reconnect_initial_ms": 20, "reconnect_max_ms": 160, **extra})


class RecordingSource:
    """Wraps a source and keeps what it produced, keyed by the time it reported."""

    def __init__(self, inner: ScanSource) -> None:
        self.inner = inner
        self.sent: dict[int, npt.NDArray[np.uint32]] = {}

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32]]:
        t_ms, values = await self.inner.next_scan()
        self.sent[int(t_ms)] = np.asarray(values, dtype=np.uint32)
        return t_ms, np.asarray(values, dtype=np.uint32)


def counter_near_wrap(clock: Clock, ms_before_wrap: int) -> int:
    """An emulator counter start that makes the 24-bit counter wrap ``ms_before_wrap`` from now."""
    return (TIMESTAMP_MODULUS - ms_before_wrap - math.floor(clock.now_s() * 1000)) % TIMESTAMP_MODULUS


@contextlib.asynccontextmanager
async def running(source: ScanSource, counter_start_ms: int = 0, start: bool = True, stream: bool = True,
                  **cfg: object) -> AsyncIterator[tuple[ScipEmulator, HokuyoLidar]]:
    clock = LoopClock(asyncio.get_running_loop())
    emulator = ScipEmulator(source, clock, counter_start_ms=counter_start_ms)
    _, port = await emulator.start()
    lidar = HokuyoLidar(lidar_config(port, **cfg), clock)
    try:
        if start:
            await lidar.start(stream=stream)
        yield emulator, lidar
    finally:
        await lidar.stop()
        await emulator.stop()


def check_against_source(scan: LidarScan, sent_mm: npt.NDArray[np.uint32]) -> None:
    """The decoded scan is exactly what the emulator put on the wire."""
    valid = sent_mm >= 23
    assert np.array_equal(scan.codes == RangeCode.VALID, valid)
    np.testing.assert_array_equal(np.rint(scan.ranges_m[valid] * 1000.0).astype(np.int64), sent_mm[valid])
    assert np.isnan(scan.ranges_m[~valid]).all()
    errors = np.where((sent_mm >= 1) & (sent_mm <= 5), sent_mm, RangeCode.OTHER)
    np.testing.assert_array_equal(scan.codes[~valid], errors[~valid])


def source_ms(emulator: ScipEmulator, device_t_ms: int) -> int:
    """The source time of a scan from its 24-bit stamp: the one congruent to it nearest to now.

    The source times are the loop's monotonic milliseconds, which pass 2^24 (4.66 h of uptime)
    and more on a machine that has been up a while, so the stamp alone fixes them only modulo 2^24.
    """
    base = (device_t_ms - emulator.counter_start_ms) % TIMESTAMP_MODULUS
    now_ms = math.floor(emulator.clock.now_s() * 1000.0)
    return base + round((now_ms - base) / TIMESTAMP_MODULUS) * TIMESTAMP_MODULUS


async def scans_until(lidar: HokuyoLidar, n: int, timeout_s: float = 5.0) -> list[LidarScan]:
    """``n`` scans, riding over the errors of a link that is being re-opened."""
    out: list[LidarScan] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        assert time.monotonic() < deadline, f"only {len(out)} of {n} scans within {timeout_s} s"
        try:
            out.append(await lidar.scan())
        except DeviceError:
            continue
    return out


class FixedSource:
    """The hardware.md MD example: steps 540..542 at 1000, 1001, 5432 mm, time 123456 ms."""

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32]]:
        await asyncio.sleep(0.025)
        values = np.full(1081, 5000, dtype=np.uint32)
        values[540:543] = [1000, 1001, 5432]
        return 123456, values


class RawLink:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def ask(self, command: bytes, replies: int = 1) -> bytes:
        self.writer.write(command)
        out = b""
        for _ in range(replies):
            out += await asyncio.wait_for(self.reader.readuntil(b"\n\n"), 2.0)
        return out


# -- the emulator's bytes ----------------------------------------------------------------------


async def test_emulator_bytes_follow_hardware_md_examples() -> None:
    clock = ManualClock(123.4564)  # the counter reads 123456 ms, as in the TM1 example
    emulator = ScipEmulator(FixedSource(), clock)
    _, port = await emulator.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    link = RawLink(reader, writer)
    try:
        assert await link.ask(b"PP\n") == PP_REPLY
        assert await link.ask(b"TM0\n") == b"TM0\n00P\n\n"
        assert await link.ask(b"TM1\n") == b"TM1\n00P\n0N90W\n\n"
        assert await link.ask(b"TM2\n") == b"TM2\n00P\n\n"
        assert await link.ask(b"MD0540054200001\n", replies=2) == (
            b"MD0540054200001\n00P\n\n" b"MD0540054200000\n99b\n0N90W\n0?X0?Y1Dh\\\n\n")
        # A finite MD ends in the standby state: the laser is off again.
        assert await link.ask(b"GD0540054200\n") == b"GD0540054200\n10Q\n\n"
        assert await link.ask(b"BM\n") == b"BM\n00P\n\n"
        assert await link.ask(b"GD0540054200\n") == b"GD0540054200\n00P\n0N90W\n0?X0?Y1Dh\\\n\n"
        assert await link.ask(b"QT\n") == b"QT\n00P\n\n"
        # Error statuses.
        assert await link.ask(b"XX\n") == b"XX\n0Ee\n\n"
        assert await link.ask(b"GD0000108000\n") == b"GD0000108000\n10Q\n\n"  # laser off
        assert await link.ask(b"TM1\n") == b"TM1\n04T\n\n"  # not in adjust mode
        assert await link.ask(b"TM2\n") == b"TM2\n03S\n\n"
        assert await link.ask(b"TM7\n") == b"TM7\n01Q\n\n"
        assert await link.ask(b"MD0000200000000\n") == b"MD0000200000000\n04T\n\n"
        assert await link.ask(b"MD0100005000000\n") == b"MD0100005000000\n05U\n\n"
        assert await link.ask(b"MDx000108000000\n") == b"MDx000108000000\n01Q\n\n"
        assert await link.ask(b"MD00001080000x0\n") == b"MD00001080000x0\n07W\n\n"
        assert await link.ask(b"MD0000108000\n") == b"MD0000108000\n06V\n\n"
        assert await link.ask(b"MD000010800\n") == b"MD000010800\n03S\n\n"
        assert await link.ask(b"VVX\n") == b"VVX\n0Cc\n\n"
        assert await link.ask(b"BM\r\n") == b"BM\n00P\n\n"  # CRLF accepted
        assert await link.ask(b"BM\r") == b"BM\n02R\n\n"  # already on
        reply = await link.ask(b"VV;tag1\n")
        assert reply.startswith(b"VV;tag1\n00P\nVEND:Hokuyo Automatic Co.,Ltd.;")
        assert b"PROD:SOKUIKI Sensor TOP-URG UTM-30LX-EW;" in reply
        assert await link.ask(b"RS\n") == b"RS\n00P\n\n"
        assert not emulator.laser_on
    finally:
        writer.close()
        await writer.wait_closed()
        await emulator.stop()


# -- identify, time sync, streaming ------------------------------------------------------------


async def test_identify_and_time_sync() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    start = counter_near_wrap(clock, 2000)
    async with running(SyntheticScanSource(clock), counter_start_ms=start, stream=False) as (emulator, lidar):
        assert isinstance(lidar, Lidar)
        info = lidar.info
        assert info is not None
        assert info.model == "UTM-30LX-EW"
        assert dict(info.parameters) == {"MODL": "UTM-30LX-EW", "DMIN": "23", "DMAX": "60000", "ARES": "1440",
                                         "AMIN": "0", "AMAX": "1080", "AFRT": "540", "SCAN": "2400"}
        assert "UTM-30LX-EW" in info.version["PROD"] and info.version["PROT"] == "SCIP 2.0"
        assert info.state["LASR"] == "OFF" and info.scan_period_s == pytest.approx(0.025)
        sync = await lidar.sync_time(samples=8)
        assert sync.samples == 8 and 0 < sync.round_trip_s < 0.05
        # Truth: counter = floor(t_ms) + start (mod 2^24), so host_s = counter/1000 - start/1000 (+ wraps:
        # the loop clock counts from the machine's boot, past 2^24 ms after 4.7 hours up).
        wraps = round((sync.offset_s * 1e3 + start) / TIMESTAMP_MODULUS)
        err_s = abs(sync.offset_s - (wraps * TIMESTAMP_MODULUS - start) * 1e-3)
        assert err_s <= 0.5 * sync.round_trip_s + 0.0015
        assert not emulator.time_adjust  # TM2 left the adjust mode


async def test_100_streamed_scans_equal_the_simulated_ranges() -> None:
    from marted.sim.rig import SimRig

    clock = LoopClock(asyncio.get_running_loop())
    config = Config()
    rig = SimRig.from_config(config, clock)
    source = SimScanSource(rig, history=400)
    source.scan_at(clock.now_s())  # compile and build the scene before the clock matters
    # The 24-bit counter wraps 1.2 s into the stream.
    async with running(source, counter_start_ms=counter_near_wrap(clock, 1400)) as (emulator, lidar):
        scans = [await lidar.scan() for _ in range(100)]
        assert lidar.stats.checksum_errors == 0 and lidar.stats.disconnects == 0
    records = {emulator.counter_ms(r.t_ms): r for r in source.history}
    wrapped = [s.device_t_ms for s in scans if s.device_t_ms < 10_000]
    assert 0 < len(wrapped) < 100, "the stream should cross the 24-bit wrap"
    for scan in scans:
        rec = records[scan.device_t_ms]
        assert scan.first_step == 0 and scan.ranges_m.shape == (1081,)
        assert scan.angle_min_rad == pytest.approx(-0.75 * math.pi)
        assert scan.angle_increment_rad == pytest.approx(2 * math.pi / 1440)
        check_against_source(scan, rec.distances_mm)
        valid = rec.codes == RangeCode.VALID
        assert np.array_equal(scan.valid, valid)
        # Against the simulator's own metres: the wire carries whole mm.
        assert np.max(np.abs(scan.ranges_m[valid] - rec.ranges_m[valid])) <= 0.0005 + 1e-9
        # The scan's host time is its simulated time (time sync + 24-bit unwrap).
        assert abs(scan.t_s - rec.t_ms * 1e-3) < 0.003
    dt = np.diff([s.t_s for s in scans])
    assert np.all(dt > 0.0) and np.all(np.abs(dt / 0.025 - np.rint(dt / 0.025)) < 0.1)


async def test_simulator_disconnect_window_drops_the_link() -> None:
    from marted.sim.rig import SimRig

    clock = LoopClock(asyncio.get_running_loop())
    SimScanSource(SimRig.from_config(Config(), clock)).scan_at(clock.now_s())  # compile first
    t0 = clock.now_s()
    config = Config().with_updates(sim={"faults": {"lidar_disconnect_at_s": t0 + 1.0,
                                                   "lidar_reconnect_after_s": 0.4}})
    source = SimScanSource(SimRig.from_config(config, clock))
    source.scan_at(t0)
    async with running(source) as (emulator, lidar):
        scans = await scans_until(lidar, 70, timeout_s=6.0)
        assert emulator.stats.connections >= 2
    gone = [s.t_s for s in scans if t0 + 1.0 <= s.t_s < t0 + 1.4]
    assert not gone, "scans arrived while the simulated cable was pulled"
    assert any(s.t_s < t0 + 1.0 for s in scans) and any(s.t_s >= t0 + 1.4 for s in scans)
    assert lidar.stats.disconnects >= 1 and lidar.stats.reconnects >= 1


async def test_gd_single_scan() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    source = RecordingSource(SyntheticScanSource(clock))
    async with running(source, stream=False) as (emulator, lidar):
        assert not emulator.laser_on
        scan = await lidar.get_scan()
        assert emulator.laser_on and not emulator.streaming
        check_against_source(scan, source.sent[source_ms(emulator, scan.device_t_ms)])
        assert set(np.unique(scan.codes[~scan.valid]).tolist()) == {1, 2, 3, 4, 5}
        with pytest.raises(DeviceError, match="not streaming"):
            await lidar.scan()


async def test_qt_while_streaming() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    async with running(SyntheticScanSource(clock)) as (emulator, lidar):
        await scans_until(lidar, 5)
        assert emulator.streaming and emulator.laser_on
        await lidar.stop_streaming()
        assert not emulator.streaming and not emulator.laser_on
        await asyncio.sleep(0.03)  # anything already on the wire
        while not lidar._scans.empty():
            await lidar.scan()
        received = lidar.stats.scans
        await asyncio.sleep(0.15)
        assert lidar.stats.scans == received, "scans kept coming after QT"
        with pytest.raises(DeviceError, match="not streaming"):
            await lidar.scan()
        await lidar.start_streaming()
        assert len(await scans_until(lidar, 3)) == 3
        assert lidar.stats.disconnects == 0


# -- faults ------------------------------------------------------------------------------------


async def test_reconnect_after_the_emulator_drops_the_connection() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    source = RecordingSource(SyntheticScanSource(clock))
    async with running(source) as (emulator, lidar):
        await scans_until(lidar, 3)
        emulator.drop_connection()
        # The link is back (20 ms backoff) before a scan() would time out: no error reaches the caller.
        after = await scans_until(lidar, 5)
        assert lidar.stats.disconnects == 1 and lidar.stats.reconnects == 1
        assert emulator.stats.connections == 2 and emulator.streaming
        for scan in after:
            check_against_source(scan, source.sent[source_ms(emulator, scan.device_t_ms)])
        # A reply cut in half and the link gone with it: the same recovery.
        emulator.truncate_next_reply(then_drop=True)
        await scans_until(lidar, 3)
        assert lidar.stats.disconnects == 2 and lidar.stats.reconnects == 2


async def test_reconnect_backs_off_while_the_sensor_is_gone() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    async with running(SyntheticScanSource(clock)) as (emulator, lidar):
        port = emulator.port
        await scans_until(lidar, 2)
        await emulator.stop()
        with pytest.raises(DeviceDetached, match="connection closed by the sensor; reconnecting"):
            for _ in range(10):
                await lidar.scan()
        await asyncio.sleep(0.7)
        # 20, 40, 80, 160, 160, ... ms between attempts: about 8 in the 1.0 s (50 without backoff).
        assert 4 <= lidar.stats.reconnect_failures <= 11
        revived = ScipEmulator(SyntheticScanSource(clock), clock, port=port)
        await revived.start()
        try:
            await scans_until(lidar, 3, timeout_s=3.0)
            assert lidar.stats.reconnects == 1 and revived.stats.connections == 1
        finally:
            await lidar.stop()
            await revived.stop()


async def test_bad_checksum_is_counted_and_that_scan_skipped() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    source = RecordingSource(SyntheticScanSource(clock))
    async with running(source) as (emulator, lidar):
        before = await scans_until(lidar, 3)
        emulator.corrupt_checksums(1)
        scans = before[-1:] + await scans_until(lidar, 9)
        assert lidar.stats.checksum_errors == 1 and emulator.stats.checksums_corrupted == 1
        assert lidar.stats.disconnects == 0
        assert lidar.stats.scans_dropped == 0
        got = [source_ms(emulator, s.device_t_ms) for s in scans]
        # A loaded machine can make the emulated head rotate past a scan (the source never makes it);
        # compare with what the source made, not with a fixed 25 ms cadence.
        made = sorted(t for t in source.sent if got[0] <= t <= got[-1])
        missing = sorted(set(made) - set(got))
        assert len(missing) == 1 and set(got) <= set(made), "exactly the corrupted scan is missing"
        for scan in scans:
            check_against_source(scan, source.sent[source_ms(emulator, scan.device_t_ms)])


async def test_garbage_and_truncated_replies_do_not_break_the_stream() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    source = RecordingSource(SyntheticScanSource(clock))
    async with running(source) as (emulator, lidar):
        await scans_until(lidar, 3)
        faults = [
            lambda: emulator.send_garbage(),  # glued to the next reply's echo
            lambda: emulator.send_garbage(b"\x01x" * 10_000),  # longer than any reply
            lambda: emulator.send_garbage(b"junk\n\n"),  # a framed reply that is no reply
            lambda: emulator.truncate_next_reply(),  # half a scan, then the blank line
        ]
        for inject in faults:
            bad = lidar.stats.protocol_errors + lidar.stats.checksum_errors + lidar.stats.unexpected_replies
            inject()
            scans = await scans_until(lidar, 4)
            now_bad = lidar.stats.protocol_errors + lidar.stats.checksum_errors + lidar.stats.unexpected_replies
            assert now_bad > bad
            for scan in scans:
                check_against_source(scan, source.sent[source_ms(emulator, scan.device_t_ms)])
        assert lidar.stats.disconnects == 0


async def test_stalled_sensor_times_out_then_recovers() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    async with running(SyntheticScanSource(clock)) as (emulator, lidar):
        await scans_until(lidar, 3)
        emulator.stall()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=f"no scan for {SILENCE_MS} ms"):
            for _ in range(20):
                await lidar.scan()
        waited_s = time.monotonic() - t0
        assert SILENCE_MS * 1e-3 * 0.9 < waited_s < SILENCE_MS * 1e-3 * 2 + 0.3
        emulator.resume()
        await scans_until(lidar, 3, timeout_s=3.0)
        assert lidar.stats.disconnects >= 1 and lidar.stats.reconnects >= 1


async def test_unreachable_sensor_is_device_not_found() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    lidar = HokuyoLidar(lidar_config(port), LoopClock(asyncio.get_running_loop()))
    with pytest.raises(DeviceError, match="not started"):
        await lidar.scan()
    with pytest.raises(DeviceNotFound, match=f"lidar 127.0.0.1:{port}: cannot connect"):
        await lidar.start()
    await lidar.stop()


async def test_steps_outside_the_sensor_range_are_refused() -> None:
    clock = LoopClock(asyncio.get_running_loop())
    emulator = ScipEmulator(SyntheticScanSource(clock), clock)
    _, port = await emulator.start()
    try:
        # Any model the config does not fit is named in the error (here: the PP of another sensor).
        lidar = HokuyoLidar(lidar_config(port), clock)
        lidar._cfg = lidar._cfg.model_copy(update={"last_step": 1100})
        with pytest.raises(DeviceError, match=r"measures steps 0\.\.1080"):
            await lidar.start()
        await lidar.stop()
    finally:
        await emulator.stop()


# -- the CLI -----------------------------------------------------------------------------------


async def test_cli_lidar_emulator_serves_the_simulated_arena(tmp_path: Path) -> None:
    cfg = tmp_path / "bench.toml"
    # Flat floor: the rover stands level, so every level beam meets a wall (on undulations the
    # standalone emulator has no gimbal levelling and some beams pass over the walls).
    cfg.write_text("[sim]\nseed = 3\n[sim.terrain]\nundulation_amplitude_m = 0.0\n", encoding="utf-8")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "marted.cli", "lidar-emulator", "--port", "0", "--config", str(cfg),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), 30.0)
        hello = json.loads(line)
        assert hello["event"] == "listening" and hello["source"] == "sim"
        lidar = HokuyoLidar(lidar_config(hello["port"], silence_timeout_ms=3000),
                            LoopClock(asyncio.get_running_loop()))
        await lidar.start()
        try:
            scans = [await lidar.scan() for _ in range(3)]
        finally:
            await lidar.stop()
        # Inside the arena every beam meets a wall or the floor within the 7.38 m length (+ margin).
        for scan in scans:
            assert scan.valid.mean() > 0.9 and np.nanmax(scan.ranges_m) < 9.0
        proc.send_signal(signal.SIGINT)
        out, err = await asyncio.wait_for(proc.communicate(), 10.0)
        assert proc.returncode == 0, err.decode()
        bye = json.loads(out.decode().strip().splitlines()[-1])
        assert bye["event"] == "stopped" and bye["scans_sent"] >= 3 and bye["connections"] == 1
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_cli_lidar_emulator_reports_a_busy_port() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "marted.cli", "lidar-emulator", "--port", str(port), "--source", "synthetic",
            "--config", "configs/sim.toml", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        out, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert proc.returncode == 1 and out == b""
    assert f"marted lidar-emulator: cannot listen on 127.0.0.1:{port}: " in err.decode()


async def test_cli_lidar_emulator_refuses_an_impossible_send_delay() -> None:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "marted.cli", "lidar-emulator", "--port", "0", "--source", "synthetic",
        "--send-delay-ms", "0.5", "0.9", "--config", "configs/sim.toml", stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert proc.returncode == 2 and out == b""
    assert "marted lidar-emulator: send_delay_ms (mean, spread) needs 0 <= spread <= mean" in err.decode()
