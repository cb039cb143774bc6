"""One TCP connection to a UTM-30LX-EW: the reader task that routes SCIP 2.0 replies.

The reader cuts the byte stream into replies (:class:`.replies.ReplyFramer`) and routes each: a
data reply of this connection's stream (status 99, the echo of the command it sent) goes to the
client as a scan, a stream reply of any other stream (one a dead host left running) is counted
and dropped, and any other reply resolves the command waiting for its echo. A connection closed,
reset or silent for ``silence_timeout_ms`` ends with the reason, for the client to reconnect.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from marted.clock import within
from marted.errors import DeviceDetached, DeviceError, DeviceTimeout

from .codec import STATUS_MEANINGS, ChecksumError, FramingError, ScipError
from .replies import Reply, ReplyFramer, parse_reply
from .scans import STREAM_CODES

if TYPE_CHECKING:
    from .client import HokuyoLidar


class LidarRefused(DeviceError):
    """The sensor answered a well-formed reply with an error status: it refused the command."""

    def __init__(self, device: str, command: str, status: str) -> None:
        self.command = command
        self.status = status
        meaning = STATUS_MEANINGS.get(status, "unknown status")
        super().__init__(device, f"{command!r} refused with status {status!r} ({meaning})")


class SensorNotReady(LidarRefused):
    """TM0 refused with status 10 outside a stream: the sensor is still booting."""


@dataclass
class LidarStats:
    """Counters of what the client saw (mutable, read them any time)."""

    scans: int = 0
    checksum_errors: int = 0
    protocol_errors: int = 0
    refusals: int = 0  # well-formed replies with an error status
    boot_waits: int = 0  # start() attempts that found the sensor booting
    foreign_scans: int = 0  # stream replies of a stream this connection did not ask for
    unexpected_replies: int = 0
    scans_dropped: int = 0  # the consumer was slower than the sensor
    disconnects: int = 0
    reconnects: int = 0
    reconnect_failures: int = 0
    clock_corrections: int = 0


# Garbage on the wire can make an error message kilobytes long: logs get the start and a count.
LOG_TEXT_CHARS = 80


def clip_for_log(text: str, limit: int = LOG_TEXT_CHARS) -> str:
    """``text`` cut to ``limit`` chars, with how long it was when cut."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def strip_device(err: DeviceError) -> str:
    text = str(err)
    prefix = f"{err.device}: "
    return text[len(prefix):] if text.startswith(prefix) else text



class _Link:
    """One TCP connection: the reader task, the commands waiting for replies, the stream flag."""

    def __init__(self, lidar: HokuyoLidar, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter) -> None:
        self._lidar = lidar
        self._reader = reader
        self._writer = writer
        self._framer = ReplyFramer()
        self._pending: deque[tuple[bytes, asyncio.Future[Reply]]] = deque()
        self.streaming = False
        # Echo prefix (code + first 11 param chars) of the stream this link asked for: stream
        # replies of any other (one a dead host left running) are not this client's scans.
        self.stream_prefix: bytes | None = None
        self.reason: DeviceError | None = None
        self._closed = asyncio.Event()
        self._task = asyncio.create_task(self._read_loop(), name="hokuyo-reader")

    @property
    def is_closed(self) -> bool:
        return self._closed.is_set()

    async def wait_closed(self) -> DeviceError:
        await self._closed.wait()
        assert self.reason is not None
        return self.reason

    async def request(self, command: bytes) -> Reply:
        """Send one command line and wait for the reply that echoes it."""
        lidar = self._lidar
        if self.reason is not None:
            raise type(self.reason)(lidar.device, strip_device(self.reason))
        echo = command.rstrip(b"\n")
        future: asyncio.Future[Reply] = asyncio.get_running_loop().create_future()
        entry = (echo, future)
        self._pending.append(entry)
        try:
            self._writer.write(command)
            await self._writer.drain()
            return await within(future, lidar.silence_s)
        except TimeoutError as err:
            raise DeviceTimeout(lidar.device, f"no reply to {echo.decode()!r} within "
                                              f"{lidar.silence_s * 1000:.0f} ms") from err
        except (ConnectionError, OSError) as err:
            raise DeviceDetached(lidar.device, f"connection lost while sending {echo.decode()!r}: {err}") from err
        finally:
            with contextlib.suppress(ValueError):
                self._pending.remove(entry)
            if not future.done():
                future.cancel()

    async def close(self) -> None:
        if not self._task.done():
            self._task.cancel()
        await asyncio.wait([self._task])
        self._finish(DeviceDetached(self._lidar.device, "closed by the host"))
        with contextlib.suppress(ConnectionError, OSError):
            await self._writer.wait_closed()

    def _finish(self, reason: DeviceError) -> None:
        if self.reason is None:
            self.reason = reason
        for _, future in self._pending:
            if not future.done():
                future.set_exception(type(reason)(self._lidar.device, strip_device(reason)))
        self._writer.close()
        self._closed.set()

    async def _read_loop(self) -> None:
        lidar = self._lidar
        reason: DeviceError
        try:
            while True:
                try:
                    data = await within(self._reader.read(65536), lidar.silence_s)
                except TimeoutError:
                    if self.streaming or self._pending:
                        reason = DeviceTimeout(lidar.device, f"silent for {lidar.silence_s * 1000:.0f} ms")
                        break
                    continue
                if not data:
                    reason = DeviceDetached(lidar.device, "connection closed by the sensor")
                    break
                for item in self._framer.feed(data):
                    if isinstance(item, FramingError):
                        lidar._protocol_error(item, b"")
                    else:
                        self._dispatch(item)
        except (ConnectionError, OSError) as err:
            reason = DeviceDetached(lidar.device, f"connection lost: {err}")
        # A silent or broken peer: drop the connection so the reconnect task takes over.
        self._finish(reason)

    def _dispatch(self, raw: bytes) -> None:
        lidar = self._lidar
        echo = raw.split(b"\n", 1)[0]
        try:
            reply = parse_reply(raw)
        except ScipError as err:
            if isinstance(err, ChecksumError):
                lidar._checksum_error(err, echo)
            else:
                lidar._protocol_error(err, echo)
            self._fail_pending(echo, err)
            return
        if reply.status == "99" and reply.code in STREAM_CODES:
            if self.stream_prefix is not None and reply.echo.startswith(self.stream_prefix):
                lidar._on_stream_reply(reply)
            else:
                lidar.stats.foreign_scans += 1
            return
        for e, future in self._pending:
            if e == reply.echo and not future.done():
                future.set_result(reply)
                return
        lidar.stats.unexpected_replies += 1
        lidar._log.warning("lidar unexpected reply", echo=echo[:32].decode("ascii", "replace"),
                           status=reply.status)

    def _fail_pending(self, echo: bytes, err: ScipError) -> None:
        for e, future in self._pending:
            if e == echo and not future.done():
                future.set_exception(err)
                return
