"""An asyncio TCP server that answers like a Hokuyo UTM-30LX-EW speaking SCIP 2.0.

Scans come from a :class:`ScanSource` (:mod:`.scan_source`); the head measures every 25 ms from
``start()`` on, whether or not a client asks (as the sensor's head turns), so a GD after a long
idle gets the next scan instead of a catch-up stall. The commands are in :mod:`.commands`, the
client connection and its fault injector in :mod:`.session`, the reply payloads in
:mod:`.payload`. One client is served at a time: a new connection replaces the old one, and a
running stream goes on to the new client. The sensor's crystal runs ``drift_ppm`` fast or slow
against the host clock (the 24-bit counter follows it), and each reply leaves after a send delay
drawn uniformly from ``send_delay_ms`` = (mean, spread). Faults can be injected while a client is
connected: drop the connection, corrupt a sum char, stall, send garbage, truncate a reply. With
:class:`SimScanSource` the simulator's ``sim.faults.lidar_disconnect_at_s`` window pulls the
cable: the client is dropped and connections are refused until the window ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import structlog

from marted.clock import Clock

from .codec import STEP_COUNT, TIMESTAMP_MODULUS, Command
from .commands import PP_REPLY, ScipCommands, SensorIdentity
from .payload import EchoScan, echo_model, encode_scan_payload
from .scan_source import (
    SCAN_PERIOD_S,
    ScanSource,
    SimScanRecord,
    SimScanSource,
    SyntheticScanSource,
    ranges_to_distances,
    source_link_down,
)
from .scans import MAX_ECHOES
from .session import _Session

# The emulator's public names, wherever they are defined.
__all__ = ["PP_REPLY", "SCAN_PERIOD_S", "EchoScan", "EmulatorStats", "ScanSource", "ScipEmulator",
           "SensorIdentity", "SentScan", "SimScanRecord", "SimScanSource", "SyntheticScanSource", "echo_model",
           "encode_scan_payload", "ranges_to_distances"]

MAX_DRIFT_PPM = 1000.0  # a crystal worse than 0.1 % is a broken sensor, not drift
STREAM_BACKLOG_SCANS = 40  # scans a slow stream may fall behind the head before the oldest go


@dataclass
class EmulatorStats:
    connections: int = 0
    commands: int = 0
    scans_sent: int = 0
    scans_dropped_stalled: int = 0
    checksums_corrupted: int = 0
    refused: int = 0  # commands answered with an error status before their handler ran
    reboots: int = 0
    scans_measured: int = 0  # by the head, sent or not
    scans_dropped_backlog: int = 0  # a stream that fell STREAM_BACKLOG_SCANS behind the head


@dataclass(frozen=True, slots=True)
class SentScan:
    """A scan as sent: its 24-bit counter stamp, its true time on the emulator's clock and when
    its reply was written (after the send delay)."""

    counter_ms: int
    t_true_s: float
    sent_s: float


_Scan = npt.NDArray[np.uint32] | EchoScan
_Measured = tuple[int, float, _Scan] | Exception


def _checked_scan(values: Any) -> _Scan:
    """A source's scan as the replies take it: 1081 distances, or every echo of 1081 steps."""
    if isinstance(values, EchoScan):
        for name, a in (("distances_mm", values.distances_mm), ("intensities", values.intensities)):
            if a.shape != (STEP_COUNT, MAX_ECHOES):
                raise ValueError(f"scan source returned {name} of shape {a.shape}, "
                                 f"expected ({STEP_COUNT}, {MAX_ECHOES})")
        return values
    v = np.asarray(values)
    if v.shape != (STEP_COUNT,):
        raise ValueError(f"scan source returned shape {v.shape}, expected ({STEP_COUNT},)")
    return v.astype(np.uint32)


class ScipEmulator:
    """A UTM-30LX-EW on a TCP port (``port=0``: an ephemeral one, see :attr:`port`)."""

    def __init__(self, source: ScanSource, clock: Clock, *, host: str = "127.0.0.1", port: int = 0,
                 identity: SensorIdentity | None = None, counter_start_ms: int = 0,
                 boot_s: float = 0.0, drift_ppm: float = 0.0,
                 send_delay_ms: tuple[float, float] = (0.0, 0.0), seed: int = 0,
                 scan_log: int = 0) -> None:
        if not math.isfinite(drift_ppm) or abs(drift_ppm) > MAX_DRIFT_PPM:
            raise ValueError(f"drift_ppm must be within +-{MAX_DRIFT_PPM:g} (got {drift_ppm})")
        mean_ms, spread_ms = send_delay_ms
        if not (math.isfinite(mean_ms) and math.isfinite(spread_ms) and 0.0 <= spread_ms <= mean_ms <= 1000.0):
            raise ValueError(f"send_delay_ms (mean, spread) needs 0 <= spread <= mean <= 1000 "
                             f"(got {send_delay_ms})")
        self.source = source
        self.drift_ppm = drift_ppm
        self.send_delay_ms = (mean_ms, spread_ms)
        self._rng = np.random.default_rng(seed)
        # The last scan_log scans sent, with their true times (checks of the client's clock).
        self.scan_log: deque[SentScan] = deque(maxlen=max(0, scan_log))
        self._subscribers: set[asyncio.Queue[_Measured]] = set()
        self._head_task: asyncio.Task[None] | None = None
        self.clock = clock
        self.host = host
        self.port = port
        self.identity = identity or SensorIdentity()
        # The sensor counter reads counter_start_ms at clock time 0 (tests start it near the wrap).
        self.counter_start_ms = counter_start_ms % TIMESTAMP_MODULUS
        self.stats = EmulatorStats()
        self.laser_on = False
        self.time_adjust = False
        # Booting (answers 10 to all but VV, PP and II) for boot_s after start() and every reboot.
        self.boot_s = boot_s
        self._boot_until_s = -math.inf
        self._rb_armed = False
        self._rebooting = False
        self._reboot_task: asyncio.Task[None] | None = None
        # A stream whose client went away: the sensor still streams, to the next client.
        self._orphan_stream: tuple[Command, tuple[int, ...]] | None = None
        self.commands = ScipCommands(self)
        self._server: asyncio.Server | None = None
        self._session: _Session | None = None
        self._sessions: set[_Session] = set()
        self._stopping = False
        self._session_tasks: set[asyncio.Task[Any]] = set()
        self._unstalled = asyncio.Event()
        self._unstalled.set()
        self._stall_handle: asyncio.TimerHandle | None = None
        self._corrupt_next = 0
        self._truncate_next = False
        self._truncate_then_drop = False
        self._log = structlog.get_logger("marted.drivers.hokuyo.emulator")

    # -- lifecycle --------------------------------------------------------------------------

    async def start(self) -> tuple[str, int]:
        self._boot_until_s = self.clock.now_s() + self.boot_s
        warm_up = getattr(self.source, "warm_up", None)
        if callable(warm_up):
            warm_up()
        self._head_task = asyncio.create_task(self._head(), name="scip-emulator-head")
        self._server = await asyncio.start_server(self._on_connect, self.host, self.port)
        sock = self._server.sockets[0].getsockname()
        self.host, self.port = str(sock[0]), int(sock[1])
        self._log.info("lidar emulator listening", host=self.host, port=self.port)
        return self.host, self.port

    async def stop(self) -> None:
        self._stopping = True
        if self._server is not None:
            self._server.close()
        if self._stall_handle is not None:
            self._stall_handle.cancel()
        if self._reboot_task is not None:
            self._reboot_task.cancel()
            await asyncio.wait([self._reboot_task])
            self._reboot_task = None
            self._rebooting = False
        if self._head_task is not None:
            self._head_task.cancel()
            await asyncio.wait([self._head_task])
            self._head_task = None
        self._unstalled.set()
        # Aborting the transports ends every session's read loop by itself; cancelling is the
        # last resort for one stuck elsewhere.
        for session in list(self._sessions):
            session.abort()
        tasks = list(self._session_tasks)
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=1.0)
            for task in stuck:
                task.cancel()
            if stuck:
                await asyncio.wait(stuck)
        self._orphan_stream = None
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None
        self._stopping = False

    async def __aenter__(self) -> ScipEmulator:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def streaming(self) -> bool:
        s = self._session
        return s is not None and s.stream_task is not None and not s.stream_task.done()

    @property
    def booting(self) -> bool:
        return self.clock.now_s() < self._boot_until_s

    @property
    def connected(self) -> bool:
        return self._session is not None and not self._session.closed

    def sensor_ms(self, t_s: float) -> int:
        """The sensor's own ms at clock time ``t_s``: its crystal runs ``drift_ppm`` fast."""
        return math.floor(t_s * 1000.0 * (1.0 + self.drift_ppm * 1e-6) + 1e-6)

    def counter_ms(self, t_ms: int) -> int:
        """The 24-bit counter at clock time ``t_ms`` (ms)."""
        return (self.sensor_ms(t_ms * 1e-3) + self.counter_start_ms) % TIMESTAMP_MODULUS

    def _send_delay_s(self) -> float:
        mean_ms, spread_ms = self.send_delay_ms
        if mean_ms <= 0.0:
            return 0.0
        return float(self._rng.uniform(mean_ms - spread_ms, mean_ms + spread_ms)) * 1e-3

    # -- fault injection --------------------------------------------------------------------

    def drop_connection(self) -> None:
        """Close the client's connection now (a cable pulled or the sensor rebooting)."""
        if self._session is not None:
            self._session.abort()

    def corrupt_checksums(self, scans: int = 1) -> None:
        """Give the next ``scans`` scan replies one wrong sum char each."""
        self._corrupt_next += scans

    def stall(self, duration_s: float | None = None) -> None:
        """Stop answering and streaming (for ``duration_s``, or until :meth:`resume`)."""
        self._unstalled.clear()
        if self._stall_handle is not None:
            self._stall_handle.cancel()
            self._stall_handle = None
        if duration_s is not None:
            self._stall_handle = asyncio.get_running_loop().call_later(duration_s, self.resume)

    def resume(self) -> None:
        self._unstalled.set()
        self._stall_handle = None

    @property
    def stalled(self) -> bool:
        return not self._unstalled.is_set()

    def send_garbage(self, data: bytes = b"\x00\xff#GARBAGE~\x7f\x13") -> None:
        """Write bytes that are no reply between two replies."""
        if self._session is not None and not self._session.closed:
            self._session.writer.write(data)

    def truncate_next_reply(self, then_drop: bool = False) -> None:
        """Send only the first half of the next reply, then a blank line (or drop the link)."""
        self._truncate_next = True
        self._truncate_then_drop = then_drop

    # -- protocol ---------------------------------------------------------------------------

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._session_tasks.add(task)
        if self._session is not None:
            self._session.abort()
        if source_link_down(self.source, self.clock.now_s()):
            writer.transport.abort()  # the simulated cable is pulled
            if task is not None:
                self._session_tasks.discard(task)
            return
        session = _Session(self, reader, writer)
        self._session = session
        self._sessions.add(session)
        self.stats.connections += 1
        if self._orphan_stream is not None:
            cmd, p = self._orphan_stream
            self._orphan_stream = None
            self.commands.launch_stream(session, cmd, p)
        try:
            await session.run()
        except asyncio.CancelledError:
            # Cancelled by stop(): end quietly (asyncio's server callback would log it as an error).
            if not self._stopping:
                raise
        finally:
            self._sessions.discard(session)
            if self._session is session:
                self._session = None
            if task is not None:
                self._session_tasks.discard(task)

    async def _head(self) -> None:
        """The turning head: every scan is measured at its time and handed to whoever waits."""
        while True:
            item: _Measured
            try:
                t_ms, values = await self.source.next_scan()
                item = (self.counter_ms(int(t_ms)), int(t_ms) * 1e-3, _checked_scan(values))
                self.stats.scans_measured += 1
            except (ValueError, TypeError) as err:  # a scan source that breaks its contract
                item = err
            for queue in self._subscribers:
                if queue.full():
                    queue.get_nowait()
                    self.stats.scans_dropped_backlog += 1
                queue.put_nowait(item)
            if isinstance(item, Exception):
                await asyncio.sleep(SCAN_PERIOD_S)

    @contextlib.contextmanager
    def _scans(self) -> Iterator[asyncio.Queue[_Measured]]:
        """The scans the head measures from now on, in order, while the block runs."""
        queue: asyncio.Queue[_Measured] = asyncio.Queue(STREAM_BACKLOG_SCANS)
        self._subscribers.add(queue)
        try:
            yield queue
        finally:
            self._subscribers.discard(queue)

    @staticmethod
    async def _measure(queue: asyncio.Queue[_Measured]) -> tuple[int, float, _Scan]:
        item = await queue.get()
        if isinstance(item, Exception):
            raise ValueError(str(item)) from item
        return item

    def _log_sent(self, counter: int, t_true_s: float) -> None:
        self.stats.scans_sent += 1
        if self.scan_log.maxlen:
            self.scan_log.append(SentScan(counter, t_true_s, self.clock.now_s()))

