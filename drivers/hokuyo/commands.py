"""The SCIP emulator's command handlers, per the SCIP 2.0 and UTM-30LX-EW specifications.

VV, PP, II, BM, QT, RS, RT, RB, TM0/1/2, GD/GS/GE, HD/HE, MD/MS/ME, ND/NE. States as specified:
booting answers only VV, PP and II; time-adjust mode (TM0 switches the laser off, and is refused
while a stream runs) takes only TM, VV, II and the resets; GD-like commands need the laser on; a
finite stream ends with the laser off; RS/RT restart the counter; a second RB in a row reboots
(1 s later the connections drop, the counter restarts and the sensor boots again). A tag over 16
chars gets ``0G``, a non-printable one ``0H``, an unknown command ``0E``. Where the manuals name
no status: ``10`` for commands refused by the state, ``0C`` for excess or malformed parameters
of the simple commands. CR/HS/DB/SS and abnormal states (``0L``, 50-97) are not modelled.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from marted.clock import sleep_until

from .codec import (
    STEP_COUNT,
    TAG_MAX_CHARS,
    TIMESTAMP_MODULUS,
    Command,
)
from .payload import encode_scan_payload
from .replies import encode_info_lines, encode_reply, encode_timestamp_line
from .scan_source import source_link_down
from .scans import SCAN_FORMATS, encode_scan_data

if TYPE_CHECKING:
    from .emulator import ScipEmulator, _Measured
    from .session import _Session

REBOOT_DELAY_S = 1.0  # RB: the sensor waits 1 s before it drops the connections and boots
# Commands the sensor takes in time-adjust mode; anything else is refused with 10.
TIME_ADJUST_CODES = frozenset({"TM", "VV", "II", "RS", "RT", "RB"})
BOOT_CODES = frozenset({"VV", "PP", "II"})  # all a booting sensor answers (the rest: 10)

# The PP reply of a real UTM-30LX-EW, byte for byte (hardware.md section 3).
PP_REPLY = (b"PP\n00P\nMODL:UTM-30LX-EW;I\nDMIN:23;7\nDMAX:60000;J\nARES:1440;^\nAMIN:0;?\n"
            b"AMAX:1080;Z\nAFRT:540;0\nSCAN:2400;U\n\n")



@dataclass(frozen=True, slots=True)
class SensorIdentity:
    """What VV and II report."""

    vendor: str = "Hokuyo Automatic Co.,Ltd."
    product: str = "SOKUIKI Sensor TOP-URG UTM-30LX-EW"
    firmware: str = "SCIP2.0 emulator"
    protocol: str = "SCIP 2.0"
    serial: str = "H0000000"



class ScipCommands:
    """The command handlers of one :class:`ScipEmulator`, whose sensor state they read and change."""

    def __init__(self, emu: ScipEmulator) -> None:
        self.emu = emu
        self._handlers = {
            "VV": self._vv, "PP": self._pp, "II": self._ii, "BM": self._bm, "QT": self._qt,
            "RS": self._rs, "RT": self._rs, "RB": self._rb, "TM": self._tm,
            **{code: (self._start_stream if f.stream else self._single) for code, f in SCAN_FORMATS.items()},
        }

    def now_counter_ms(self) -> int:
        return (self.emu.sensor_ms(self.emu.clock.now_s()) + self.emu.counter_start_ms) % TIMESTAMP_MODULUS

    def reset_counter(self) -> None:
        """The counter reads 0 now (RS, RT, a reboot)."""
        self.emu.counter_start_ms = (-self.emu.sensor_ms(self.emu.clock.now_s())) % TIMESTAMP_MODULUS

    def to_standby(self) -> None:
        """Stream stopped, laser off, out of time-adjust mode."""
        if self.emu._session is not None:
            self.emu._session.stop_stream()
        self.emu._orphan_stream = None
        self.emu.laser_on = False
        self.emu.time_adjust = False

    async def handle(self, session: _Session, line: bytes) -> None:
        self.emu.stats.commands += 1
        if self.emu._rebooting:
            return  # RB was accepted: the sensor has stopped answering
        echo = line
        body, sep, tag_raw = line.partition(b";")
        code = body[:2].decode("ascii", errors="replace")
        handler = self._handlers.get(code)
        if code != "RB":
            self.emu._rb_armed = False
        status: str | None = None
        if sep and len(tag_raw) > TAG_MAX_CHARS:
            status = "0G"
        elif sep and any(not 0x20 <= c <= 0x7E or c == 0x3B for c in tag_raw):
            status = "0H"
        elif handler is None or any(not 0x21 <= c <= 0x7E for c in body):
            status = "0E"
        elif (self.emu.booting and code not in BOOT_CODES) or (self.emu.time_adjust and code not in TIME_ADJUST_CODES):
            status = "10"
        if status is not None or handler is None:
            self.emu.stats.refused += 1
            await session.send(encode_reply(echo, status or "0E"))
            return
        cmd = Command(code, body[2:].decode("ascii"), tag_raw.decode("ascii") if sep else None)
        await handler(session, cmd, echo)

    async def _simple(self, session: _Session, cmd: Command, echo: bytes, data: bytes = b"",
                      status: str = "00") -> None:
        if cmd.params:
            await session.send(encode_reply(echo, "0C"))
            return
        await session.send(encode_reply(echo, status, data if status == "00" else b""))

    async def _vv(self, session: _Session, cmd: Command, echo: bytes) -> None:
        i = self.emu.identity
        await self._simple(session, cmd, echo, encode_info_lines([
            ("VEND", i.vendor), ("PROD", i.product), ("FIRM", i.firmware), ("PROT", i.protocol),
            ("SERI", i.serial)]))

    async def _pp(self, session: _Session, cmd: Command, echo: bytes) -> None:
        # encode_reply(b"PP", "00", data) is PP_REPLY itself; a tag only changes the echo.
        await self._simple(session, cmd, echo, PP_REPLY[len(b"PP\n00P\n"):-1])

    async def _ii(self, session: _Session, cmd: Command, echo: bytes) -> None:
        await self._simple(session, cmd, echo, encode_info_lines([
            ("MODL", "UTM-30LX-EW"), ("LASR", "ON" if self.emu.laser_on else "OFF"),
            ("SCSP", "2400[rpm]"), ("MESM", "Measuring by Normal Mode"),
            ("SBPS", "Ethernet 100[Mbps]"), ("TIME", f"{self.now_counter_ms():06X}"),
            ("STAT", "Booting" if self.emu.booting else "Sensor works well.")]))

    async def _bm(self, session: _Session, cmd: Command, echo: bytes) -> None:
        status = "02" if self.emu.laser_on else "00"
        if not cmd.params:
            self.emu.laser_on = True
        await self._simple(session, cmd, echo, status=status)

    async def _qt(self, session: _Session, cmd: Command, echo: bytes) -> None:
        if not cmd.params:
            self.to_standby()
        await self._simple(session, cmd, echo)

    async def _rs(self, session: _Session, cmd: Command, echo: bytes) -> None:
        # RS resets everything, RT all but motor speed and bit rate (which the emulator does not
        # model): both stop the stream, switch the laser off and restart the counter at 0.
        if not cmd.params:
            self.to_standby()
            self.reset_counter()
        await self._simple(session, cmd, echo)

    async def _rb(self, session: _Session, cmd: Command, echo: bytes) -> None:
        if cmd.params:
            await session.send(encode_reply(echo, "0C"))
            return
        if not self.emu._rb_armed:
            self.emu._rb_armed = True  # the first RB only asks for a second one
            await session.send(encode_reply(echo, "01"))
            return
        self.emu._rb_armed = False
        await session.send(encode_reply(echo, "00"))
        self.emu._rebooting = True
        self.to_standby()
        self.emu._reboot_task = asyncio.create_task(self._reboot(), name="scip-emulator-reboot")

    async def _reboot(self) -> None:
        await sleep_until(self.emu.clock, self.emu.clock.now_s() + REBOOT_DELAY_S)
        for session in list(self.emu._sessions):
            session.abort()
        self.to_standby()
        self.reset_counter()
        self.emu._boot_until_s = self.emu.clock.now_s() + self.emu.boot_s
        self.emu._rebooting = False
        self.emu.stats.reboots += 1

    async def _tm(self, session: _Session, cmd: Command, echo: bytes) -> None:
        # TM status codes: 01 bad control code, 02 already in adjust mode, 03 already out of it,
        # 04 time read outside adjust mode; 10 TM0 while a stream runs (QT it first).
        data = b""
        if cmd.params == "0":
            if self.emu.time_adjust:
                status = "02"
            elif self.emu.streaming:
                status = "10"
            else:
                status = "00"
                self.emu.time_adjust = True
                self.emu.laser_on = False
        elif cmd.params == "1":
            status = "00" if self.emu.time_adjust else "04"
            data = encode_timestamp_line(self.now_counter_ms()) if self.emu.time_adjust else b""
        elif cmd.params == "2":
            status = "00" if self.emu.time_adjust else "03"
            self.emu.time_adjust = False
        else:
            status = "01"
        await session.send(encode_reply(echo, status, data))

    @staticmethod
    def _scan_params(params: str, stream: bool) -> tuple[str, tuple[int, ...]]:
        """Status and (first, last, cluster[, skip, scans]) of GD/MD-like parameters."""
        fields = [(0, 4, "01"), (4, 8, "02"), (8, 10, "03")]
        if stream:
            fields += [(10, 11, "06"), (11, 13, "07")]
        values: list[int] = []
        for a, b, status in fields:
            text = params[a:b]
            if len(text) != b - a or not text.isdigit() or not text.isascii():
                return status, ()
            values.append(int(text))
        if len(params) > fields[-1][1]:
            return "0C", ()
        first, last = values[0], values[1]
        if last > STEP_COUNT - 1:
            return "04", ()
        if last < first:
            return "05", ()
        return "00", tuple(values)

    async def _single(self, session: _Session, cmd: Command, echo: bytes) -> None:
        """GD, GS, GE, HD, HE: one scan, the laser must be on (BM)."""
        status, p = self._scan_params(cmd.params, stream=False)
        if status == "00" and not self.emu.laser_on:
            status = "10"
        if status != "00":
            await session.send(encode_reply(echo, status))
            return
        with self.emu._scans() as scans:
            counter, t_true_s, values = await self.emu._measure(scans)
        payload = encode_scan_payload(cmd.code, values, p[0], p[1], p[2])
        if await session.send(encode_reply(echo, "00", encode_scan_data(counter, payload)), scan=True):
            self.emu._log_sent(counter, t_true_s)

    async def _start_stream(self, session: _Session, cmd: Command, echo: bytes) -> None:
        """MD, MS, ME, ND, NE: ``scans`` scans (0: until QT), the laser switched on by itself."""
        status, p = self._scan_params(cmd.params, stream=True)
        if status != "00":
            await session.send(encode_reply(echo, status))
            return
        session.stop_stream()
        self.emu._orphan_stream = None
        self.emu.laser_on = True
        await session.send(encode_reply(echo, "00"))
        self.launch_stream(session, cmd, p)

    def launch_stream(self, session: _Session, cmd: Command, p: tuple[int, ...]) -> None:
        session.stream_resume = (cmd, p)
        task = asyncio.create_task(self._stream(session, cmd, p), name="scip-emulator-stream")
        session.stream_task = task
        self.emu._session_tasks.add(task)
        task.add_done_callback(self.emu._session_tasks.discard)

    async def _stream(self, session: _Session, cmd: Command, p: Sequence[int]) -> None:
        try:
            with self.emu._scans() as scans:
                await self._stream_scans(session, cmd, scans, p)
        except (ConnectionError, OSError) as err:
            self.emu._log.info("lidar emulator stream ended", reason=str(err))
        except ValueError as err:  # a scan source that breaks its contract
            self.emu._log.error("lidar emulator scan source failed", error=str(err))
        finally:
            if session.stream_task is asyncio.current_task():
                session.stream_task = None

    async def _stream_scans(self, session: _Session, cmd: Command, scans: asyncio.Queue[_Measured],
                            p: Sequence[int]) -> None:
        first, last, cluster, skip, wanted = p
        remaining = wanted
        n = 0
        while not session.closed:
            counter, t_true_s, values = await self.emu._measure(scans)
            if source_link_down(self.emu.source, self.emu.clock.now_s()):
                session.abort()
                break
            n += 1
            if skip and (n - 1) % (skip + 1):
                continue  # skip S scans between two sent ones
            if wanted:
                remaining -= 1
            params = cmd.params[:11] + f"{remaining:02d}"
            echo = Command(cmd.code, params, cmd.tag).text.encode("ascii")
            payload = encode_scan_payload(cmd.code, values, first, last, cluster)
            session.stream_resume = (cmd, (first, last, cluster, skip, remaining))
            if await session.send(encode_reply(echo, "99", encode_scan_data(counter, payload)), scan=True):
                self.emu._log_sent(counter, t_true_s)
            if wanted and remaining == 0:
                self.emu.laser_on = False  # a finite stream ends in the standby state
                break

