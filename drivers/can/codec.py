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
