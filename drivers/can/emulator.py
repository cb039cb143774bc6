"""A motor-controller node for the drive bus, with the faults a real one shows.

:class:`MotorControllerEmulator` sits on a python-can bus like the real controller: it takes
``DriveCommand`` frames (CRC and rolling counter checked; a repeated counter does not refresh its
deadman) and sends ``WheelOdometry`` and ``WheelSpeed`` every 20 ms, ``ControllerStatus`` every
100 ms and a CANopen heartbeat every 200 ms (the DBC cycle times). Clamping and the 250 ms deadman
are the simulated drive's (:class:`marted.sim.drive_model.DriveModel`). Fidelity: each side is a
speed loop under an acceleration limit (:class:`WheelModel`), with no load or slip; motor current
is a speed/acceleration proxy; no arbitration, bit timing or error counters. Faults: hard
controller faults, silence, corrupted CRCs, a stuck sender repeating its frames byte for byte
(:meth:`~MotorControllerEmulator.stick`), and bus-off, for which the node also plays the host's
CAN controller: it puts the SocketCAN error frames the kernel would deliver on the bus and cuts
itself off both ways until the restart (as ``restart-ms`` does). The slcan adapter is in
:mod:`.slcan`; ``marted can-emulator`` runs both standalone.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from typing import TYPE_CHECKING

import can

from marted.clock import sleep_until
from marted.config import RoverConfig, SimDriveConfig
from marted.sim.drive_model import DriveModel

from .bus import BusPort
from .codec import (
    CONTROLLER_STATUS_ID,
    DRIVE_COMMAND_ID,
    FAULT_NAMES,
    WHEEL_ODOMETRY_ID,
    WHEEL_SPEED_ID,
    CodecError,
    ControllerState,
    CounterCheck,
    DriveCodec,
    DriveCommandFrame,
    HeartbeatFrame,
    NmtState,
)
from .errorframes import encode_error_frame

if TYPE_CHECKING:
    from marted.clock import Clock

log = logging.getLogger(__name__)

_DBC_CONTROLLER_HEARTBEAT_ID = 0x710  # HeartbeatMotorCtrl in the DBC (node 16): its cycle time
_PROTECTED_IDS = (WHEEL_ODOMETRY_ID, WHEEL_SPEED_ID, CONTROLLER_STATUS_ID)  # what a stuck sender repeats
_HARD_FAULTS = frozenset(FAULT_NAMES) - {"command_timeout", "command_invalid"}


class WheelModel:
    """Left and right wheel speeds track their set points under an acceleration limit."""

    def __init__(self, max_accel_m_s2: float = 0.8, max_speed_m_s: float = 0.4) -> None:
        self.max_accel_m_s2 = max_accel_m_s2
        self.max_speed_m_s = max_speed_m_s
        self.left_m = 0.0
        self.right_m = 0.0
        self.left_m_s = 0.0
        self.right_m_s = 0.0
        self.left_accel_m_s2 = 0.0
        self.right_accel_m_s2 = 0.0

    def _side(self, v: float, target: float, dt_s: float, decel_m_s2: float | None) -> tuple[float, float]:
        target = min(self.max_speed_m_s, max(-self.max_speed_m_s, target))
        dv_max = (self.max_accel_m_s2 if decel_m_s2 is None else decel_m_s2) * dt_s
        v_new = v + min(dv_max, max(-dv_max, target - v))
        return v_new, (v_new - v) / dt_s

    def step(self, dt_s: float, left_target_m_s: float, right_target_m_s: float,
             decel_m_s2: float | None = None) -> None:
        """Advance ``dt_s``; ``decel_m_s2`` replaces the acceleration limit (a brake)."""
        if dt_s <= 0.0:
            return
        left_v, self.left_accel_m_s2 = self._side(self.left_m_s, left_target_m_s, dt_s, decel_m_s2)
        right_v, self.right_accel_m_s2 = self._side(self.right_m_s, right_target_m_s, dt_s, decel_m_s2)
        # Trapezoidal integration of travel over the step.
        self.left_m += 0.5 * (self.left_m_s + left_v) * dt_s
        self.right_m += 0.5 * (self.right_m_s + right_v) * dt_s
        self.left_m_s, self.right_m_s = left_v, right_v

    def currents_a(self) -> tuple[float, float]:
        def amps(v: float, a: float) -> float:
            return 0.8 + 6.0 * abs(v) + 4.0 * abs(a)

        return amps(self.left_m_s, self.left_accel_m_s2), amps(self.right_m_s, self.right_accel_m_s2)


def _check_duration(what: str, duration_s: float) -> None:
    if not duration_s > 0.0:  # also refuses nan
        raise ValueError(f"{what} duration_s must be > 0 (got {duration_s!r})")


class MotorControllerEmulator:
    """The drive motor controller as a bus node (see the module docstring, "Fidelity")."""

    def __init__(self, bus: can.BusABC, codec: DriveCodec, clock: Clock, *, node_id: int = 16,
                 drive: DriveModel | None = None, model: WheelModel | None = None,
                 bus_voltage_v: float = 24.0, temperature_c: float = 35.0) -> None:
        self._bus = bus
        self._codec = codec
        self._clock = clock
        self.node_id = node_id
        self.drive = drive or DriveModel(SimDriveConfig(), RoverConfig())
        self.deadman_s = self.drive.deadman_s
        self.model = model or WheelModel(max_speed_m_s=self.drive.max_speed_m_s)
        self.bus_voltage_v = bus_voltage_v
        self.temperature_c = temperature_c
        self._odometry_s = (codec.cycle_time_ms(WHEEL_ODOMETRY_ID) or 20.0) / 1000.0
        self._status_s = (codec.cycle_time_ms(CONTROLLER_STATUS_ID) or 100.0) / 1000.0
        self._heartbeat_s = (codec.cycle_time_ms(_DBC_CONTROLLER_HEARTBEAT_ID) or 200.0) / 1000.0
        self._port: BusPort | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._check = CounterCheck()
        self._invalid_until_s = -math.inf
        self._enabled = False
        self._faults: set[str] = set()
        self._silent_until_s = -math.inf
        self._stuck_until_s = -math.inf
        self._bus_off_until_s = -math.inf
        self._restart_pending = False
        self._last_data: dict[int, bytes] = {}
        self._corrupt = 0
        self._counters = {WHEEL_ODOMETRY_ID: 0, WHEEL_SPEED_ID: 0, CONTROLLER_STATUS_ID: 0}
        self.state = ControllerState.INIT
        self.rx_errors = 0
        self.commands_accepted = 0
        self.commands_stale = 0
        self.deadman_trips = 0
        self.host_heartbeats = 0

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        self._port = BusPort(self._bus, asyncio.get_running_loop())
        self._send(self._codec.heartbeat_id(self.node_id), self._codec.encode_heartbeat(NmtState.BOOTUP))
        self.state = ControllerState.READY
        self._tasks = [asyncio.create_task(self._rx_loop(), name="can-emulator-rx"),
                       asyncio.create_task(self._tx_loop(), name="can-emulator-tx")]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        if self._port is not None:
            self._port.stop_reading()
            self._port = None

    # --- fault injection ------------------------------------------------------------------------

    def set_fault(self, name: str, active: bool = True) -> None:
        """Raise or clear a hard controller fault (e.g. ``overcurrent_left``)."""
        if name not in _HARD_FAULTS:
            raise ValueError(f"not an injectable controller fault: {name!r}; known: {sorted(_HARD_FAULTS)}")
        if active:
            self._faults.add(name)
        else:
            self._faults.discard(name)

    def silence(self, duration_s: float) -> None:
        """Send nothing for a while (a controller that hangs or loses power to its transceiver)."""
        self._silent_until_s = self._clock.now_s() + duration_s

    def corrupt_next(self, frames: int) -> None:
        """Send the next ``frames`` frames with a wrong CRC."""
        self._corrupt += frames

    def stick(self, duration_s: float = math.inf) -> None:
        """Repeat the last odometry, speed and status frames unchanged (same rolling counter) for a
        while: a controller whose frame sender hangs. Heartbeats go on; commands are still obeyed."""
        _check_duration("stick", duration_s)
        self._stuck_until_s = self._clock.now_s() + duration_s

    def bus_off(self, duration_s: float = math.inf) -> None:
        """The host's controller goes bus-off: a bus-off error frame, then no traffic either way
        until ``duration_s`` has passed (the kernel's ``restart-ms``) or :meth:`restart` is called."""
        _check_duration("bus_off", duration_s)
        self.send_error_frame("bus_off")
        self._bus_off_until_s = self._clock.now_s() + duration_s
        self._restart_pending = True

    def restart(self) -> None:
        """End a bus-off now (``ip link set can0 type can restart``): a ``restarted`` error frame."""
        self._bus_off_until_s = -math.inf
        self._finish_restart()

    def send_error_frame(self, *conditions: str) -> None:
        """Put one SocketCAN error frame reporting ``conditions`` on the bus (e.g. ``error_warning``)."""
        arbitration_id, data = encode_error_frame(*conditions)
        self._put(can.Message(arbitration_id=arbitration_id, is_error_frame=True, data=data))

    @property
    def is_bus_off(self) -> bool:
        return self._clock.now_s() < self._bus_off_until_s

    # --- ground truth ---------------------------------------------------------------------------

    @property
    def wheel_speeds_m_s(self) -> tuple[float, float]:
        return self.model.left_m_s, self.model.right_m_s

    @property
    def travel_m(self) -> tuple[float, float]:
        return self.model.left_m, self.model.right_m

    # --- internals ------------------------------------------------------------------------------

    def _finish_restart(self) -> None:
        if self._restart_pending:
            self._restart_pending = False
            self.send_error_frame("restarted")

    def _put(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError) as err:
            log.debug("emulator send failed: %s", err)

    def _send(self, arbitration_id: int, data: bytes) -> None:
        now = self._clock.now_s()
        if now < self._silent_until_s or now < self._bus_off_until_s:
            return
        if now < self._stuck_until_s and arbitration_id in _PROTECTED_IDS and arbitration_id in self._last_data:
            data = self._last_data[arbitration_id]  # the very frame sent last time
        else:
            self._last_data[arbitration_id] = data
        if self._corrupt > 0 and len(data) == 8:
            self._corrupt -= 1
            data = data[:7] + bytes([data[7] ^ 0x5A])
        self._put(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def _next_counter(self, frame_id: int) -> int:
        # Each stream counts its own frames (a counter step of one means nothing was lost).
        self._counters[frame_id] = (self._counters[frame_id] + 1) % 16
        return self._counters[frame_id]

    def _status_faults(self, now: float) -> set[str]:
        faults = set(self._faults)
        if self.drive.deadman_tripped(now):
            faults.add("command_timeout")
        if now < self._invalid_until_s:
            faults.add("command_invalid")
        return faults

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        now = self._clock.now_s()
        if now < self._bus_off_until_s:
            return  # the host is off the bus: nothing it sends arrives
        if msg.arbitration_id == DRIVE_COMMAND_ID:
            try:
                frame = self._codec.decode(msg.arbitration_id, bytes(msg.data))
            except CodecError as err:
                self.rx_errors = min(255, self.rx_errors + 1)
                self._invalid_until_s = now + 1.0
                log.debug("emulator rejected command: %s", err)
                return
            assert isinstance(frame, DriveCommandFrame)
            if self._check.check(frame.counter) < 0:
                self.commands_stale += 1  # repeated counter: a stuck sender, not a fresh command
                return
            self.commands_accepted += 1
            # Enable off is a fresh command to stand still (it refreshes the deadman).
            if frame.enable:
                self.drive.command(now, frame.left_m_s, frame.right_m_s)
            else:
                self.drive.command(now, 0.0, 0.0)
            self._enabled = frame.enable
            return
        if 0x700 < msg.arbitration_id < 0x780 and msg.arbitration_id != 0x700 + self.node_id:
            try:
                hb = self._codec.decode(msg.arbitration_id, bytes(msg.data))
            except CodecError:
                return
            if isinstance(hb, HeartbeatFrame):
                self.host_heartbeats += 1

    async def _rx_loop(self) -> None:
        assert self._port is not None
        while True:
            item = await self._port.queue.get()
            if isinstance(item, can.Message):
                self._on_frame(item)
            else:
                log.warning("emulator bus reader failed: %r", item)

    async def _tx_loop(self) -> None:
        last_s = self._clock.now_s()
        next_s = last_s
        next_status_s = last_s
        next_heartbeat_s = last_s
        while True:
            now = self._clock.now_s()
            if self._restart_pending and now >= self._bus_off_until_s:
                self._finish_restart()
            dt_s = min(0.1, max(0.0, now - last_s))
            last_s = now
            target = self.drive.target(now)
            decel = target.decel_m_s2
            if self._faults:
                state, speeds = ControllerState.FAULT, (0.0, 0.0)
                decel = self.drive.cfg.brake_decel_m_s2
            elif target.deadman:
                if self.state == ControllerState.RUNNING:
                    self.deadman_trips += 1
                state, speeds = ControllerState.DEADMAN, (0.0, 0.0)
            elif not self._enabled:
                state, speeds = ControllerState.READY, (0.0, 0.0)
            else:
                state, speeds = ControllerState.RUNNING, (target.left_m_s, target.right_m_s)
            self.state = state
            self.model.step(dt_s, *speeds, decel_m_s2=decel)
            m = self.model
            self._send(WHEEL_ODOMETRY_ID,
                       self._codec.encode_odometry(m.left_m, m.right_m, self._next_counter(WHEEL_ODOMETRY_ID)))
            self._send(WHEEL_SPEED_ID, self._codec.encode_speed(m.left_m_s, m.right_m_s, *m.currents_a(),
                                                                self._next_counter(WHEEL_SPEED_ID)))
            if now >= next_status_s:
                next_status_s = max(next_status_s + self._status_s, now)
                self._send(CONTROLLER_STATUS_ID, self._codec.encode_status(
                    state, tuple(sorted(self._status_faults(now))), self.bus_voltage_v, self.temperature_c,
                    self.rx_errors, self._next_counter(CONTROLLER_STATUS_ID)))
            if now >= next_heartbeat_s:
                next_heartbeat_s = max(next_heartbeat_s + self._heartbeat_s, now)
                nmt = NmtState.OPERATIONAL if state == ControllerState.RUNNING else NmtState.PRE_OPERATIONAL
                self._send(self._codec.heartbeat_id(self.node_id), self._codec.encode_heartbeat(nmt))
            next_s += self._odometry_s
            if next_s < self._clock.now_s():
                next_s = self._clock.now_s() + self._odometry_s
            await sleep_until(self._clock, next_s)
