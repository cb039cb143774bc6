"""Hokuyo UTM-30LX-EW over TCP: an asyncio SCIP 2.0 client implementing :class:`marted.hal.Lidar`.

The client only moves bytes; framing, sums and decoding are in :mod:`.codec`. One reader task per
connection cuts the stream into replies and routes them: a data reply of the MD stream (status
99) becomes a :class:`LidarScan` in a small queue, any other reply resolves the command that is
waiting for its echo. A connection lost (closed, reset, silent for ``silence_timeout_ms``) is
re-opened by a named task with exponential backoff, repeating identification, time sync and the
stream. A scan with a bad sum char is counted, logged and skipped; the stream goes on.

Time sync sends QT first: TM0 is refused while a stream runs (UTM-30LX-EW specification, time
adjust state), so a sensor left streaming by a dead host is stopped before the sync (a QT
refused with 10 means it was left in time-adjust mode: TM2 ends that), and stream replies of a
stream this connection did not ask for are dropped. A sensor that refuses TM0 (or any setup
command) with status 10 is still booting: ``start()`` retries with bounded backoff for
``boot_timeout_ms``. Any error status is a :class:`LidarRefused` (counted in ``stats.refusals``),
never a malformed reply. The stream is ``[lidar] stream_command``: MD, or ME/ND/NE for
intensities and every echo (``LidarScan.intensities``, ``echo_ranges_m``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from marted.clock import Clock, sleep_until, within
from marted.config import Config
from marted.errors import DeviceDetached, DeviceError, DeviceNotFound, DeviceTimeout, MartedError
from marted.messages import LidarScan

from .codec import (
    DMIN_MM,
    FRONT_STEP,
    MAX_ECHOES,
    SCAN_FORMATS,
    STATUS_MEANINGS,
    STEPS_PER_REV,
    STREAM_CODES,
    ChecksumError,
    FramingError,
    Reply,
    ReplyFramer,
    ScanData,
    ScipError,
    SensorTimeMapper,
    TimeSync,
    check_sum,
    decode_int,
    decode_scan,
    distances_to_ranges,
    encode_command,
    estimate_time_offset,
    gd_params,
    md_params,
    parse_info,
    parse_reply,
)

SCAN_QUEUE_SCANS = 8  # about 200 ms of scans; a slower consumer gets the newest ones
SINGLE_SCAN_CODES = frozenset(code for code, f in SCAN_FORMATS.items() if not f.stream)


class LidarRefused(DeviceError):
    """The sensor answered a well-formed reply with an error status: it refused the command."""

    def __init__(self, device: str, command: str, status: str) -> None:
        self.command = command
        self.status = status
        meaning = STATUS_MEANINGS.get(status, "unknown status")
        super().__init__(device, f"{command!r} refused with status {status!r} ({meaning})")


class SensorNotReady(LidarRefused):
    """TM0 refused with status 10 outside a stream: the sensor is still booting."""


@dataclass(frozen=True, slots=True)
class SensorInfo:
    """What VV, PP and II report (``KEY -> VALUE``)."""

    version: Mapping[str, str]
    parameters: Mapping[str, str]
    state: Mapping[str, str]

    def _int(self, key: str, default: int) -> int:
        try:
            return int(self.parameters.get(key, default))
        except ValueError:
            return default

    @property
    def model(self) -> str:
        return self.parameters.get("MODL", "")

    @property
    def serial(self) -> str:
        return self.version.get("SERI", "")

    @property
    def dmin_mm(self) -> int:
        return self._int("DMIN", DMIN_MM)

    @property
    def steps_per_rev(self) -> int:
        return self._int("ARES", STEPS_PER_REV)

    @property
    def front_step(self) -> int:
        return self._int("AFRT", FRONT_STEP)

    @property
    def scan_period_s(self) -> float:
        return 60.0 / max(1, self._int("SCAN", 2400))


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
            raise type(self.reason)(lidar.device, _message(self.reason))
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
                future.set_exception(type(reason)(self._lidar.device, _message(reason)))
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


# Garbage on the wire can make an error message kilobytes long: logs get the start and a count.
LOG_TEXT_CHARS = 80


def clip_for_log(text: str, limit: int = LOG_TEXT_CHARS) -> str:
    """``text`` cut to ``limit`` chars, with how long it was when cut."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} chars)"


def _message(err: DeviceError) -> str:
    text = str(err)
    prefix = f"{err.device}: "
    return text[len(prefix):] if text.startswith(prefix) else text


class HokuyoLidar:
    """A UTM-30LX-EW on the network, as the daemon's :class:`marted.hal.Lidar`.

    ``start()`` connects, identifies the sensor, syncs time and starts the MD stream of the
    configured steps; ``scan()`` returns the next scan. ``identify``, ``sync_time``, ``laser_on``,
    ``laser_off``, ``get_scan`` (GD), ``start_streaming`` and ``stop_streaming`` (QT) are there
    for tools and tests.
    """

    def __init__(self, config: Config, clock: Clock, rig: Any = None) -> None:
        del rig  # a real sensor needs no simulator
        self._cfg = config.lidar
        self._clock = clock
        self.device = f"lidar {self._cfg.host}:{self._cfg.port}"
        self.silence_s = self._cfg.silence_timeout_ms * 1e-3
        self.stats = LidarStats()
        self.info: SensorInfo | None = None
        self.time_sync: TimeSync | None = None
        self._sensor_clock: SensorTimeMapper | None = None
        self._link: _Link | None = None
        self._loss_reason: DeviceError | None = None
        self._want_stream = False
        self._supervisor: asyncio.Task[None] | None = None
        self._scans: asyncio.Queue[LidarScan] = asyncio.Queue(maxsize=SCAN_QUEUE_SCANS)
        self._log = structlog.get_logger("marted.drivers.hokuyo").bind(
            host=self._cfg.host, port=self._cfg.port)

    # -- Lidar ------------------------------------------------------------------------------

    async def start(self, stream: bool = True) -> None:
        """Connect (DeviceNotFound if the sensor cannot be reached) and set up; idempotent."""
        if self._supervisor is not None:
            return
        self._want_stream = stream
        await self._open_when_ready()
        self._supervisor = asyncio.create_task(self._supervise(), name="hokuyo-reconnect")

    async def _open_when_ready(self) -> None:
        """``_open``, retried with bounded backoff while the sensor is booting (refuses with 10)."""
        cfg = self._cfg
        deadline_s = self._clock.now_s() + cfg.boot_timeout_ms * 1e-3
        backoff_s = cfg.reconnect_initial_ms * 1e-3
        while True:
            try:
                await self._open()
                return
            except LidarRefused as err:
                if err.status != "10":
                    raise
                self.stats.boot_waits += 1
                now_s = self._clock.now_s()
                if now_s >= deadline_s:
                    raise SensorNotReady(self.device, err.command, err.status) from err
                self._log.info("lidar booting, waiting", retry_in_ms=round(backoff_s * 1000))
                await sleep_until(self._clock, min(now_s + backoff_s, deadline_s))
                backoff_s = min(2.0 * backoff_s, cfg.reconnect_max_ms * 1e-3)

    async def stop(self) -> None:
        """Stop the stream (QT, best effort), close the connection, end every task."""
        self._want_stream = False
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.wait([self._supervisor])
            self._supervisor = None
        link, self._link = self._link, None
        if link is not None:
            if not link.is_closed:
                with contextlib.suppress(MartedError):
                    await link.request(encode_command("QT"))
            await link.close()

    async def scan(self) -> LidarScan:
        """The next streamed scan; DeviceTimeout after ``silence_timeout_ms`` without one."""
        if self._supervisor is None:
            raise DeviceError(self.device, "not started: call start() first")
        if self._scans.empty() and not self._want_stream:
            raise DeviceError(self.device, "not streaming: call start_streaming() first")
        try:
            return await within(self._scans.get(), self.silence_s)
        except TimeoutError as err:
            waited = f"no scan for {self.silence_s * 1000:.0f} ms"
            if self._link is None and isinstance(self._loss_reason, DeviceDetached):
                raise DeviceDetached(self.device, f"{waited}: {_message(self._loss_reason)}; "
                                                  "reconnecting") from err
            raise DeviceTimeout(self.device, waited) from err

    # -- commands ---------------------------------------------------------------------------

    async def identify(self) -> SensorInfo:
        """VV, PP and II; checks that the configured steps exist on this sensor."""
        link = self._require_link()
        version = parse_info(self._ok(await link.request(encode_command("VV"))))
        parameters = parse_info(self._ok(await link.request(encode_command("PP"))))
        state = parse_info(self._ok(await link.request(encode_command("II"))))
        info = SensorInfo(version, parameters, state)
        amin, amax = info._int("AMIN", 0), info._int("AMAX", 1080)
        if not amin <= self._cfg.first_step <= self._cfg.last_step <= amax:
            raise DeviceError(self.device, f"{info.model or 'sensor'} measures steps {amin}..{amax}; "
                                           f"[lidar] first_step/last_step ask for "
                                           f"{self._cfg.first_step}..{self._cfg.last_step}")
        self.info = info
        return info

    async def sync_time(self, samples: int = 5) -> TimeSync:
        """Offset of the sensor counter against the host clock (QT, TM0, ``samples`` x TM1, TM2).

        QT first, since TM0 is refused while a stream runs; a stream this client had running is
        started again afterwards. QT may be refused (10) by a sensor already in time-adjust mode,
        which then answers TM0 with 02; TM0 refused with 10 means the sensor is booting.
        """
        link = self._require_link()
        was_streaming = link.streaming
        link.streaming = False
        self._ok(await link.request(encode_command("QT")), ("00", "10"))
        tm0 = await link.request(encode_command("TM", "0"))
        if tm0.status == "10":
            self.stats.refusals += 1
            raise SensorNotReady(self.device, "TM0", tm0.status)
        self._ok(tm0, ("00", "02"))
        readings: list[tuple[float, int, float]] = []
        try:
            for _ in range(max(1, samples)):
                send_s = self._clock.now_s()
                reply = await link.request(encode_command("TM", "1"))
                receive_s = self._clock.now_s()
                self._ok(reply)
                lines = reply.lines()
                if len(lines) != 1 or len(lines[0]) != 5:
                    raise FramingError(f"TM1 reply needs one 4-char timestamp line (got {reply.data!r})")
                readings.append((send_s, decode_int(check_sum(lines[0])), receive_s))
        finally:
            if not link.is_closed:
                with contextlib.suppress(MartedError):
                    self._ok(await link.request(encode_command("TM", "2")), ("00", "03"))
        sync = estimate_time_offset(readings)
        self.time_sync = sync
        self._sensor_clock = SensorTimeMapper(sync)
        self._log.info("lidar time synced", offset_s=round(sync.offset_s, 6),
                       round_trip_ms=round(sync.round_trip_s * 1000, 3))
        if was_streaming and self._want_stream:
            await self._start_stream(link)
        return sync

    async def laser_on(self) -> None:
        """BM (``02`` means it was on already)."""
        self._ok(await self._require_link().request(encode_command("BM")), ("00", "02"))

    async def laser_off(self) -> None:
        """QT: laser off, any stream stopped."""
        link = self._require_link()
        self._want_stream = False
        link.streaming = False
        self._ok(await link.request(encode_command("QT")))

    async def start_streaming(self) -> None:
        """MD over the configured steps until QT (the sensor switches the laser on itself)."""
        self._want_stream = True
        await self._start_stream(self._require_link())

    async def stop_streaming(self) -> None:
        """QT while streaming; scans already on the wire stay in the queue."""
        await self.laser_off()

    async def reboot(self) -> None:
        """RB twice in a row (the first only arms it: ``01``). The sensor drops the connection
        about 1 s later and boots; the reconnect task opens it again once it answers."""
        link = self._require_link()
        self._ok(await link.request(encode_command("RB")), ("01",))
        self._ok(await link.request(encode_command("RB")))
        link.streaming = False

    async def get_scan(self, code: str = "GD") -> LidarScan:
        """One scan of the configured steps (switches the laser on first).

        ``code``: GD distances, GS (2-char), GE with intensities, HD every echo, HE both.
        """
        if code not in SINGLE_SCAN_CODES:
            raise ValueError(f"get_scan takes one of {sorted(SINGLE_SCAN_CODES)} (got {code!r})")
        link = self._require_link()
        await self.laser_on()
        reply = await link.request(encode_command(code, gd_params(self._cfg.first_step, self._cfg.last_step)))
        arrival_s = self._clock.now_s()
        self._ok(reply)
        try:
            data = decode_scan(reply)
        except ChecksumError as err:
            self._checksum_error(err, reply.echo)
            raise
        except ScipError as err:
            self._protocol_error(err, reply.echo)
            raise
        return self._to_scan(data, arrival_s)

    # -- internals --------------------------------------------------------------------------

    def _require_link(self) -> _Link:
        link = self._link
        if link is None or link.is_closed:
            reason = f" ({_message(self._loss_reason)})" if self._loss_reason else ""
            raise DeviceDetached(self.device, f"not connected{reason}")
        return link

    def _ok(self, reply: Reply, ok: Iterable[str] = ("00",)) -> Reply:
        """``reply`` if its status is one of ``ok``; otherwise count and raise LidarRefused."""
        if reply.status not in tuple(ok):
            self.stats.refusals += 1
            command = reply.echo.decode("ascii", errors="replace")
            self._log.warning("lidar command refused", command=command[:32], status=reply.status,
                              count=self.stats.refusals)
            raise LidarRefused(self.device, command, reply.status)
        return reply

    async def _start_stream(self, link: _Link) -> None:
        params = md_params(self._cfg.first_step, self._cfg.last_step)
        code = self._cfg.stream_command
        link.stream_prefix = (code + params[:11]).encode("ascii")
        self._ok(await link.request(encode_command(code, params)))
        link.streaming = True

    async def _leave_time_adjust(self, link: _Link) -> None:
        """A sensor left in time-adjust mode refuses PP and QT (10): TM2 takes it out. A booting
        sensor refuses both too; TM0 in the time sync tells that case apart."""
        if (await link.request(encode_command("QT"))).status == "10":
            self._ok(await link.request(encode_command("TM", "2")), ("00", "03", "10"))

    async def _open(self) -> None:
        cfg = self._cfg
        try:
            reader, writer = await within(
                asyncio.open_connection(cfg.host, cfg.port), cfg.connect_timeout_ms * 1e-3)
        except (OSError, TimeoutError) as err:
            raise DeviceNotFound(self.device, f"cannot connect ({err or 'timed out'}): check the "
                                              "sensor's power and cable and [lidar] host/port") from err
        link = _Link(self, reader, writer)
        self._link = link
        try:
            await self._leave_time_adjust(link)
            await self.identify()
            await self.sync_time()
            if self._want_stream:
                await self._start_stream(link)
        except BaseException:
            self._link = None
            await link.close()
            raise
        self._log.info("lidar connected", model=self.info.model if self.info else "",
                       serial=self.info.serial if self.info else "", streaming=self._want_stream)

    async def _supervise(self) -> None:
        cfg = self._cfg
        backoff_s = cfg.reconnect_initial_ms * 1e-3
        while True:
            link = self._link
            if link is not None:
                reason = await link.wait_closed()
                self._link = None
                self._loss_reason = reason
                self.stats.disconnects += 1
                self._log.warning("lidar connection lost", reason=clip_for_log(_message(reason)))
            await asyncio.sleep(backoff_s)
            try:
                await self._open()
            except MartedError as err:
                self.stats.reconnect_failures += 1
                self._log.warning("lidar reconnect failed", error=clip_for_log(str(err)),
                                  retry_in_ms=round(backoff_s * 2000))
                backoff_s = min(2.0 * backoff_s, cfg.reconnect_max_ms * 1e-3)
                continue
            self.stats.reconnects += 1
            backoff_s = cfg.reconnect_initial_ms * 1e-3
            self._log.info("lidar reconnected", reconnects=self.stats.reconnects)

    def _on_stream_reply(self, reply: Reply) -> None:
        arrival_s = self._clock.now_s()
        try:
            data = decode_scan(reply)
        except ChecksumError as err:
            self._checksum_error(err, reply.echo)
            return
        except ScipError as err:
            self._protocol_error(err, reply.echo)
            return
        scan = self._to_scan(data, arrival_s)
        if self._scans.full():
            self._scans.get_nowait()
            self.stats.scans_dropped += 1
        self._scans.put_nowait(scan)

    def _to_scan(self, data: ScanData, arrival_s: float) -> LidarScan:
        info = self.info
        ares = info.steps_per_rev if info else STEPS_PER_REV
        front = info.front_step if info else FRONT_STEP
        step_rad = 2.0 * math.pi / ares
        req = data.request
        cluster = max(1, req.cluster)
        if self._sensor_clock is None:
            t_s = arrival_s
        else:
            t_s = self._sensor_clock.to_host_s(data.timestamp_ms, arrival_s)
            self.stats.clock_corrections = self._sensor_clock.corrections
        dmin_mm = info.dmin_mm if info else DMIN_MM
        ranges_m, codes = distances_to_ranges(data.values, dmin_mm)
        intensities = None if data.intensities is None else data.intensities.astype(np.float64)
        echo_ranges_m = echo_intensities = None
        if data.echoes is not None:
            echo_mm = np.zeros((len(data.echoes), MAX_ECHOES), dtype=np.uint32)
            for k, step in enumerate(data.echoes):
                echo_mm[k, :len(step)] = step
            echo_ranges_m = np.where(echo_mm >= dmin_mm, echo_mm * 1e-3, np.nan)
            if data.echo_intensities is not None:
                echo_intensities = np.zeros(echo_mm.shape, dtype=np.float64)
                for k, step in enumerate(data.echo_intensities):
                    echo_intensities[k, :len(step)] = step
        self.stats.scans += 1
        return LidarScan(
            t_s=t_s,
            device_t_ms=data.timestamp_ms,
            first_step=req.first_step,
            # A cluster of c steps is reported at its middle.
            angle_min_rad=(req.first_step + 0.5 * (cluster - 1) - front) * step_rad,
            angle_increment_rad=cluster * step_rad,
            ranges_m=ranges_m,
            codes=codes,
            scan_period_s=info.scan_period_s if info else 0.025,
            intensities=intensities,
            echo_ranges_m=echo_ranges_m,
            echo_intensities=echo_intensities,
        )

    def _checksum_error(self, err: ChecksumError, echo: bytes) -> None:
        self.stats.checksum_errors += 1
        self._log.warning("lidar bad checksum, reply skipped", echo=echo[:32].decode("ascii", "replace"),
                          error=clip_for_log(str(err)), count=self.stats.checksum_errors)

    def _protocol_error(self, err: ScipError, echo: bytes) -> None:
        self.stats.protocol_errors += 1
        self._log.warning("lidar malformed reply, skipped", echo=echo[:32].decode("ascii", "replace"),
                          error=clip_for_log(str(err)), count=self.stats.protocol_errors)
