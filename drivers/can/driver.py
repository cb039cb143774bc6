"""The drive over CAN: :class:`CanDrive` implements :class:`marted.hal.Drive` with python-can.

The daemon hands in wheel speeds with :meth:`CanDrive.send`, which sends a changed one at once; a
periodic task repeats the latest with a fresh rolling counter and CRC, and a reader (:mod:`.bus`)
delivers odometry, speeds, status and heartbeats. The drive stops (zero speed, enable off)
whenever it cannot vouch for the wheels: the command is older than ``can.command_timeout_ms``; a
controller stream is not fresh (a frame is fresh only if its rolling counter advanced, so a
silent or stuck controller faults within ``can.odometry_timeout_ms``); bus-off or error-passive
(SocketCAN error frames), a failed send or a dead reader (held ``can.fault_hold_ms`` and until
the controller is heard; the bus is reopened with backoff); the controller reports a hard fault.
A bus that reports no errors (slcan) and goes silent while commanding is reopened with backoff
too, which restarts the adapter's controller. Other error frames are counted per kind and logged
at most every 10 s; they do not hold the wheels. The controller's own 250 ms deadman stops the
wheels if this process dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from typing import TYPE_CHECKING

import can

from marted.clock import sleep_until
from marted.errors import DeviceNotFound
from marted.messages import DriveCommand, WheelOdometry

from .bus import BusPort, open_bus_async
from .codec import (
    CONTROLLER_STATUS_ID,
    DRIVE_COMMAND_ID,
    HEARTBEAT_BASE_ID,
    WHEEL_ODOMETRY_ID,
    WHEEL_SPEED_ID,
    CodecError,
    ControllerState,
    ControllerStatusFrame,
    CounterCheck,
    DriveCodec,
    HeartbeatFrame,
    NmtState,
    WheelOdometryFrame,
    WheelSpeedFrame,
    wrap_delta,
)
from .errorframes import HOLDING_BUS_CONDITIONS, decode_error_frame
from .health import SILENT_WHEN_BUS_OFF, DriveStats, ErrorFrameCounter, log_transitions, must_stop

if TYPE_CHECKING:
    from marted.clock import Clock
    from marted.config import Config

log = logging.getLogger(__name__)

_SEND_TIMEOUT_S = 0.01

_STREAMS = ("odometry", "speed", "status")


class CanDrive:
    """Skid-steer drive over CAN (see the module docstring for when the wheels are stopped)."""

    def __init__(self, config: Config, clock: Clock) -> None:
        self._cfg = config.can
        self._clock = clock
        self._period_s = config.tasks.drive_period_ms / 1000.0
        self._codec = DriveCodec.from_file(self._cfg.dbc_path)
        self._port: BusPort | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._command: DriveCommand | None = None
        self._command_at_s = -math.inf
        self._counter = 0
        # Odometry unwrap: last wire values and the continuous totals built from them.
        self._wire_travel: tuple[float, float] | None = None
        self._left_m = self._right_m = self._left_m_s = self._right_m_s = 0.0
        self._checks = {name: CounterCheck() for name in _STREAMS}
        # Per stream: the last frame whose counter advanced, and the last one that repeated.
        self._fresh_at_s = dict.fromkeys(_STREAMS, -math.inf)
        self._repeated_at_s = dict.fromkeys(_STREAMS, -math.inf)
        odometry_timeout_s = self._cfg.odometry_timeout_ms / 1000.0
        self._timeouts_s = {"odometry": odometry_timeout_s, "speed": odometry_timeout_s,
                            "status": self._cfg.status_timeout_ms / 1000.0}
        self._controller_faults: tuple[str, ...] = ()
        self._controller_state = ControllerState.INIT
        self._controller_heard_s = -math.inf
        self._controller_nmt: NmtState | None = None
        self._bus_faults: dict[str, float] = {}
        self._bus_off_at_s: float | None = None
        self._bus_offs = self._bus_off_recoveries = 0
        self._last_bus_off_s = math.nan
        # Buses that report no errors (slcan): silence while commanding stands for bus-off.
        self._silence_reopens = self._cfg.interface in SILENT_WHEN_BUS_OFF
        self._opened_at_s = -math.inf
        self._silent_at_s: float | None = None
        self._silences = self._silence_recoveries = 0
        self._last_silence_s = math.nan
        self._errors = ErrorFrameCounter()
        self._reader_dead = False
        self._next_reopen_s = math.inf
        self._reopen_backoff_s = self._cfg.reopen_initial_ms / 1000.0
        self._active_faults: tuple[str, ...] = ()
        self._frames_sent = self._sends_failed = self._frames_bad = self._tx_overruns = self._reopens = 0
        self._last_sent: tuple[float, float, bool] = (0.0, 0.0, False)


    async def start(self) -> None:
        if self._tasks:
            return
        loop = asyncio.get_running_loop()
        bus = await open_bus_async(self._cfg)
        self._port = BusPort(bus, loop)
        self._opened_at_s = self._clock.now_s()
        self._reader_dead = False
        self._tasks = [
            asyncio.create_task(self._rx_loop(), name="can-drive-rx"),
            asyncio.create_task(self._tx_loop(), name="can-drive-tx"),
        ]
        self._send_heartbeat(NmtState.BOOTUP)
        log.info("can drive started on %s %s", self._cfg.interface, self._cfg.channel)

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        if self._port is not None:
            # Last words: a stop command and a STOPPED heartbeat (best effort on a failing bus).
            self._send_command(0.0, 0.0, enable=False)
            self._send_heartbeat(NmtState.STOPPED)
            self._port.close()
            self._port = None

    async def send(self, command: DriveCommand) -> None:
        for name in ("left_m_s", "right_m_s"):
            value = getattr(command, name)
            if not math.isfinite(value):
                # Refused; the previous command keeps ageing, so the deadman stops the wheels.
                raise ValueError(f"drive command {name} must be finite (got {value!r})")
        self._command = command
        self._command_at_s = self._clock.now_s()
        # While driving a change goes out at once (the task's period: 12 mm at 0.25 m/s on a stop).
        if (self._tasks and self._port is not None and not self._reader_dead and self._last_sent[2]
                and (command.left_m_s, command.right_m_s, True) != self._last_sent
                and not must_stop(self.faults())):
            self._send_command(command.left_m_s, command.right_m_s, enable=True)

    def odometry(self) -> WheelOdometry:
        """Travel since :meth:`start` (unwrapped, continuous across controller reboots), the latest
        fresh speeds, and every current fault. ``t_s`` is when the last fresh odometry frame
        arrived; it is ``-inf`` (and ``odometry_stale`` is listed) until the controller is heard."""
        return WheelOdometry(
            t_s=self._fresh_at_s["odometry"],
            left_m=self._left_m,
            right_m=self._right_m,
            left_m_s=self._left_m_s,
            right_m_s=self._right_m_s,
            faults=self.faults(),
        )


    def faults(self) -> tuple[str, ...]:
        """Every current reason the drive is stopped or degraded (sorted names)."""
        now = self._clock.now_s()
        names: set[str] = set()
        if now - self._command_at_s > self._cfg.command_timeout_ms / 1000.0:
            names.add("command_stale")
        for stream, timeout_s in self._timeouts_s.items():
            if now - self._fresh_at_s[stream] > timeout_s:
                # Frames still arriving, counter not advancing: a stuck sender, not a silent one.
                stuck = now - self._repeated_at_s[stream] <= timeout_s
                names.add(f"{stream}_counter_stuck" if stuck else f"{stream}_stale")
        hold_s = self._cfg.fault_hold_ms / 1000.0
        for name, at_s in list(self._bus_faults.items()):
            if now - at_s >= hold_s and self._controller_heard_s > at_s:
                del self._bus_faults[name]
            else:
                names.add(f"bus:{name}")
        if self._bus_off_at_s is not None:
            names.add("bus:bus_off")
        if self._silent_at_s is not None:
            names.add("bus:silent")
        if self._reader_dead:
            names.add("bus:reader_failed")
        names.update(f"controller:{f}" for f in self._controller_faults)
        if self._controller_state == ControllerState.FAULT:
            names.add("controller:fault_state")
        return tuple(sorted(names))

    def stats(self) -> DriveStats:
        c = self._checks.values()
        return DriveStats(self._frames_sent, self._sends_failed, self._frames_bad,
                          sum(x.lost for x in c), sum(x.repeated for x in c), self._tx_overruns, self._reopens,
                          dict(self._errors.counts), self._bus_offs, self._bus_off_recoveries,
                          self._last_bus_off_s, self._silences, self._silence_recoveries, self._last_silence_s)

    @property
    def last_sent(self) -> tuple[float, float, bool]:
        """The (left_m_s, right_m_s, enable) last put on the bus."""
        return self._last_sent


    def _log_transitions(self, faults: tuple[str, ...]) -> None:
        log_transitions(self._active_faults, faults)
        self._active_faults = faults

    def _bus_fault(self, name: str, detail: str = "") -> None:
        if name not in self._bus_faults:
            log.warning("can bus: %s %s", name, detail)
        self._bus_faults[name] = self._clock.now_s()

    def _schedule_reopen(self, delay_s: float) -> None:
        self._reopen_backoff_s = self._cfg.reopen_initial_ms / 1000.0
        self._next_reopen_s = self._clock.now_s() + delay_s

    def _send_frame(self, arbitration_id: int, data: bytes) -> bool:
        if self._port is None:
            return False
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self._port.bus.send(msg, timeout=_SEND_TIMEOUT_S)
        except (can.CanError, OSError, ValueError) as err:
            self._sends_failed += 1
            if self._bus_off_at_s is None:  # in bus-off a full TX queue is expected, and already held
                self._bus_fault("send_failed", str(err))
            return False
        self._frames_sent += 1
        return True

    def _send_command(self, left_m_s: float, right_m_s: float, enable: bool) -> None:
        self._counter = (self._counter + 1) % 16
        data = self._codec.encode_command(left_m_s, right_m_s, enable, self._counter)
        if self._send_frame(DRIVE_COMMAND_ID, data):
            self._last_sent = (left_m_s, right_m_s, enable)

    def _send_heartbeat(self, state: NmtState) -> None:
        self._send_frame(self._codec.heartbeat_id(self._cfg.node_id), self._codec.encode_heartbeat(state))

    async def _tx_loop(self) -> None:
        heartbeat_s = self._cfg.heartbeat_period_ms / 1000.0
        next_s = self._clock.now_s()
        next_heartbeat_s = next_s
        while True:
            now = self._clock.now_s()
            self._check_silence(now)
            needs_reopen = (self._reader_dead or self._port is None or self._bus_off_at_s is not None
                            or self._silent_at_s is not None)
            if needs_reopen and now >= self._next_reopen_s:
                await self._reopen()
                self._next_reopen_s = self._clock.now_s() + self._reopen_backoff_s
                self._reopen_backoff_s = min(2.0 * self._reopen_backoff_s, self._cfg.reopen_max_ms / 1000.0)
            faults = self.faults()
            self._log_transitions(faults)
            if must_stop(faults) or self._command is None:
                self._send_command(0.0, 0.0, enable=False)
            else:
                self._send_command(self._command.left_m_s, self._command.right_m_s, enable=True)
            if now >= next_heartbeat_s:
                self._send_heartbeat(NmtState.OPERATIONAL)
                next_heartbeat_s += heartbeat_s
                if next_heartbeat_s < now:
                    next_heartbeat_s = now + heartbeat_s
            next_s += self._period_s
            if next_s < self._clock.now_s():
                # Late: count it and restart the schedule rather than send a burst.
                self._tx_overruns += 1
                next_s = self._clock.now_s() + self._period_s
            await sleep_until(self._clock, next_s)

    async def _reopen(self) -> None:
        """Replace the bus (dead reader, bus-off); on failure the port stays closed and the caller retries."""
        if self._port is not None:
            self._port.close()
            self._port = None
        try:
            bus = await open_bus_async(self._cfg)
        except DeviceNotFound as err:
            log.warning("can bus reopen failed: %s", err)
            return
        self._port = BusPort(bus, asyncio.get_running_loop())
        self._reopens += 1
        self._opened_at_s = self._clock.now_s()
        if self._reader_dead:
            self._reader_dead = False
            self._bus_fault("reopened")
        log.info("can bus reopened on %s %s", self._cfg.interface, self._cfg.channel)

    async def _rx_loop(self) -> None:
        while True:
            port = self._port
            if port is None or self._reader_dead:
                await asyncio.sleep(self._period_s)
                continue
            item = await port.queue.get()
            if port is not self._port:
                continue  # a frame from a bus since replaced
            if isinstance(item, BaseException):
                # The reader thread has ended: the bus must be reopened.
                self._reader_dead = True
                self._bus_fault("read_failed", repr(item))
                self._schedule_reopen(0.0)
                continue
            self.handle_frame(item)

    def _enter_bus_off(self, now: float) -> None:
        if self._bus_off_at_s is not None:
            return
        self._bus_off_at_s = now
        self._bus_offs += 1
        log.warning("can bus: bus-off, wheels held; reopening the bus with backoff until the controller is heard")
        self._schedule_reopen(self._cfg.reopen_initial_ms / 1000.0)

    def _check_silence(self, now: float) -> None:
        """Nothing from the controller for ``can.status_timeout_ms`` on a bus that reports no
        errors: held as ``bus:silent`` and the bus reopened with backoff (on slcan the reopen,
        ``C`` then ``O``, re-initialises the adapter's controller, which ends a bus-off)."""
        if not self._silence_reopens or self._silent_at_s is not None or self._port is None:
            return
        if now - max(self._controller_heard_s, self._opened_at_s) > self._timeouts_s["status"]:
            self._silent_at_s = now
            self._silences += 1
            log.warning("can bus: no frame from the controller for %.0f ms while commanding; wheels held, "
                        "reopening the bus with backoff", self._timeouts_s["status"] * 1000.0)
            self._schedule_reopen(0.0)

    def _heard(self, now: float) -> None:
        """A frame from the controller arrived: the bus carries traffic again."""
        self._controller_heard_s = now
        if self._bus_off_at_s is not None:
            self._last_bus_off_s = now - self._bus_off_at_s
            self._bus_off_at_s = None
            self._bus_off_recoveries += 1
            log.info("can bus: recovered from bus-off after %.3f s", self._last_bus_off_s)
        if self._silent_at_s is not None:
            self._last_silence_s = now - self._silent_at_s
            self._silent_at_s = None
            self._silence_recoveries += 1
            log.info("can bus: the controller is heard again after %.3f s of silence", self._last_silence_s)

    def handle_frame(self, msg: can.Message) -> None:
        """Apply one received frame (public so a recorded log can be replayed through it)."""
        now = self._clock.now_s()
        if msg.is_error_frame:
            for name in decode_error_frame(msg.arbitration_id, bytes(msg.data)):
                self._errors.count(name, now)
                if name == "bus_off":
                    self._enter_bus_off(now)
                elif name in HOLDING_BUS_CONDITIONS:
                    self._bus_fault(name)
            return
        if msg.is_remote_frame or msg.is_extended_id or msg.arbitration_id == DRIVE_COMMAND_ID:
            return
        try:
            frame = self._codec.decode(msg.arbitration_id, bytes(msg.data))
        except CodecError as err:
            if msg.arbitration_id in (WHEEL_ODOMETRY_ID, WHEEL_SPEED_ID, CONTROLLER_STATUS_ID,
                                      HEARTBEAT_BASE_ID + self._cfg.controller_node_id):
                self._frames_bad += 1
                log.debug("bad drive frame: %s", err)
            return
        if isinstance(frame, HeartbeatFrame):
            if frame.node_id != self._cfg.controller_node_id:
                return  # our own heartbeat echoed (udp_multicast) or another node
            # Only the change to BOOTUP resets the counter checks (a stuck node repeats its boot).
            if frame.state == NmtState.BOOTUP and self._controller_nmt != NmtState.BOOTUP:
                log.warning("motor controller (node %d) booted", frame.node_id)
                self._wire_travel = None  # its travel restarts: keep our totals continuous
                for check in self._checks.values():
                    check.reset()
            self._controller_nmt = frame.state
            self._heard(now)
            return
        if isinstance(frame, WheelOdometryFrame):
            stream = "odometry"
        elif isinstance(frame, WheelSpeedFrame):
            stream = "speed"
        elif isinstance(frame, ControllerStatusFrame):
            stream = "status"
        else:
            return
        if self._checks[stream].check(frame.counter) < 0:
            # The counter did not advance: a stuck sender repeating its last frame, not applied.
            self._repeated_at_s[stream] = now
            return
        self._fresh_at_s[stream] = now
        if isinstance(frame, WheelOdometryFrame):
            if self._wire_travel is not None:
                self._left_m += wrap_delta(frame.left_m, self._wire_travel[0])
                self._right_m += wrap_delta(frame.right_m, self._wire_travel[1])
            self._wire_travel = (frame.left_m, frame.right_m)
        elif isinstance(frame, WheelSpeedFrame):
            self._left_m_s, self._right_m_s = frame.left_m_s, frame.right_m_s
        else:
            self._controller_faults = frame.faults
            self._controller_state = frame.state
        self._heard(now)
