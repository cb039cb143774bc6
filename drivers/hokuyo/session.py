"""One TCP client of the SCIP emulator: reads command lines, writes replies through the fault
injector (send delay, stall, corrupted sum, truncation), and keeps a running stream for the next
client when the connection ends (the sensor's state outlives a connection).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import TYPE_CHECKING

from .codec import (
    Command,
)

if TYPE_CHECKING:
    from .emulator import ScipEmulator

MAX_COMMAND_BYTES = 1024


class _Session:
    """One TCP client: reads commands, writes replies, runs the MD stream."""

    def __init__(self, emulator: ScipEmulator, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter) -> None:
        self.emu = emulator
        self.reader = reader
        self.writer = writer
        self.stream_task: asyncio.Task[None] | None = None
        self.stream_resume: tuple[Command, tuple[int, ...]] | None = None  # what is left of it
        self.closed = False

    async def send(self, data: bytes, *, scan: bool = False) -> bool:
        """Write one reply through the fault injector; False when it was dropped."""
        emu = self.emu
        if emu.stalled:
            if scan:
                emu.stats.scans_dropped_stalled += 1
                return False
            await emu._unstalled.wait()
        delay_s = emu._send_delay_s()
        if delay_s > 0.0:
            await asyncio.sleep(delay_s)  # the sensor's own latency before the reply leaves
        if self.closed:
            return False
        if scan and emu._corrupt_next > 0:
            data = _corrupt_sum(data)
            emu._corrupt_next -= 1
            emu.stats.checksums_corrupted += 1
        if emu._truncate_next:
            emu._truncate_next = False
            self.writer.write(data[:len(data) // 2])
            if emu._truncate_then_drop:
                self.abort()
                return False
            data = b"\n\n"
        self.writer.write(data)
        await self.writer.drain()
        return True

    def keep_stream(self) -> None:
        """The connection ends, the sensor goes on: a running stream is kept for the next client."""
        task = self.stream_task
        if task is not None and not task.done() and self.stream_resume is not None and not self.emu._stopping:
            self.emu._orphan_stream = self.stream_resume

    def abort(self) -> None:
        self.closed = True
        self.keep_stream()
        self.stop_stream()
        transport = self.writer.transport
        transport.abort()

    def stop_stream(self) -> None:
        if self.stream_task is not None and self.stream_task is not asyncio.current_task():
            self.stream_task.cancel()
        self.stream_task = None

    async def run(self) -> None:
        buf = bytearray()
        try:
            while not self.closed:
                chunk = await self.reader.read(4096)
                if not chunk:
                    break
                buf += chunk
                while True:
                    cut = min((i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0), default=-1)
                    if cut < 0:
                        break
                    line = bytes(buf[:cut])
                    del buf[:cut + 1]
                    if line:
                        await self.emu.commands.handle(self, line)
                if len(buf) > MAX_COMMAND_BYTES:
                    buf.clear()  # no terminator in sight: not a command
        except (ConnectionError, OSError):
            pass
        finally:
            self.closed = True
            self.keep_stream()
            self.stop_stream()
            self.writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await self.writer.wait_closed()


def _corrupt_sum(reply: bytes) -> bytes:
    """Change the sum char of the reply's fourth line (a data line of a scan) to a wrong one."""
    lines = reply.split(b"\n")
    k = min(3, len(lines) - 3)
    line = bytearray(lines[k])
    line[-1] = ((line[-1] - 0x30 + 1) & 0x3F) + 0x30
    lines[k] = bytes(line)
    return b"\n".join(lines)

