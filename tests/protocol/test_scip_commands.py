"""Every SCIP 2.0 / UTM-30LX-EW command of the emulator over loopback TCP, as raw bytes.

Replies are compared byte for byte where the specification (hardware.md section 3) gives them,
statuses for every bad parameter, the sensor's states (boot, time-adjust mode, a finite stream,
reset, reboot), and intensities and echoes against :func:`echo_model` recomputed here by hand.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator

import numpy as np
import numpy.typing as npt
import pytest

from marted.clock import ManualClock
from marted.drivers.hokuyo.codec import STEP_RAD, encode_int, sum_char
from marted.drivers.hokuyo.emulator import PP_REPLY, ScipEmulator, echo_model
from marted.drivers.hokuyo.replies import encode_reply, parse_info, parse_reply
from marted.drivers.hokuyo.scans import decode_scan, encode_scan_data


class FixedSource:
    """Steps 540..542 at 1000, 1001, 5432 mm (the hardware.md example), the rest at 5000 mm;
    steps 700..702 at 3000, 1000, 4000 mm: a near post with two farther surfaces behind it."""

    def __init__(self) -> None:
        self.values = np.full(1081, 5000, dtype=np.uint32)
        self.values[540:543] = [1000, 1001, 5432]
        self.values[700:703] = [3000, 1000, 4000]
        self.values[0] = 1  # an error code: no object
        self.t_ms = 123456

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32]]:
        await asyncio.sleep(0.025)
        return self.t_ms, self.values.copy()


class RawLink:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def read_reply(self) -> bytes:
        return await asyncio.wait_for(self.reader.readuntil(b"\n\n"), 3.0)

    async def ask(self, command: bytes) -> bytes:
        """The reply that echoes ``command`` (stream replies in between are skipped)."""
        self.writer.write(command)
        echo = command.rstrip(b"\r\n")
        while True:
            reply = await self.read_reply()
            if reply.split(b"\n", 1)[0] == echo:
                return reply

    async def status(self, command: bytes) -> str:
        return parse_reply(await self.ask(command)).status


@contextlib.asynccontextmanager
async def emulated(clock: ManualClock | None = None, boot_s: float = 0.0
                   ) -> AsyncIterator[tuple[ScipEmulator, RawLink, ManualClock]]:
    clock = clock or ManualClock(123.4564)  # the counter reads 123456 ms, as in the TM1 example
    emulator = ScipEmulator(FixedSource(), clock, boot_s=boot_s)
    _, port = await emulator.start()
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        yield emulator, RawLink(reader, writer), clock
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await writer.wait_closed()
        await emulator.stop()


def reply(echo: bytes, status: str, data: bytes = b"") -> bytes:
    return echo + b"\n" + status.encode() + bytes([sum_char(status.encode())]) + b"\n" + data + b"\n"


def data_line(content: bytes) -> bytes:
    return content + bytes([sum_char(content)]) + b"\n"


def intensity(r_mm: float, cos_incidence: float = 1.0, share: float = 1.0) -> int:
    """4000 at 1 m, normal incidence; falls with r^2 (clamped at 0.3 m) and with cos(incidence)."""
    return max(1, round(4000.0 * share * cos_incidence / max(r_mm * 1e-3, 0.3) ** 2))


def cos_from_slope(r_mm: float, slope_mm_rad: float) -> float:
    return r_mm / math.hypot(r_mm, slope_mm_rad)


# -- replies the specification spells out -------------------------------------------------------


async def test_documented_examples_byte_for_byte() -> None:
    async with emulated() as (_, link, _clock):
        assert await link.ask(b"PP\n") == PP_REPLY
        assert await link.ask(b"TM0\n") == b"TM0\n00P\n\n"
        assert await link.ask(b"TM1\n") == b"TM1\n00P\n0N90W\n\n"
        assert await link.ask(b"TM2\n") == b"TM2\n00P\n\n"
        link.writer.write(b"MD0540054200001\n")
        assert await link.read_reply() == b"MD0540054200001\n00P\n\n"
        assert await link.read_reply() == b"MD0540054200000\n99b\n0N90W\n0?X0?Y1Dh\\\n\n"
        assert await link.ask(b"BM\n") == b"BM\n00P\n\n"
        assert await link.ask(b"GD0540054200\n") == b"GD0540054200\n00P\n0N90W\n0?X0?Y1Dh\\\n\n"
        assert await link.ask(b"QT\n") == b"QT\n00P\n\n"
        assert await link.ask(b"XX\n") == b"XX\n0Ee\n\n"
        assert await link.ask(b"GD0000108000\n") == b"GD0000108000\n10Q\n\n"


async def test_ii_reports_the_utm_keys() -> None:
    async with emulated() as (emulator, link, clock):
        info = parse_info(parse_reply(await link.ask(b"II\n")))
        assert list(info) == ["MODL", "LASR", "SCSP", "MESM", "SBPS", "TIME", "STAT"]
        assert info["MODL"] == "UTM-30LX-EW" and info["LASR"] == "OFF"
        assert int(info["TIME"], 16) == emulator.counter_ms(math.floor(clock.now_s() * 1000))
        await link.ask(b"BM\n")
        assert parse_info(parse_reply(await link.ask(b"II;x\n")))["LASR"] == "ON"
        vv = parse_info(parse_reply(await link.ask(b"VV\n")))
        assert list(vv) == ["VEND", "PROD", "FIRM", "PROT", "SERI"]


# -- statuses -----------------------------------------------------------------------------------


async def test_tags_and_unknown_commands() -> None:
    async with emulated() as (_, link, _clock):
        assert (await link.ask(b"VV;abcdefghijklmnop\n")).startswith(b"VV;abcdefghijklmnop\n00P\n")  # 16 chars
        assert await link.ask(b"VV;abcdefghijklmnopq\n") == reply(b"VV;abcdefghijklmnopq", "0G")
        assert await link.ask(b"GD0000108000;abcdefghijklmnopq\n") == reply(b"GD0000108000;abcdefghijklmnopq", "0G")
        assert await link.ask(b"VV;a\x01b\n") == reply(b"VV;a\x01b", "0H")
        assert await link.ask(b"CR02\n") == reply(b"CR02", "0E")  # not modelled
        assert await link.ask(b"%ST\n") == reply(b"%ST", "0E")  # a UST-10LX command
        assert await link.ask(b"V\n") == reply(b"V", "0E")
        for simple in (b"VVX", b"PP0", b"II1", b"BM2", b"QT3", b"RS4", b"RT5", b"RB6"):
            assert await link.ask(simple + b"\n") == reply(simple, "0C")


@pytest.mark.parametrize("code", ["GD", "GS", "GE", "HD", "HE"])
async def test_single_scan_parameter_statuses(code: str) -> None:
    c = code.encode()
    async with emulated() as (_, link, _clock):
        assert await link.status(c + b"0000108000\n") == "10"  # laser off
        await link.ask(b"BM\n")
        cases = {b"x000108000": "01", b"0000x08000": "02", b"00001080x0": "03", b"000010800": "03",
                 b"0000108100": "04", b"0500040000": "05", b"1100120000": "04", b"00001080000": "0C"}
        for params, status in cases.items():
            assert await link.ask(c + params + b"\n") == reply(c + params, status), params
        assert await link.status(c + b"0000108099\n") == "00"


@pytest.mark.parametrize("code", ["MD", "MS", "ME", "ND", "NE"])
async def test_stream_parameter_statuses(code: str) -> None:
    c = code.encode()
    async with emulated() as (_, link, _clock):
        cases = {b"x000108000000": "01", b"0000x08000000": "02", b"00001080x0000": "03",
                 b"000010800": "03", b"000010800000": "07", b"0000108000x00": "06",
                 b"00001080000x0": "07", b"0000108000": "06", b"0000108100000": "04",
                 b"0500040000000": "05", b"00001080000000": "0C"}
        for params, status in cases.items():
            assert await link.ask(c + params + b"\n") == reply(c + params, status), params


async def test_tm_statuses() -> None:
    async with emulated() as (_, link, _clock):
        assert await link.status(b"TM1\n") == "04"
        assert await link.status(b"TM2\n") == "03"
        for bad in (b"TM7\n", b"TM\n", b"TM00\n"):
            assert await link.status(bad) == "01"
        assert await link.status(b"TM0\n") == "00"
        assert await link.status(b"TM0\n") == "02"
        assert await link.status(b"TM2\n") == "00"


# -- states -------------------------------------------------------------------------------------


async def test_time_adjust_mode_switches_the_laser_off_and_refuses_other_commands() -> None:
    async with emulated() as (emulator, link, _clock):
        assert await link.status(b"BM\n") == "00"
        assert await link.status(b"TM0\n") == "00"
        assert not emulator.laser_on and emulator.time_adjust
        for refused in (b"BM\n", b"GD0000108000\n", b"GE0000108000\n", b"MD0000108000000\n",
                        b"ND0000108000000\n", b"PP\n", b"QT\n"):
            assert await link.status(refused) == "10", refused
        assert parse_info(parse_reply(await link.ask(b"II\n")))["LASR"] == "OFF"
        assert await link.status(b"VV\n") == "00"
        assert await link.status(b"TM1\n") == "00"
        assert await link.status(b"TM2\n") == "00"
        assert await link.status(b"BM\n") == "00"


async def test_tm0_is_refused_while_a_stream_runs() -> None:
    async with emulated() as (emulator, link, _clock):
        assert await link.status(b"MD0000108000000\n") == "00"
        await link.read_reply()  # a scan
        assert await link.status(b"TM0\n") == "10"
        assert emulator.streaming and not emulator.time_adjust
        assert await link.status(b"QT\n") == "00"
        assert await link.status(b"TM0\n") == "00"


async def test_a_finite_stream_ends_with_the_laser_off() -> None:
    async with emulated() as (emulator, link, _clock):
        link.writer.write(b"ME0540054200102\n")
        echoes = [(await link.read_reply()).split(b"\n", 1)[0] for _ in range(3)]
        # Skip 1: every second scan; the echo counts down the scans still to come.
        assert echoes == [b"ME0540054200102", b"ME0540054200101", b"ME0540054200100"]
        await asyncio.sleep(0.01)
        assert not emulator.laser_on and not emulator.streaming
        assert await link.status(b"GD0000108000\n") == "10"


async def test_rs_and_rt_restart_the_counter() -> None:
    async with emulated() as (emulator, link, clock):
        for reset in (b"RS\n", b"RT\n"):
            await link.ask(b"BM\n")
            assert await link.ask(reset) == reply(reset.rstrip(), "00")
            assert not emulator.laser_on
            clock.advance(0.5)
            await link.ask(b"TM0\n")
            assert await link.ask(b"TM1\n") == reply(b"TM1", "00", data_line(encode_int(500, 4)))
            await link.ask(b"TM2\n")


async def test_rs_stops_a_stream_and_leaves_time_adjust_mode() -> None:
    async with emulated() as (emulator, link, _clock):
        await link.ask(b"TM0\n")
        assert await link.status(b"RS\n") == "00"
        assert not emulator.time_adjust
        await link.ask(b"MD0000108000000\n")
        assert await link.status(b"RT\n") == "00"
        await asyncio.sleep(0.01)
        assert not emulator.streaming and not emulator.laser_on


async def test_boot_phase_answers_10_but_to_vv_pp_ii() -> None:
    async with emulated(boot_s=5.0) as (emulator, link, clock):
        assert emulator.booting
        for info in (b"VV\n", b"PP\n", b"II\n"):
            assert await link.status(info) == "00"
        assert parse_info(parse_reply(await link.ask(b"II\n")))["STAT"] == "Booting"
        for refused in (b"BM\n", b"QT\n", b"TM0\n", b"GD0000108000\n", b"MD0000108000000\n", b"RS\n", b"RB\n"):
            assert await link.ask(refused) == reply(refused.rstrip(), "10")
        clock.advance(5.0)
        assert await link.status(b"BM\n") == "00"


async def test_two_rb_in_a_row_reboot_the_sensor() -> None:
    clock = ManualClock(50.0)
    async with emulated(clock, boot_s=2.0) as (emulator, link, _clock):
        clock.advance(2.0)  # booted
        assert await link.ask(b"RB\n") == b"RB\n01Q\n\n"
        assert await link.status(b"VV\n") == "00"
        assert await link.status(b"RB\n") == "01"  # not in a row: asks again
        await link.ask(b"BM\n")
        assert await link.status(b"RB\n") == "01"
        assert await link.ask(b"RB\n") == b"RB\n00P\n\n"
        t0 = asyncio.get_running_loop().time()
        assert await asyncio.wait_for(link.reader.read(), 3.0) == b""  # silent, then the link drops
        assert asyncio.get_running_loop().time() - t0 >= 0.9
        assert emulator.stats.reboots == 1 and not emulator.laser_on and emulator.booting
        reader, writer = await asyncio.open_connection("127.0.0.1", emulator.port)
        again = RawLink(reader, writer)
        try:
            assert await again.status(b"BM\n") == "10"
            clock.advance(2.0)
            assert await again.status(b"TM0\n") == "00"
            assert await again.ask(b"TM1\n") == reply(b"TM1", "00", data_line(encode_int(2000, 4)))
        finally:
            writer.close()
            await writer.wait_closed()


async def test_a_stream_outlives_its_client() -> None:
    async with emulated() as (emulator, link, _clock):
        await link.ask(b"MD0000108000000\n")
        link.writer.close()
        await link.writer.wait_closed()
        await asyncio.sleep(0.05)
        reader, writer = await asyncio.open_connection("127.0.0.1", emulator.port)
        again = RawLink(reader, writer)
        try:
            first = await again.read_reply()
            assert first.startswith(b"MD0000108000000\n99b\n")  # scans for the new client
            assert await again.status(b"TM0\n") == "10"
            assert await again.status(b"QT\n") == "00"
            assert await again.status(b"TM0\n") == "00"
        finally:
            writer.close()
            await writer.wait_closed()


# -- data formats -------------------------------------------------------------------------------


async def test_two_char_distances() -> None:
    async with emulated() as (_, link, _clock):
        await link.ask(b"BM\n")
        # 1000 -> "?X", 1001 -> "?Y"; 5432 and 5000 do not fit 12 bits: 4095 -> "oo".
        assert await link.ask(b"GS0539054300\n") == reply(
            b"GS0539054300", "00", data_line(encode_int(123456, 4)) + data_line(b"oo?X?Yoooo"))
        link.writer.write(b"MS0540054100001\n")
        await link.read_reply()
        assert await link.read_reply() == reply(b"MS0540054100000", "99", data_line(b"0N90") + data_line(b"?X?Y"))


async def test_ge_carries_distance_then_intensity() -> None:
    async with emulated() as (_, link, _clock):
        await link.ask(b"BM\n")
        raw = await link.ask(b"GE0539054300\n")
        # By hand: 539 and 543 lie on the far wall (5000 mm, flat here); 540/541 on a surface
        # whose range grows 1 mm a step; 542 alone (its neighbours differ by >= 300 mm).
        expect = [
            (5000, intensity(5000)),
            (1000, intensity(1000, cos_from_slope(1000, 1 / STEP_RAD))),
            (1001, intensity(1001, cos_from_slope(1001, 1 / STEP_RAD))),
            (5432, intensity(5432)),
            (5000, intensity(5000)),
        ]
        payload = b"".join(encode_int(d, 3) + encode_int(i, 3) for d, i in expect)
        assert raw == reply(b"GE0539054300", "00", encode_scan_data(123456, payload))
        data = decode_scan(parse_reply(raw))
        assert data.values.tolist() == [d for d, _ in expect]
        assert data.intensities is not None and data.intensities.tolist() == [i for _, i in expect]
        # A cluster reports its nearest step, with that step's intensity.
        clustered = decode_scan(parse_reply(await link.ask(b"GE0540054302\n")))
        assert clustered.values.tolist() == [1000, 5000]
        assert clustered.intensities is not None and clustered.intensities.tolist() == [expect[1][1], expect[4][1]]


async def test_multi_echo_steps_byte_for_byte() -> None:
    async with emulated() as (_, link, _clock):
        await link.ask(b"BM\n")
        raw = await link.ask(b"HD0539054300\n")
        # 540 sees past the post's left edge to the 5000 mm wall, 541 past its right edge to the
        # 5432 mm surface, 543 past the 5432/5000 edge: 432 mm >= the 300 mm edge.
        steps = [[5000], [1000, 5000], [1001, 5432], [5432], [5000, 5432]]
        payload = b"".join(b"&".join(encode_int(v, 3) for v in s) for s in steps)
        assert raw == reply(b"HD0539054300", "00", encode_scan_data(123456, payload))
        # Three echoes: a post with a 3000 mm and a 4000 mm surface behind its two edges.
        three = decode_scan(parse_reply(await link.ask(b"HD0700070200\n")))
        assert three.echoes == ((3000, 5000), (1000, 3000, 4000), (4000, 5000))


async def test_he_and_ne_carry_every_echo_with_its_intensity() -> None:
    source_values = FixedSource().values
    model = echo_model(source_values)
    async with emulated() as (_, link, _clock):
        await link.ask(b"BM\n")
        he = decode_scan(parse_reply(await link.ask(b"HE0000108000\n")))
        link.writer.write(b"NE0000108000001\n")
        await link.read_reply()
        ne = decode_scan(parse_reply(await link.read_reply()))
        nd_reply = await link.ask(b"ND0699070300001\n")
        assert nd_reply == b"ND0699070300001\n00P\n\n"
        nd = decode_scan(parse_reply(await link.read_reply()))
    for data in (he, ne):
        assert data.echoes is not None and data.echo_intensities is not None
        for step, (echoes, strengths) in enumerate(zip(data.echoes, data.echo_intensities, strict=True)):
            n = model.echoes(step)
            assert echoes == tuple(model.distances_mm[step, :n].tolist())
            assert strengths == tuple(model.intensities[step, :n].tolist())
        assert data.echoes[701] == (1000, 3000, 4000)
        assert data.echo_intensities[701][1:] == (intensity(3000, share=0.25), intensity(4000, share=0.25))
        assert data.echoes[0] == (1,) and data.echo_intensities[0] == (0,)  # an error code: no echo
    assert nd.echoes == ((5000,), (3000, 5000), (1000, 3000, 4000), (4000, 5000), (5000,))


def test_echo_model_intensity_falls_with_range_and_incidence() -> None:
    flat = echo_model(np.full(50, 2000))
    far = echo_model(np.full(50, 8000))
    assert flat.intensities[10, 0] == intensity(2000) == 1000
    assert far.intensities[10, 0] == intensity(8000) < flat.intensities[10, 0]
    # A wall seen at 55 degrees incidence: r grows as r0 / cos(theta) along it.
    theta = np.radians(55.0) + np.arange(9) * STEP_RAD
    oblique = np.rint(2000 / np.cos(theta)).astype(np.int64)
    got = echo_model(oblique)
    cos_inc = float(echo_model(oblique).intensities[4, 0]) / intensity(float(oblique[4]))
    assert got.distances_mm[:, 1:].sum() == 0  # one surface: no extra echoes
    assert cos_inc == pytest.approx(math.cos(theta[4]), abs=0.01)
    # Error codes have no intensity and cause no echoes around them.
    coded = echo_model(np.array([2000, 1, 2000]))
    assert coded.intensities[:, 0].tolist() == [intensity(2000), 0, intensity(2000)]
    assert coded.distances_mm[:, 1:].sum() == 0


def test_encoded_reply_helper_matches_the_codec() -> None:
    assert reply(b"GD0000108000", "10") == encode_reply(b"GD0000108000", "10")


async def test_cli_boot_s_is_checked() -> None:
    import subprocess
    import sys

    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "marted.cli", "lidar-emulator", "--port", "0", "--source", "synthetic",
        "--boot-s", "-1", "--config", "configs/sim.toml", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert proc.returncode == 2 and out == b""
    assert "marted lidar-emulator: --boot-s must be in 0..3600 (got -1.0)" in err.decode()
