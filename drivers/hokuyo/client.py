"""Hokuyo UTM-30LX-EW over TCP: an asyncio SCIP 2.0 client implementing :class:`marted.hal.Lidar`.

The client only moves bytes (encoding in :mod:`.codec`, the connection's reader in :mod:`.link`).
Stream scans (``[lidar] stream_command``: MD, or ME/ND/NE for intensities and every echo) land in
a small queue; a lost connection is re-opened by a named task with exponential backoff, repeating
identification, time sync and the stream. A scan with a bad sum char is counted and skipped.
Time sync sends QT first, since TM0 is refused while a stream runs (UTM-30LX-EW specification,
time-adjust state): a sensor left streaming by a dead host is stopped first (a QT refused with 10
means it was left in time-adjust mode: TM2 ends that). TM0 refused with 10 means the sensor is
booting: ``start()`` retries with bounded backoff for ``boot_timeout_ms``. Any error status is a
:class:`LidarRefused` (counted in ``stats.refusals``), never a malformed reply.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import structlog

from marted.clock import Clock, sleep_until, within
from marted.config import Config
from marted.errors import DeviceDetached, DeviceError, DeviceNotFound, DeviceTimeout, MartedError
from marted.messages import LidarScan

from .codec import (
    DMIN_MM,
    FRONT_STEP,
    STEP_COUNT,
    STEPS_PER_REV,
    ChecksumError,
    FramingError,
    ScipError,
    check_sum,
    decode_int,
    encode_command,
    gd_params,
    md_params,
)
from .link import LidarRefused, LidarStats, SensorNotReady, _Link, clip_for_log, strip_device
from .replies import Reply, parse_info
from .scans import SCAN_FORMATS, ScanData, decode_scan, to_lidar_scan
from .timesync import SensorTimeMapper, TimeSync, estimate_time_offset

SCAN_QUEUE_SCANS = 8  # about 200 ms of scans; a slower consumer gets the newest ones
SINGLE_SCAN_CODES = frozenset(code for code, f in SCAN_FORMATS.items() if not f.stream)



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




class HokuyoLidar:
    """A UTM-30LX-EW on the network, as the daemon's :class:`marted.hal.Lidar`.

    ``start()`` connects, identifies the sensor, syncs time and starts the MD stream of the
    configured steps; ``scan()`` returns the next scan. ``identify``, ``sync_time``, ``laser_on``,
    ``laser_off``, ``get_scan`` (GD), ``start_streaming`` and ``stop_streaming`` (QT) are there
    for tools and tests.
    """

    def __init__(self, config: Config, clock: Clock) -> None:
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
                raise DeviceDetached(self.device, f"{waited}: {strip_device(self._loss_reason)}; "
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
        amin, amax = info._int("AMIN", 0), info._int("AMAX", STEP_COUNT - 1)
        if not amin <= self._cfg.first_step <= self._cfg.last_step <= amax:
            raise DeviceError(self.device, f"{info.model or 'sensor'} measures steps {amin}..{amax}; "
                                           f"[lidar] first_step/last_step ask for "
                                           f"{self._cfg.first_step}..{self._cfg.last_step}")
        self.info = info
        return info

    async def sync_time(self, samples: int = 16) -> TimeSync:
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
            reason = f" ({strip_device(self._loss_reason)})" if self._loss_reason else ""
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
                self._log.warning("lidar connection lost", reason=clip_for_log(strip_device(reason)))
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
        if self._sensor_clock is None:
            t_s = arrival_s
        else:
            t_s = self._sensor_clock.to_host_s(data.timestamp_ms, arrival_s)
            self.stats.clock_corrections = self._sensor_clock.corrections
        self.stats.scans += 1
        if info is None:
            return to_lidar_scan(data, t_s)
        return to_lidar_scan(data, t_s, steps_per_rev=info.steps_per_rev, front_step=info.front_step,
                             dmin_mm=info.dmin_mm, scan_period_s=info.scan_period_s)

    def _checksum_error(self, err: ChecksumError, echo: bytes) -> None:
        self.stats.checksum_errors += 1
        self._log.warning("lidar bad checksum, reply skipped", echo=echo[:32].decode("ascii", "replace"),
                          error=clip_for_log(str(err)), count=self.stats.checksum_errors)

    def _protocol_error(self, err: ScipError, echo: bytes) -> None:
        self.stats.protocol_errors += 1
        self._log.warning("lidar malformed reply, skipped", echo=echo[:32].decode("ascii", "replace"),
                          error=clip_for_log(str(err)), count=self.stats.protocol_errors)
