"""Pure encode/decode of the drive bus frames (``configs/marted_drive.dbc``) with cantools.

No I/O here beyond loading the DBC once: frames in, dataclasses out. Every physical value is
clamped to its DBC signal range before encoding (cantools rejects out-of-range values), and
non-finite values are refused. Protected frames carry a 4-bit rolling counter and a
CRC-8/SAE-J1850 over the two ID bytes and data bytes 0-6 (the DBC comment says so too); the
counter lets a receiver tell a fresh frame from a stuck sender repeating the last one.

Cumulative travel is a 24-bit wrapping value: it is wrapped, never clamped, on encode and is
unwrapped by :func:`wrap_delta` on the receiving side.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools

from marted.errors import DeviceNotFound, ProtocolError

DRIVE_COMMAND_ID = 0x100
WHEEL_ODOMETRY_ID = 0x181
WHEEL_SPEED_ID = 0x182
CONTROLLER_STATUS_ID = 0x190
HEARTBEAT_BASE_ID = 0x700  # CANopen NMT error control: 0x700 + node id

COUNTER_MODULO = 16
TRAVEL_BITS = 24
TRAVEL_SCALE_M = 0.001

_PROTECTED = (DRIVE_COMMAND_ID, WHEEL_ODOMETRY_ID, WHEEL_SPEED_ID, CONTROLLER_STATUS_ID)
_HEARTBEAT_LAYOUT = "HeartbeatMarted"  # every node's heartbeat shares this one-byte layout

# ControllerStatus fault bits -> fault names, in DBC order.
FAULT_SIGNALS: dict[str, str] = {
    "FaultOvercurrentLeft": "overcurrent_left",
    "FaultOvercurrentRight": "overcurrent_right",
    "FaultOvertemperature": "overtemperature",
    "FaultUndervoltage": "undervoltage",
    "FaultEncoderLeft": "encoder_left",
    "FaultEncoderRight": "encoder_right",
    "FaultCommandTimeout": "command_timeout",
    "FaultCommandInvalid": "command_invalid",
}
FAULT_NAMES: tuple[str, ...] = tuple(FAULT_SIGNALS.values())


class CodecError(ProtocolError):
    """A frame that does not follow the drive DBC (length, CRC, unknown ID, bad value)."""


class ControllerState(enum.IntEnum):
    INIT = 0
    READY = 1
    RUNNING = 2
    DEADMAN = 3
    FAULT = 4


class NmtState(enum.IntEnum):
    """CANopen NMT states as carried by heartbeats."""

    BOOTUP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


@dataclass(frozen=True, slots=True)
class DriveCommandFrame:
    left_m_s: float
    right_m_s: float
    enable: bool
    counter: int


@dataclass(frozen=True, slots=True)
class WheelOdometryFrame:
    """Travel as carried on the wire: wrapped into the signed 24-bit range (see wrap_delta)."""

    left_m: float
    right_m: float
    counter: int


@dataclass(frozen=True, slots=True)
class WheelSpeedFrame:
    left_m_s: float
    right_m_s: float
    left_current_a: float
    right_current_a: float
    counter: int


@dataclass(frozen=True, slots=True)
class ControllerStatusFrame:
    state: ControllerState
    faults: tuple[str, ...]
    bus_voltage_v: float
    temperature_c: float
    rx_errors: int
    counter: int


@dataclass(frozen=True, slots=True)
class HeartbeatFrame:
    node_id: int
    state: NmtState


Frame = DriveCommandFrame | WheelOdometryFrame | WheelSpeedFrame | ControllerStatusFrame | HeartbeatFrame


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_crc(arbitration_id: int, data: bytes) -> int:
    """The CRC of a protected frame: the ID (2 bytes, little-endian) then data bytes 0-6."""
    return crc8_sae_j1850(arbitration_id.to_bytes(2, "little") + bytes(data[:7]))


def wrap_delta(new_m: float, old_m: float, bits: int = TRAVEL_BITS, scale_m: float = TRAVEL_SCALE_M) -> float:
    """Travel between two wrapped readings: the shortest way round the 2^bits counter."""
    span = 1 << bits
    raw = round((new_m - old_m) / scale_m)
    raw = (raw + span // 2) % span - span // 2
    return raw * scale_m


def wrap_travel(travel_m: float) -> float:
    """A cumulative travel folded into the signed 24-bit wire range (as the controller sends it)."""
    span = 1 << TRAVEL_BITS
    raw = round(travel_m / TRAVEL_SCALE_M)
    raw = (raw + span // 2) % span - span // 2
    return raw * TRAVEL_SCALE_M


class CounterCheck:
    """Rolling-counter supervision of one frame stream.

    ``check`` returns the number of frames lost since the previous one (0 in order), or -1 when
    the counter repeated (a stuck sender: the frame is not fresh). The first frame is in order.
    """

    def __init__(self, modulo: int = COUNTER_MODULO) -> None:
        self._modulo = modulo
        self._last: int | None = None
        self.repeated = 0
        self.lost = 0

    def reset(self) -> None:
        self._last = None

    def check(self, counter: int) -> int:
        last, self._last = self._last, counter
        if last is None:
            return 0
        step = (counter - last) % self._modulo
        if step == 0:
            self.repeated += 1
            return -1
        self.lost += step - 1
        return step - 1


# SocketCAN error frame classes (linux/can/error.h): bits of the error-frame ID.
_ERR_TX_TIMEOUT = 0x001
_ERR_LOSTARB = 0x002
_ERR_CRTL = 0x004
_ERR_PROT = 0x008
_ERR_TRX = 0x010
_ERR_ACK = 0x020
_ERR_BUSOFF = 0x040
_ERR_BUSERROR = 0x080
_ERR_RESTARTED = 0x100
# data[1] controller status bits (CAN_ERR_CRTL_*).
_CRTL_RX_OVERFLOW = 0x01
_CRTL_TX_OVERFLOW = 0x02
_CRTL_RX_WARNING = 0x04
_CRTL_TX_WARNING = 0x08
_CRTL_RX_PASSIVE = 0x10
_CRTL_TX_PASSIVE = 0x20
_CRTL_ACTIVE = 0x40  # recovered to error-active

# Condition name -> (ID class bits, data[1] bits) of the error frame that reports it.
_ERROR_FRAME_LAYOUT: dict[str, tuple[int, int]] = {
    "tx_timeout": (_ERR_TX_TIMEOUT, 0),
    "lost_arbitration": (_ERR_LOSTARB, 0),
    "controller_overflow": (_ERR_CRTL, _CRTL_RX_OVERFLOW),
    "error_passive": (_ERR_CRTL, _CRTL_TX_PASSIVE),
    "error_warning": (_ERR_CRTL, _CRTL_TX_WARNING),
    "error_active": (_ERR_CRTL, _CRTL_ACTIVE),
    "protocol_violation": (_ERR_PROT, 0),
    "transceiver": (_ERR_TRX, 0),
    "no_ack": (_ERR_ACK, 0),
    "bus_off": (_ERR_BUSOFF, 0),
    "bus_error": (_ERR_BUSERROR, 0),
    "restarted": (_ERR_RESTARTED, 0),
}
ERROR_FRAME_CONDITIONS: tuple[str, ...] = tuple(_ERROR_FRAME_LAYOUT)


def decode_error_frame(arbitration_id: int, data: bytes) -> tuple[str, ...]:
    """Names of the conditions a SocketCAN error frame reports (empty: none we know)."""
    names: list[str] = []
    if arbitration_id & _ERR_TX_TIMEOUT:
        names.append("tx_timeout")
    if arbitration_id & _ERR_LOSTARB:
        names.append("lost_arbitration")
    if arbitration_id & _ERR_CRTL:
        status = data[1] if len(data) > 1 else 0
        if status & (_CRTL_RX_OVERFLOW | _CRTL_TX_OVERFLOW):
            names.append("controller_overflow")
        if status & (_CRTL_RX_PASSIVE | _CRTL_TX_PASSIVE):
            names.append("error_passive")
        elif status & (_CRTL_RX_WARNING | _CRTL_TX_WARNING):
            names.append("error_warning")
        elif status & _CRTL_ACTIVE:
            names.append("error_active")
    if arbitration_id & _ERR_PROT:
        names.append("protocol_violation")
    if arbitration_id & _ERR_TRX:
        names.append("transceiver")
    if arbitration_id & _ERR_ACK:
        names.append("no_ack")
    if arbitration_id & _ERR_BUSOFF:
        names.append("bus_off")
    if arbitration_id & _ERR_BUSERROR:
        names.append("bus_error")
    if arbitration_id & _ERR_RESTARTED:
        names.append("restarted")
    return tuple(names)


def encode_error_frame(*names: str) -> tuple[int, bytes]:
    """The (ID, 8 data bytes) of a SocketCAN error frame reporting ``names``, as the kernel builds it.

    For emulators and tests: the inverse of :func:`decode_error_frame`.
    """
    if not names:
        raise ValueError("an error frame reports at least one condition")
    unknown = [n for n in names if n not in _ERROR_FRAME_LAYOUT]
    if unknown:
        raise ValueError(f"unknown error-frame condition(s) {unknown}; known: {list(ERROR_FRAME_CONDITIONS)}")
    arbitration_id, status = 0, 0
    for name in names:
        id_bits, status_bits = _ERROR_FRAME_LAYOUT[name]
        arbitration_id |= id_bits
        status |= status_bits
    return arbitration_id, bytes([0, status, 0, 0, 0, 0, 0, 0])


# Conditions after which the drive must stop. The others (warnings, single bus errors, lost
# arbitration, a restart notice) are counted and logged: the frames still get through, and the
# counter and freshness checks stop the wheels if they do not.
HOLDING_BUS_CONDITIONS = frozenset({"bus_off", "error_passive"})


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number (got {value!r})")
    return v


class DriveCodec:
    """Encoder/decoder for the drive DBC. Immutable after construction; safe to share."""

    def __init__(self, db: Any) -> None:
        self._db = db
        try:
            self._command = db.get_message_by_frame_id(DRIVE_COMMAND_ID)
            self._odometry = db.get_message_by_frame_id(WHEEL_ODOMETRY_ID)
            self._speed = db.get_message_by_frame_id(WHEEL_SPEED_ID)
            self._status = db.get_message_by_frame_id(CONTROLLER_STATUS_ID)
            self._heartbeat = db.get_message_by_name(_HEARTBEAT_LAYOUT)
        except KeyError as err:
            raise ValueError(f"the DBC lacks a drive message: {err}") from err
        self._ranges: dict[tuple[int, str], tuple[float, float]] = {}
        for msg in (self._command, self._odometry, self._speed, self._status, self._heartbeat):
            for sig in msg.signals:
                self._ranges[(msg.frame_id, sig.name)] = (float(sig.minimum), float(sig.maximum))

    @classmethod
    def from_file(cls, path: str | Path) -> DriveCodec:
        p = Path(path)
        try:
            db = cantools.database.load_file(str(p))
        except FileNotFoundError as err:
            raise DeviceNotFound("can", f"DBC file {str(p)!r} not found: set can.dbc_path") from err
        except Exception as err:  # cantools raises several parser types
            raise ProtocolError(f"DBC file {str(p)!r} does not parse: {err}") from err
        return cls(db)

    def cycle_time_ms(self, frame_id: int) -> float | None:
        """The GenMsgCycleTime the DBC declares for a frame (None if absent)."""
        ct = self._db.get_message_by_frame_id(frame_id).cycle_time
        return None if not ct else float(ct)

    # --- encoding ---------------------------------------------------------------------------

    def _clamp(self, frame_id: int, signal: str, value: float) -> float:
        lo, hi = self._ranges[(frame_id, signal)]
        return min(hi, max(lo, value))

    def _encode_protected(self, msg: Any, values: dict[str, float], counter: int) -> bytes:
        values = {k: self._clamp(msg.frame_id, k, v) for k, v in values.items()}
        values["Counter"] = counter % COUNTER_MODULO
        values["Checksum"] = 0
        data = bytearray(msg.encode(values, strict=True))
        data[7] = frame_crc(msg.frame_id, bytes(data))
        return bytes(data)

    def encode_command(self, left_m_s: float, right_m_s: float, enable: bool, counter: int) -> bytes:
        return self._encode_protected(
            self._command,
            {"LeftSpeed": _finite("left_m_s", left_m_s), "RightSpeed": _finite("right_m_s", right_m_s),
             "Enable": 1 if enable else 0},
            counter,
        )

    def encode_odometry(self, left_m: float, right_m: float, counter: int) -> bytes:
        # Travel wraps (never clamps): the receiver unwraps it.
        return self._encode_protected(
            self._odometry,
            {"LeftTravel": wrap_travel(_finite("left_m", left_m)),
             "RightTravel": wrap_travel(_finite("right_m", right_m))},
            counter,
        )

    def encode_speed(self, left_m_s: float, right_m_s: float, left_current_a: float,
                     right_current_a: float, counter: int) -> bytes:
        return self._encode_protected(
            self._speed,
            {"LeftSpeed": _finite("left_m_s", left_m_s), "RightSpeed": _finite("right_m_s", right_m_s),
             "LeftCurrent": _finite("left_current_a", left_current_a),
             "RightCurrent": _finite("right_current_a", right_current_a)},
            counter,
        )

    def encode_status(self, state: ControllerState, faults: tuple[str, ...] | frozenset[str],
                      bus_voltage_v: float, temperature_c: float, rx_errors: int, counter: int) -> bytes:
        unknown = set(faults) - set(FAULT_NAMES)
        if unknown:
            raise ValueError(f"unknown controller fault(s) {sorted(unknown)}; known: {list(FAULT_NAMES)}")
        values: dict[str, float] = {"State": int(state)}
        for sig, name in FAULT_SIGNALS.items():
            values[sig] = 1 if name in faults else 0
        values["BusVoltage"] = _finite("bus_voltage_v", bus_voltage_v)
        values["Temperature"] = round(_finite("temperature_c", temperature_c))
        values["RxErrors"] = int(rx_errors)
        return self._encode_protected(self._status, values, counter)

    def heartbeat_id(self, node_id: int) -> int:
        if not 1 <= node_id <= 127:
            raise ValueError(f"CANopen node id must be 1..127 (got {node_id})")
        return HEARTBEAT_BASE_ID + node_id

    def encode_heartbeat(self, state: NmtState) -> bytes:
        return bytes(self._heartbeat.encode({"NmtState": int(state)}, strict=True))

    # --- decoding ---------------------------------------------------------------------------

    def decode(self, arbitration_id: int, data: bytes) -> Frame:
        """Decode one frame; raise :class:`CodecError` for anything that is not a valid drive frame."""
        data = bytes(data)
        if HEARTBEAT_BASE_ID < arbitration_id < HEARTBEAT_BASE_ID + 0x80:
            if len(data) != 1:
                raise CodecError(f"heartbeat 0x{arbitration_id:03X}: length {len(data)}, expected 1")
            try:
                state = NmtState(data[0])
            except ValueError as err:
                raise CodecError(f"heartbeat 0x{arbitration_id:03X}: unknown NMT state {data[0]}") from err
            return HeartbeatFrame(node_id=arbitration_id - HEARTBEAT_BASE_ID, state=state)
        if arbitration_id not in _PROTECTED:
            raise CodecError(f"frame 0x{arbitration_id:03X} is not a drive frame")
        if len(data) != 8:
            raise CodecError(f"frame 0x{arbitration_id:03X}: length {len(data)}, expected 8")
        expected = frame_crc(arbitration_id, data)
        if data[7] != expected:
            raise CodecError(f"frame 0x{arbitration_id:03X}: CRC 0x{data[7]:02X}, expected 0x{expected:02X}")
        msg = self._db.get_message_by_frame_id(arbitration_id)
        try:
            v = msg.decode(data, decode_choices=False, scaling=True)
        except Exception as err:
            raise CodecError(f"frame 0x{arbitration_id:03X}: {err}") from err
        counter = int(v["Counter"])
        if arbitration_id == DRIVE_COMMAND_ID:
            return DriveCommandFrame(float(v["LeftSpeed"]), float(v["RightSpeed"]), bool(v["Enable"]), counter)
        if arbitration_id == WHEEL_ODOMETRY_ID:
            return WheelOdometryFrame(float(v["LeftTravel"]), float(v["RightTravel"]), counter)
        if arbitration_id == WHEEL_SPEED_ID:
            return WheelSpeedFrame(float(v["LeftSpeed"]), float(v["RightSpeed"]), float(v["LeftCurrent"]),
                                   float(v["RightCurrent"]), counter)
        try:
            controller_state = ControllerState(int(v["State"]))
        except ValueError as err:
            raise CodecError(f"controller status: unknown state {int(v['State'])}") from err
        faults = tuple(name for sig, name in FAULT_SIGNALS.items() if v[sig])
        return ControllerStatusFrame(controller_state, faults, float(v["BusVoltage"]), float(v["Temperature"]),
                                     int(v["RxErrors"]), counter)
